"""The paper's comparison (table 2) on held-out simulated rooms: what runs, and how scores add up.

Every method runs with `--sync-completion` on exactly the same frames of a room:
(a) mapping only, (b) naive fusion of single predictions (the paper's "ForkNet+Fusion"),
(c) ours without CRF (the default since the CRF selection), (d) ours with the CRF, (e) ours with
the CRF and the grid covering; the CRF is switched explicitly, so a method means the same whatever
crf.enabled's default. Two protocols: skip-frame input (one frame in 200 of a full-length scan, as
the paper's scene evaluation) and the full 30 Hz stream; a third, "live", replays the stream at
30 Hz with asynchronous completion, which is what a user gets (one run at a time, since runs in
parallel would take each other's CPU).
Scores over many rooms come from confusion matrices summed over the rooms (SSCNet's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from scfusion_ti.evaluation.scene import SceneConfusions, _load_npz
from scfusion_ti.limits import check_trajectory_frames

# Room seeds 0..999 never enter training data (`scfusion gen-data` starts at 1000).
FIRST_HELD_OUT_SEED = 0
LAST_HELD_OUT_SEED = 999


@dataclass(frozen=True)
class Method:
    key: str
    label: str  # the row name in the table
    run_flags: tuple[str, ...]


METHODS: tuple[Method, ...] = (
    Method("mapping", "Mapping only", ("--no-completion",)),
    Method("naive", "Naive fusion (ForkNet+Fusion)", ("--fusion", "naive")),
    Method("ours_no_crf", "Ours w/o CRF (default)", ("--no-crf",)),
    Method("ours", "Ours, CRF", ("--crf",)),
    Method("ours_grid", "Ours, CRF, grid covering", ("--crf", "--covering", "grid")),
)
# Run only when asked for (--method): the live schedule of issue 14, overlapping lattice boxes, the
# most stale volume first, thinly observed boxes skipped.
EXTRA_METHODS: tuple[Method, ...] = (
    Method("ours_lattice", "Ours w/o CRF, lattice schedule", (
        "--no-crf", "--covering", "lattice", "--set", "submap.priority=volume", "--set", "submap.min_allocated=0.05",
    )),
)
METHODS_BY_KEY = {method.key: method for method in METHODS + EXTRA_METHODS}


@dataclass(frozen=True)
class Protocol:
    key: str
    label: str
    trajectory_frames: int | None  # None: a full-length scan
    every: int
    default_rooms: int
    sync: bool = True  # --sync-completion; False: live playback at rate_hz, asynchronous completion
    rate_hz: float = 0.0


PROTOCOLS: tuple[Protocol, ...] = (
    Protocol("skip", "skip-frame input (1 frame in 200 of a full scan)", None, 200, 20),
    Protocol("stream", "full 30 Hz stream (900 frames)", 900, 1, 5),
    Protocol("live", "live: 900 frames replayed at 30 Hz, asynchronous completion (the defaults)", 900, 1, 5,
             sync=False, rate_hz=30.0),
)
PROTOCOLS_BY_KEY = {protocol.key: protocol for protocol in PROTOCOLS}


def with_frames(protocol: Protocol, frames: int | None) -> Protocol:
    """The protocol on a trajectory of `frames` 30 Hz frames instead of its own (`--frames`, a quick
    suite); None: unchanged. Its key names the length ("stream-20f"), so such runs never share folders,
    tables, results sections or baselines with the protocol's full-length ones."""
    if frames is None:
        return protocol
    check_trajectory_frames(frames, "--frames")
    return replace(protocol, key=f"{protocol.key}-{frames}f", label=f"{protocol.label}; here a trajectory of {frames} frames (--frames)",
                   trajectory_frames=frames)


@dataclass(frozen=True)
class Job:
    protocol: Protocol
    seed: int
    method: Method

    def folder(self, root: Path) -> Path:
        return root / self.protocol.key / f"room{self.seed:04d}" / self.method.key

    def run_arguments(self, out: Path, checkpoint: Path | None, overrides: tuple[str, ...] = ()) -> list[str]:
        """`scfusion run` arguments for this job (without the program name); `overrides` are
        `section.key=value` settings given to every method alike (a sensitivity study)."""
        length = "full" if self.protocol.trajectory_frames is None else str(self.protocol.trajectory_frames)
        timing = ["--sync-completion"] if self.protocol.sync else ["--rate", f"{self.protocol.rate_hz:g}"]
        arguments = [
            "run", f"sim:{self.seed}", "--out", str(out), "--overwrite", *timing, "--no-progress",
            "--sim-frames", length, "--every", str(self.protocol.every), *self.method.run_flags,
        ]
        if checkpoint is not None and self.method.key != "mapping":
            arguments += ["--checkpoint", str(checkpoint)]
        for override in overrides:
            arguments += ["--set", override]
        return arguments


def plan_jobs(protocol: Protocol, seeds: list[int], methods: tuple[Method, ...] = METHODS) -> list[Job]:
    for seed in seeds:
        assert FIRST_HELD_OUT_SEED <= seed <= LAST_HELD_OUT_SEED, f"room {seed} is not a held-out seed"
    return [Job(protocol, seed, method) for seed in seeds for method in methods]


CONFUSIONS_FILE = "scene_confusions.npz"


def save_confusions(path: Path, confusions: SceneConfusions) -> None:
    # Here, not at the top: the map's package starts Taichi, and the CLI imports this plan at start-up.
    from scfusion_ti.mapping.export import write_npz

    write_npz(path, {"filled": confusions.filled, "surface": confusions.surface,
                     "geometry_all": confusions.geometry_all, "geometry_unobserved": confusions.geometry_unobserved},
              compress=False)


def load_confusions(path: Path) -> SceneConfusions:
    """A room's saved confusions; a UserError naming the file if it is missing, truncated or damaged."""
    data = _load_npz(path, ("filled", "surface", "geometry_all", "geometry_unobserved"))
    return SceneConfusions(data["filled"], data["surface"], data["geometry_all"], data["geometry_unobserved"])


def total_confusions(parts: list[SceneConfusions]) -> SceneConfusions:
    assert parts, "no room scored"
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    return total
