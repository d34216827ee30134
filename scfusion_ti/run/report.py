"""What a run tells people: the runtime table in the layout of the paper's (stage, mean, std,
p95, count), as a rich table for the terminal and as markdown for summary.md."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rich.table import Table

from scfusion_ti.config import Config
from scfusion_ti.stages import COMPLETION, CRF, STAGES, SUBMAP_EXTRACTION, SUBMAP_FUSION

STAGE_TITLES = {
    "input_processing": "Input processing",
    "mapping": "Mapping",
    "submap_extraction": "Sub-map extraction",
    "completion": "Semantic scene completion",
    "submap_fusion": "Sub-map fusion",
    "crf": "CRF regularization",
}
PER_FRAME_TITLE = "Average per frame (front-end)"
MAPPING_ONLY_NOTE = "mapping only: semantic completion is off (--no-completion), so no labels are predicted"


OWNER_EXTRA_TITLES = {
    "covering": "covering and staleness",
    "pop_due": "due queue: re-measuring the box to hand over",
    "crf_snapshot": "CRF snapshot",
    "crf_write_back": "CRF write-back",
    "colour": "colour integration (RGB into the colour layer)",
}


def stages_off(config: Config) -> set[str]:
    if not config.pipeline.completion:
        return {SUBMAP_EXTRACTION, COMPLETION, SUBMAP_FUSION, CRF}
    crf_runs = config.crf.enabled and config.fusion.mode == "gated"  # naive fusion has no CRF
    return set() if crf_runs else {CRF}


def mode_text(config: Config) -> str:
    if not config.pipeline.completion:
        return MAPPING_ONLY_NOTE
    parts = [
        "synchronous completion (every due sub-map before the next frame)" if config.pipeline.sync_completion
        else "asynchronous completion",
        f"{config.fusion.mode} fusion",
        "CRF on" if CRF not in stages_off(config) else "CRF off",
        f"{config.submap.covering} covering",
    ]
    return "mapping and semantic completion: " + ", ".join(parts)


def completion_line(completion: dict[str, Any]) -> str:
    return (f"{completion['submaps']} sub-maps completed ({completion['per_second']:.2f} per second), "
            f"lag mean {completion['lag_frames_mean']:.1f} frames, p95 {completion['lag_frames_p95']:.1f}; "
            f"{completion['queue_dropped']} dropped from the due queue, {completion['worker_errors']} worker errors")


def stop_text(signal_name: str) -> str:
    """How the summary names the signal that stopped a run."""
    return "Ctrl-C" if signal_name == "SIGINT" else signal_name


@dataclass(frozen=True)
class RunFacts:
    """What a run was and what it made, for the summary."""

    source: str
    folder: str
    started: str  # ISO date and time
    wall_s: float
    rate_hz: float
    warm_up_ms: float  # kernel compilation before playback started, not in the timings
    interrupted: bool
    mapping_only: bool
    stopped_by: str = "SIGINT"  # the signal that interrupted the run (SIGINT: Ctrl-C), if it was
    skip_reasons: dict[str, int] = field(default_factory=dict)
    map_counts: dict[str, int] = field(default_factory=dict)  # active blocks, voxels by state
    outputs: tuple[str, ...] = ()
    mode: str = MAPPING_ONLY_NOTE
    network: str = ""  # the completion network that ran (variant, width, step, file)
    threads: str = ""  # Taichi and torch thread counts
    backend_counts: dict[str, int] = field(default_factory=dict)  # voxels completed, CRF written / skipped
    owner_extras: dict[str, dict[str, float | int]] = field(default_factory=dict)  # other owner work, ms
    warnings: tuple[str, ...] = ()  # about the input as a whole (depth implausible for its units, a truncated .sens)
    resumed_from: str = ""  # the run this one continued, if it did (--resume)
    colour: str = ""  # with output.colour = rgb: how many frames brought colour
    stream: str = ""  # the stream perturbations that were on (stream section), if any
    # Why the run failed though it ran to its end (no frame integrated, completion failed), one
    # line, or "": `scfusion run` then exits non-zero (runners/run_cmd.py, RUN_FAILED_EXIT).
    failure: str = ""
    queued_left: int = 0  # due sub-maps still queued when the run was stopped (run.json's resume point has them)


def _cells(summary: dict[str, float | int], off: bool) -> list[str]:
    if off:
        return ["off", "", "", ""]
    return [f"{summary['mean_ms']:.3f}", f"{summary['std_ms']:.3f}", f"{summary['p95_ms']:.3f}", str(summary.get("count", ""))]


def runtime_rows(timings: dict[str, Any], off: set[str]) -> list[list[str]]:
    """[stage title, mean, std, p95, count] per stage, then the per-frame row."""
    rows = [[STAGE_TITLES[name], *_cells(timings["stages"][name], name in off)] for name in STAGES]
    frames = timings["frames"]["integrated"] + timings["frames"]["empty"]  # every frame the front-end processed
    rows.append([PER_FRAME_TITLE, *_cells({**timings["per_frame"], "count": frames}, off=False)])
    return rows


def runtime_table(timings: dict[str, Any], off: set[str], title: str = "Runtime (ms per call)") -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("Stage")
    for name in ("mean ms", "std ms", "p95 ms", "count"):
        table.add_column(name, justify="right")
    rows = runtime_rows(timings, off)
    for row in rows[:-1]:
        table.add_row(*row)
    table.add_section()
    table.add_row(*rows[-1], style="bold")
    return table


def frames_line(frames: dict[str, int], skip_reasons: dict[str, int]) -> str:
    line = (f"{frames['received']} received, {frames['integrated']} integrated, {frames['empty']} empty, "
            f"{frames['dropped']} dropped, {frames['rejected']} rejected, {frames['skipped']} skipped")
    if skip_reasons:
        line += " (" + ", ".join(f"{count} {reason}" for reason, count in sorted(skip_reasons.items())) + ")"
    if frames.get("upstream_dropped"):  # .get: documents written before the count existed
        line += f"; {frames['upstream_dropped']} more lost upstream (stream.drop_probability), not received"
    return line


def rate_text(rate_hz: float) -> str:
    return "as fast as possible (--rate 0)" if rate_hz <= 0 else f"{rate_hz:g} Hz sensor playback"


def summary_markdown(facts: RunFacts, timings: dict[str, Any], off: set[str]) -> str:
    frames = timings["frames"]
    fps = frames["integrated"] / facts.wall_s if facts.wall_s > 0 else 0.0
    lines = [
        "# scfusion run",
        "",
        f"- source: `{facts.source}`",
        f"- started: {facts.started}, {facts.wall_s:.1f} s wall time ({fps:.1f} integrated frames/s)",
        f"- mode: {facts.mode}",
        f"- playback: {rate_text(facts.rate_hz)}, after a {facts.warm_up_ms:.0f} ms warm-up (kernels, network)",
        f"- frames: {frames_line(frames, facts.skip_reasons)}",
    ]
    if facts.resumed_from:
        lines.append(f"- resumed from {facts.resumed_from}")
    if facts.threads:
        lines.append(f"- threads: {facts.threads}")
    if facts.colour:
        lines.append(f"- colour: {facts.colour}")
    if facts.stream:
        lines.append(f"- stream perturbed: {facts.stream} (stream.csv)")
    if not facts.mapping_only:
        lines.append(f"- network: {facts.network}")
        lines.append(f"- completion: {completion_line(timings['completion'])}")
        if facts.backend_counts:
            lines.append("- back-end: " + ", ".join(f"{count} {name}" for name, count in facts.backend_counts.items()))
    lines += [f"- **warning**: {warning}" for warning in facts.warnings]
    if facts.failure:
        lines.append(f"- **failed**: {facts.failure}")
    if facts.interrupted:
        lines.append(f"- **interrupted** ({stop_text(facts.stopped_by)}): the outputs hold the frames integrated "
                     "until then" + (f"; {facts.queued_left} due sub-maps were still queued (recorded in run.json: "
                                     "`--resume` completes them)" if facts.queued_left else ""))
    if facts.map_counts:
        lines.append("- map: " + ", ".join(f"{count} {name}" for name, count in facts.map_counts.items()))
    lines += ["", "## Runtime (ms per call)", "", "| Stage | mean ms | std ms | p95 ms | count |", "|---|---:|---:|---:|---:|"]
    lines += ["| " + " | ".join(row) + " |" for row in runtime_rows(timings, off)]
    if facts.owner_extras:
        lines += ["", "Completion and CRF run on the worker thread; the front-end time per frame includes the "
                  "owner's extraction and fusion and this other owner-side work (ms per call):", ""]
        lines += [f"- {OWNER_EXTRA_TITLES.get(name, name)}: mean {summary['mean_ms']:.3f}, p95 {summary['p95_ms']:.3f}, "
                  f"count {summary['count']}" for name, summary in facts.owner_extras.items()]
    if facts.outputs:
        lines += ["", "## Files", ""] + [f"- `{name}`" for name in facts.outputs]
    return "\n".join(lines) + "\n"
