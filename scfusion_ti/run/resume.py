"""Resuming a run (`scfusion run SOURCE --resume RUN_DIR --out NEW`): the saved run's map state,
config and last frame, read and checked before anything starts.

A run folder holds what a resumed run needs: map_state.npz (every block, bit for bit, and the
map's frame count), config.yaml (the settings it ran with) and, in run.json, "resume": the index of
the last frame it processed, the back-end's floor estimate and the due sub-maps still queued, with
those whose completion was abandoned, and the fused boxes whose CRF a stop abandoned
(`SCFusion.resume_state`). The new run puts the queued boxes back (and redoes those CRFs first),
reads the frames after that one and writes a complete run folder of its own; with completion off
or synchronous its final map is the one an uninterrupted run would have made.

A run interrupted after its last frame (while it completed its queued sub-maps, or wrote its
outputs) resumes too: with no frame left to read, the new run completes the boxes it left queued
and writes the map as a complete run. A complete run at its end has nothing to resume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scfusion_ti.errors import UserError
from scfusion_ti.run.folder import require_complete_run
from scfusion_ti.text import printable

MAP_STATE = "map_state.npz"
CONFIG = "config.yaml"


@dataclass(frozen=True)
class ResumePoint:
    """Where a saved run stopped."""

    folder: Path
    last_frame: int  # the sequence index of the last frame it processed
    state: dict[str, Any]  # SCFusion.resume_state() of that run
    frames: dict[str, int]  # its frame counts
    source: str  # what it read, as run.json names it
    status: str = "complete"  # run.json's: "complete" or "interrupted"

    @property
    def stopped(self) -> bool:
        """Whether a stop signal ended that run (it may have left queued sub-maps to complete)."""
        return self.status == "interrupted"

    @property
    def map_state(self) -> Path:
        return self.folder / MAP_STATE

    @property
    def config(self) -> Path:
        return self.folder / CONFIG


def read_resume_point(folder: Path) -> ResumePoint:
    """The resume point of a complete (or interrupted) run folder; a UserError naming the folder and
    what is missing otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{printable(folder)}: --resume folder not found")
    marker = require_complete_run(folder)
    if marker.get("status") not in ("complete", "interrupted"):
        raise UserError(f"{printable(folder)}: cannot resume a run whose status is {marker.get('status')!r}")
    state = marker.get("resume")
    if not isinstance(state, dict) or "last_frame" not in state:
        raise UserError(f"{printable(folder)}: run.json has no resume point (written by an older scfusion); run it again")
    if state["last_frame"] is None:
        raise UserError(f"{printable(folder)}: the run processed no frame; there is nothing to resume, start a new run")
    if not _queued_boxes_parse(state.get("queued", [])):
        raise UserError(f"{printable(folder)}: run.json's resume point is damaged (its queued sub-maps); "
                        "cannot resume from it")
    if not _crf_boxes_parse(state.get("crf", [])):
        raise UserError(f"{printable(folder)}: run.json's resume point is damaged (its unfinished CRFs); "
                        "cannot resume from it")
    for needed in (MAP_STATE, CONFIG):
        if not (folder / needed).is_file():
            raise UserError(f"{printable(folder)}: incomplete run folder ({needed} missing); cannot resume from it")
    frames = marker.get("frames") if isinstance(marker.get("frames"), dict) else {}
    return ResumePoint(folder, int(state["last_frame"]), state, frames, str(marker.get("source", "")),
                       str(marker["status"]))


def _queued_boxes_parse(queued: Any) -> bool:
    """Whether run.json's "queued" is what SCFusion.resume_state writes: boxes with an anchor of
    three integers, a finite priority and two frame numbers."""
    if not isinstance(queued, list):
        return False
    for box in queued:
        if not isinstance(box, dict):
            return False
        anchor, priority = box.get("anchor"), box.get("priority")
        frames = (box.get("queued_frame"), box.get("measured_frame"))
        if not _is_anchor(anchor):
            return False
        if not (isinstance(priority, (int, float)) and not isinstance(priority, bool) and math.isfinite(priority)):
            return False
        if not all(_is_int(frame) for frame in frames):
            return False
    return True


def _crf_boxes_parse(boxes: Any) -> bool:
    """Whether run.json's "crf" is what SCFusion.resume_state writes: boxes with an anchor of three
    integers and the frame they were queued at."""
    return isinstance(boxes, list) and all(
        isinstance(box, dict) and _is_anchor(box.get("anchor")) and _is_int(box.get("queued_frame")) for box in boxes
    )


def _is_anchor(value: Any) -> bool:
    """A box anchor as run.json holds it: a list of three integers."""
    return isinstance(value, list) and len(value) == 3 and all(_is_int(index) for index in value)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and abs(value) < 2**31


def check_resume_target(point: ResumePoint, out: Path | None) -> None:
    """A resumed run writes a new folder: never the one it reads from."""
    if out is not None and Path(out).resolve() == point.folder.resolve():
        raise UserError(f"{printable(out)}: --out must differ from the --resume folder (the run resumed from stays as it is)")
