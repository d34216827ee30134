"""`RunPipeline`: one `scfusion run` from an opened source to a complete run folder. It owns the
loop, the timing report and the output writing; `SCFusion` (no I/O) does the work."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from scfusion_ti import runtime
from scfusion_ti.config import Config
from scfusion_ti.errors import UserError
from scfusion_ti.pipeline import SCFusion
from scfusion_ti.run import outputs
from scfusion_ti.run.loop import LoopResult, run_frames
from scfusion_ti.run.report import RunFacts, stages_off, summary_markdown
from scfusion_ti.run.timings import FrameCounts, timings_document
from scfusion_ti.sensor.base import SequenceReader
from scfusion_ti.sensor.playback import SensorPlayback


@dataclass(frozen=True)
class RunResult:
    folder: Path
    timings: dict[str, Any]
    facts: RunFacts
    stages_off: set[str]


class RunPipeline:
    """Run `reader`'s frames through SCFusion at `rate_hz` (0: as fast as possible) and write
    everything into `folder`."""

    def __init__(
        self, reader: SequenceReader, config: Config, folder: Path, source: str, rate_hz: float = 0.0,
        progress: bool = True,
    ) -> None:
        self.reader = reader
        self.config = config
        self.folder = Path(folder)
        self.source = source
        self.rate_hz = rate_hz
        self.progress = progress

    def run(self) -> RunResult:
        started = datetime.now().isoformat(timespec="seconds")
        first_pose = self.reader.first_valid_pose()
        if first_pose is None:
            raise UserError(f"{self.reader.root}: no frame with a usable pose among {len(self.reader)} selected")
        runtime.init_taichi(self.config.pipeline.arch, self.config.pipeline.taichi_threads)
        system = SCFusion.around_first_camera(
            self.config, self.reader.world_to_map, first_pose, self.reader.floor_height
        )
        try:
            size = self.reader.image_size()
            warm_up_ms = system.warm_up(*size, self.reader.intrinsics, first_pose) if size is not None else 0.0
            playback = SensorPlayback(self.reader, self.rate_hz, self.config.pipeline.input_queue_size)
            loop = run_frames(system, playback, len(self.reader), self.progress)
            system.finish()
            return self._write_outputs(system, loop, started, warm_up_ms)
        finally:
            system.close()

    def _frame_counts(self, system: SCFusion, loop: LoopResult) -> FrameCounts:
        skipped = self.reader.skipped.total
        return FrameCounts(
            received=loop.delivered + loop.dropped + skipped,
            integrated=system.frames_integrated,
            dropped=loop.dropped,
            rejected=skipped + system.frames_rejected,
        )

    def _write_outputs(self, system: SCFusion, loop: LoopResult, started: str, warm_up_ms: float) -> RunResult:
        exported = system.export()
        written = outputs.write_map_files(self.folder, system.map, exported)
        written.append(outputs.write_config(self.folder, self.config))
        written += outputs.copy_ground_truth(self.folder, self.reader.root)
        timings = timings_document(system.timer, system.front_end_ms, self._frame_counts(system, loop))
        written.append(outputs.write_timings(self.folder, timings))
        reasons = dict(self.reader.skipped.reasons)
        if system.frames_rejected:
            reasons["unusable camera (refused by the map)"] = system.frames_rejected
        facts = RunFacts(
            source=self.source, folder=str(self.folder), started=started, wall_s=loop.wall_s,
            rate_hz=self.rate_hz, warm_up_ms=warm_up_ms, interrupted=loop.interrupted, mapping_only=system.mapping_only,
            skip_reasons=reasons, map_counts=outputs.map_counts(system.map, exported),
            outputs=(*written, "summary.md"),
        )
        off = stages_off(self.config)
        outputs.write_summary(self.folder, summary_markdown(facts, timings, off))
        return RunResult(self.folder, timings, facts, off)
