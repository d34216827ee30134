"""`RunSession`: one `scfusion run` from an opened source to a complete run folder. It owns the
session around the frame loop (run/loop.py): the stop signals, the timing report and the output
writing (staged, then moved into place with the run.json marker last: run/folder.py); `SCFusion`
(no I/O) does the work."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scfusion_ti import runtime
from scfusion_ti.config import Config, replace
from scfusion_ti.errors import UserError
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.mapping.occupancy_map import check_map_fits, expected_output_bytes
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.run import outputs
from scfusion_ti.run.folder import StagedOutputs, check_room_for_outputs
from scfusion_ti.run.input_warnings import InputWarnings, collect_input_warnings
from scfusion_ti.run.latency_plot import write_latency_plot
from scfusion_ti.run.loop import LoopResult, run_frames
from scfusion_ti.run.pictures import write_views
from scfusion_ti.run.report import RunFacts, mode_text, stages_off, summary_markdown
from scfusion_ti.run.resume import ResumePoint
from scfusion_ti.run.signals import StopSignals, stop_signals
from scfusion_ti.run.timings import FrameCounts, timings_document
from scfusion_ti.run.viewer import RerunViewer, import_rerun
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.odometry import OdometryReader
from scfusion_ti.sensor.perturb import StreamPerturbation, stream_playback
from scfusion_ti.stages import COLOUR, OWNER_EXTRAS
from scfusion_ti.text import printable

if TYPE_CHECKING:
    from scfusion_ti.backend.worker import Completes

log = logging.getLogger("scfusion")


def _worker_text(kind: str) -> str:
    """SCFusion.worker_kind as the summary names it: "a thread", "a process", "2 processes"."""
    return f"a {kind}" if kind in ("thread", "process") else (kind or "a thread")


@dataclass(frozen=True)
class ViewerSettings:
    """--viewer rerun (spawn the rerun viewer) and --rerun-save FILE.rrd."""

    spawn: bool = False
    save: Path | None = None

    @property
    def enabled(self) -> bool:
        return self.spawn or self.save is not None

    def check(self) -> None:
        import_rerun()
        if self.save is not None and not Path(self.save).parent.is_dir():
            raise UserError(f"{self.save}: --rerun-save folder {Path(self.save).parent} not found")


@dataclass(frozen=True)
class RunResult:
    folder: Path
    timings: dict[str, Any]
    facts: RunFacts
    stages_off: set[str]


def load_network(config: Config) -> tuple[Completes | None, Config, str]:
    """The completer the config asks for (None while mapping only), the config with the network
    section the checkpoint really has (so config.yaml records what ran), and a one-line description."""
    if not config.pipeline.completion:
        return None, config, ""
    from scfusion_ti.completion.predictor import SHIPPED_CHECKPOINT, load_completer  # torch loads only here

    completer = load_completer(config.network, device=config.pipeline.device)
    config = replace(config, network={"arch": completer.arch, "variant": completer.variant, "width": completer.width})
    path = config.network.checkpoint or f"{SHIPPED_CHECKPOINT} (shipped)"
    step = completer.info.step if completer.info is not None else "?"
    return completer, config, (f"{completer.arch} {completer.variant}, width {completer.width:g}, step {step}, {path}, "
                               f"engine {completer.engine_name}")


class RunSession:
    """Run `reader`'s frames through SCFusion at `rate_hz` (0: as fast as possible) and write
    everything into `folder`. completer: inject one (tests); default: load_network(config).
    resume: continue the saved run's map (run/resume.py); the reader then starts after its last frame.
    viewer: stream the run to rerun (run/viewer.py). input_warnings: what the input warned of before
    the run (opening the source); summary.md lists them with those logged during the run."""

    def __init__(
        self, reader: SequenceReader, config: Config, folder: Path, source: str, rate_hz: float = 0.0,
        progress: bool = True, completer: Completes | None = None, resume: ResumePoint | None = None,
        viewer: ViewerSettings | None = None, input_warnings: tuple[str, ...] | list[str] = (),
    ) -> None:
        self.reader = reader
        self.config = config
        self.folder = Path(folder)
        self.source = printable(source)  # for the summary and run.json only: the reader has the path
        self.rate_hz = rate_hz
        self.progress = progress
        self.completer = completer
        self.network = "injected completer" if completer is not None else ""
        self.resume = resume
        self.viewer_settings = viewer
        self.stream: StreamPerturbation | None = None  # with the config's stream section on: what it did
        self.opening_warnings = tuple(input_warnings)
        self.logged_warnings = InputWarnings()  # the input's warnings logged during the run

    def run(self) -> RunResult:
        """Map every frame, then write the run folder. The caller holds the folder's RunFolderLock.
        SIGINT, SIGTERM and SIGHUP end the frame loop early (facts.interrupted, facts.stopped_by)
        and the outputs are written all the same; anything else that fails leaves the folder's
        previous outputs untouched."""
        with stop_signals() as signals, signals.deferred(), collect_input_warnings(self.logged_warnings):
            # Signals are checked at safe points only (run/signals.py).
            staged = StagedOutputs(self.folder)  # before any frame: an unwritable folder fails now
            try:
                result = self._run(signals, staged)
            except BaseException:
                staged.discard()
                raise
        return result

    def _run(self, signals: StopSignals, staged: StagedOutputs) -> RunResult:
        signals.raise_if_stopped()  # one that came while the folder was being made
        started = datetime.now().isoformat(timespec="seconds")
        first_pose = self.reader.first_valid_pose()
        # An interrupted run stopped after its last frame (while completing its queued sub-maps, or
        # writing): resuming it completes what it left queued and writes it as a complete run.
        finishing = first_pose is None and self.resume is not None and self.resume.stopped
        if first_pose is None and self.resume is not None and not finishing:
            raise UserError(f"{self.reader.root}: no frame with a usable pose after frame {self.resume.last_frame}, "
                            f"where the run in {self.resume.folder} stopped: nothing to resume")
        if first_pose is None and not finishing:
            raise UserError(f"{self.reader.root}: no frame with a usable pose among {len(self.reader)} selected")
        colour_problem = self._colour_problem()
        if colour_problem is not None:
            log.warning("%s", colour_problem)
        check_map_fits(self.config.map)  # before torch and Taichi start: seconds, not a crash later
        check_room_for_outputs(self.folder, expected_output_bytes(self.config.map))
        if self.viewer_settings is not None and self.viewer_settings.enabled:
            self.viewer_settings.check()  # the rerun package and the .rrd's folder, before anything starts
        # Loading torch and Taichi, compiling: a stop signal is acted on between the steps.
        if self.completer is None:
            self.completer, self.config, self.network = load_network(self.config)
        signals.raise_if_stopped()
        threads = self.config.pipeline.taichi_threads
        runtime.init_taichi(self.config.pipeline.arch, threads)
        signals.raise_if_stopped()
        system = self._make_system(first_pose)
        viewer = None
        try:
            viewer = self._start_viewer(system)
            signals.raise_if_stopped()
            if finishing:  # no frame left: the saved map and its queued sub-maps
                log.info("no frame after frame %d: completing the %d sub-maps %s left queued", self.resume.last_frame,
                         system.queue_length, self.resume.folder)
                warm_up_ms, loop = 0.0, LoopResult(0, 0, False, 0.0)
            else:
                size = self.reader.image_size()
                warm_up_ms = system.warm_up(*size, self.reader.intrinsics, first_pose) if size is not None else 0.0
                signals.raise_if_stopped()
                playback, self.stream = stream_playback(self.reader, self.rate_hz,
                                                        self.config.pipeline.input_queue_size, self.config.stream)
                loop = run_frames(system, playback, len(self.reader), self.progress, lambda: signals.stop_requested)
            interrupted = self._finish(system, loop.interrupted, signals)
            stopped_by = (signals.name or "SIGINT") if interrupted else None  # SIGINT: a KeyboardInterrupt
            return self._write_outputs(system, loop, started, warm_up_ms, stopped_by, threads, staged, signals,
                                       finishing)
        finally:
            if viewer is not None:
                viewer.close()  # logs what it still has queued
            system.close()

    def _start_viewer(self, system: SCFusion) -> RerunViewer | None:
        settings = self.viewer_settings
        if settings is None or not settings.enabled:
            return None
        viewer = RerunViewer(settings.save, settings.spawn, system.map.world_to_map, system.map.origin,
                             system.map.voxel_size, self.reader.intrinsics, self.reader.image_size(), self.reader.up_axis)
        system.set_observer(viewer)
        return viewer

    def _make_system(self, first_pose: np.ndarray | None) -> SCFusion:
        completer = self.completer if self.config.pipeline.completion else None
        if self.resume is None:
            assert first_pose is not None
            return SCFusion.around_first_camera(
                self.config, self.reader.world_to_map, first_pose, self.reader.floor_height, completer
            )
        saved = OccupancyMap.load(self.resume.map_state, self.config.map)
        try:
            if not np.array_equal(saved.world_to_map, self.reader.world_to_map):
                raise UserError(f"{self.resume.map_state}: the map was made with another up axis (world_to_map); "
                                "pass the --up of the run resumed from")
            system = SCFusion(self.config, saved, self.reader.floor_height, completer)
        except BaseException:
            saved.release()
            raise
        system.restore(self.resume.state)
        log.info("resuming %s after frame %d (%d frames in its map)", self.resume.folder, self.resume.last_frame,
                 saved.frame_count)
        return system

    def _finish(self, system: SCFusion, interrupted: bool, signals: StopSignals) -> bool:
        """Complete what is queued (after a stop: only what is in flight; a stop signal meanwhile
        ends it after the sub-map in flight); True if interrupted."""
        if not system.mapping_only and not interrupted and system.queue_length:
            log.info("completing the %d sub-maps still queued", system.queue_length)
        try:
            system.finish(complete_queued=not interrupted, stop_requested=lambda: signals.stop_requested)
        except KeyboardInterrupt:  # raised by code (a reader, a test), not by our handlers
            signals.note_interrupt(KeyboardInterrupt())
            system.stop_worker()
        if signals.stop_requested and not interrupted:
            log.warning("stopped while completing the queued sub-maps: writing the outputs")
        return interrupted or signals.stop_requested

    def _frame_counts(self, system: SCFusion, loop: LoopResult) -> FrameCounts:
        skipped = self.reader.skipped.total
        counts = FrameCounts(
            received=loop.delivered + loop.dropped + skipped,
            integrated=system.frames_integrated,
            empty=system.frames_empty,
            dropped=loop.dropped,
            rejected=system.frames_rejected,
            skipped=skipped,
            upstream_dropped=self.stream.upstream_dropped if self.stream is not None else 0,
        )
        if counts.unaccounted:  # a bug, not the user's: say so, but keep the run's outputs
            log.error("frame counts do not add up (%d unaccounted): %s", counts.unaccounted, counts)
        return counts

    def _write_outputs(self, system: SCFusion, loop: LoopResult, started: str, warm_up_ms: float,
                       stopped_by: str | None, threads: int, staged: StagedOutputs, signals: StopSignals,
                       finishing: bool = False) -> RunResult:
        """Write every output (staged, then moved into place). A stop signal meanwhile does not cut
        a file short: the writing goes on, and the run is marked stopped by it (run.json, summary.md;
        `scfusion run` then exits with its status)."""
        try:
            return self._write_staged(system, loop, started, warm_up_ms, stopped_by, threads, staged, signals,
                                      finishing)
        except OSError as error:  # a full disk, a folder made read-only during the run, ...
            where = error.filename or self.folder
            raise UserError(f"{where}: cannot write the run outputs ({error.strerror or error}); "
                            f"the outputs already in {self.folder} are unchanged") from None

    def _write_staged(self, system: SCFusion, loop: LoopResult, started: str, warm_up_ms: float,
                      stopped_by: str | None, threads: int, staged: StagedOutputs, signals: StopSignals,
                      finishing: bool) -> RunResult:
        folder = staged.staging
        stopped_before = stopped_by
        exported = system.export()
        written = outputs.write_map_files(folder, system.map, exported, self.config.output.frame,
                                           self.config.output.colour)
        written.append(outputs.write_config(folder, self.config))
        written += outputs.copy_ground_truth(folder, self.reader.root)
        if self.stream is not None:
            written.append(outputs.write_stream(folder, self.stream))
        if isinstance(self.reader, OdometryReader) and self.reader.trajectory:  # poses it estimated
            written.append(outputs.write_trajectory(folder, self.reader.trajectory, self.reader.describe()))
        timings = timings_document(
            system.timer, system.front_end_ms, self._frame_counts(system, loop), system.completion_counts(),
            self.config.output.colour, system.frames_coloured,
        )
        written.append(outputs.write_timings(folder, timings))
        middle_pose = system.poses.middle()
        written += write_views(folder, system.map, exported, middle_pose, system.mapping_only,
                               self.config.sensor_model.observed_weight)
        written += write_latency_plot(folder, system.backend_stats.trace, self.rate_hz, system.mapping_only,
                                      timings["per_frame"]["p95_ms"])
        off = stages_off(self.config)
        while True:  # the summary says what run.json says, a signal during the writing included
            stopped_by = stopped_by or signals.name
            facts = self._facts(system, loop, started, warm_up_ms, stopped_by, threads, exported, written, finishing)
            outputs.write_summary(folder, summary_markdown(facts, timings, off))
            if stopped_by or not signals.stop_requested:
                break
        if stopped_by and not stopped_before:
            log.warning("stopped (%s) while writing the outputs: they are written whole, and the run is marked "
                        "interrupted", stopped_by)
        staged.commit({
            "status": "interrupted" if stopped_by else "complete",
            "stopped_by": stopped_by,
            "failure": facts.failure or None,  # why a run that ran to its end failed (exit 1), if it did
            "source": self.source,
            "started": started,
            "finished": datetime.now().isoformat(timespec="seconds"),
            "frames": timings["frames"],
            "resume": system.resume_state(),  # what `scfusion run --resume` continues from
            "resumed_from": None if self.resume is None else {
                "folder": printable(self.resume.folder), "last_frame": self.resume.last_frame,
                "frames": self.resume.frames,
            },
        })
        return RunResult(self.folder, timings, facts, off)

    def _owner_extras(self, system: SCFusion) -> dict[str, dict[str, float | int]]:
        # The back-end's extras with completion on; colour integration whenever a frame was coloured.
        names = [] if system.mapping_only else [name for name in OWNER_EXTRAS if name != COLOUR]
        if system.frames_coloured:
            names.append(COLOUR)
        return system.timer.summary(names) if names else {}

    def _input_warnings(self) -> tuple[str, ...]:
        """The input's warnings: the depth units, colour, and whatever the reader warned of while
        the source was opened and read (run/input_warnings.py: a truncated .sens, say), each once."""
        warnings = [printable(self.reader.depth_warning)] if self.reader.depth_warning else []
        problem = self._colour_problem()
        warnings += [problem] if problem else []
        warnings += [*self.opening_warnings, *self.logged_warnings.messages]
        return tuple(dict.fromkeys(warnings))

    def _colour_problem(self) -> str | None:
        """Why output.colour = rgb cannot colour the map from this source, if it cannot."""
        if self.config.output.colour != "rgb" or self.reader.reads_colour:
            return None
        return (f"output.colour is rgb, but {printable(self.reader.why_no_colour() or 'no colour')}: "
                "mesh.ply and points.ply have class colours")

    def _colour_text(self, system: SCFusion) -> str:
        if self.config.output.colour != "rgb" or not self.reader.reads_colour:
            return ""
        text = f"{system.frames_coloured} of {system.frames_integrated} integrated frames coloured the map from RGB"
        problems = self.reader.colour_problems
        return text + (f" ({problems} colour images missing or unreadable, warned of)" if problems else "")

    def _facts(self, system: SCFusion, loop: LoopResult, started: str, warm_up_ms: float, stopped_by: str | None,
               threads: int, exported: dict, written: list[str], finishing: bool = False) -> RunFacts:
        reasons = dict(self.reader.skipped.reasons)
        if system.frames_rejected:
            reasons["unusable camera (refused by the map)"] = system.frames_rejected
        reasons.update({f"fused nothing: {reason}": count for reason, count in system.empty_reasons.items()})
        stats = system.backend_stats
        backend_counts = {} if system.mapping_only else {
            "unknown voxels completed": stats.voxels_completed,
            "CRF results written back": stats.regularized,
            "CRF nodes written": stats.crf_written,
            "CRF nodes skipped (changed since the snapshot)": stats.crf_skipped,
            "due boxes waiting at most": max(stats.trace.queue_length, default=0),
        }
        pipeline = self.config.pipeline
        thread_text = f"Taichi {threads or 'all cores'}" + (
            "" if system.mapping_only else f", torch (completion worker, in {_worker_text(system.worker_kind)}) "
            f"{pipeline.torch_threads or 'default'} at nice +{pipeline.worker_niceness}"
            + (", SCHED_IDLE" if pipeline.worker_sched_idle and system.worker_kind != "thread" else "")
        )
        return RunFacts(
            source=self.source, folder=printable(self.folder), started=started, wall_s=loop.wall_s,
            rate_hz=self.rate_hz, warm_up_ms=warm_up_ms, interrupted=stopped_by is not None,
            stopped_by=stopped_by or "SIGINT", mapping_only=system.mapping_only,
            skip_reasons=reasons, map_counts=outputs.map_counts(system.map, exported),
            outputs=(*written, "summary.md", "run.json"), mode=mode_text(self.config), network=self.network,
            threads=thread_text, backend_counts=backend_counts,
            owner_extras=self._owner_extras(system),
            warnings=self._input_warnings(),
            colour=self._colour_text(system),
            stream=self.stream.describe() if self.stream is not None else "",
            resumed_from="" if self.resume is None else (
                f"`{printable(self.resume.folder)}` after frame {self.resume.last_frame} "
                f"({self.resume.frames.get('integrated', '?')} frames integrated there)"
            ),
            failure=self._failure(system, loop, stopped_by, reasons, finishing),
            queued_left=system.queue_length if stopped_by else 0,
        )

    def _failure(self, system: SCFusion, loop: LoopResult, stopped_by: str | None, reasons: dict[str, int],
                 finishing: bool = False) -> str:
        """Why a run that went to its end failed, in one line ("" if it did not): no frame was
        integrated (with what happened to the frames, and the depth-units warning, e.g. a wrong
        --depth-scale), or semantic completion failed (SCFusion.completion_status). A run stopped
        by a signal before its first frame has not failed: it was stopped; nor has a resumed run that
        had no frame left to read (`finishing`: it completed what the run it resumed left queued)."""
        problems = []
        if system.frames_integrated == 0 and stopped_by is None and not finishing:
            counts = [f"{count} {reason}" for reason, count in sorted(reasons.items())]
            if loop.dropped:
                counts.append(f"{loop.dropped} dropped by the playback")
            text = "no frame was integrated" + (f" ({', '.join(counts)})" if counts else "")
            if self.reader.depth_warning:
                text += f"; {printable(self.reader.depth_warning)}"
            problems.append(text)
        completion = system.completion_status.failure
        if completion is not None:
            problems.append(f"semantic completion failed: {completion}")
        return "; ".join(problems)
