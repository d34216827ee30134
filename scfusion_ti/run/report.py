"""What a run tells people: the runtime table in the layout of the paper's (stage, mean, std,
p95, count), as a rich table for the terminal and as markdown for summary.md."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rich.table import Table

from scfusion_ti.config import Config
from scfusion_ti.pipeline import COMPLETION, CRF, STAGES, SUBMAP_EXTRACTION, SUBMAP_FUSION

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


def stages_off(config: Config) -> set[str]:
    if not config.pipeline.completion:
        return {SUBMAP_EXTRACTION, COMPLETION, SUBMAP_FUSION, CRF}
    return set() if config.crf.enabled else {CRF}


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
    skip_reasons: dict[str, int] = field(default_factory=dict)
    map_counts: dict[str, int] = field(default_factory=dict)  # active blocks, voxels by state
    outputs: tuple[str, ...] = ()


def _cells(summary: dict[str, float | int], off: bool) -> list[str]:
    if off:
        return ["off", "", "", ""]
    return [f"{summary['mean_ms']:.3f}", f"{summary['std_ms']:.3f}", f"{summary['p95_ms']:.3f}", str(summary.get("count", ""))]


def runtime_rows(timings: dict[str, Any], off: set[str]) -> list[list[str]]:
    """[stage title, mean, std, p95, count] per stage, then the per-frame row."""
    rows = [[STAGE_TITLES[name], *_cells(timings["stages"][name], name in off)] for name in STAGES]
    frames = timings["frames"]["integrated"]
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
    line = (f"{frames['received']} received, {frames['integrated']} integrated, "
            f"{frames['dropped']} dropped, {frames['rejected']} rejected")
    if skip_reasons:
        line += " (" + ", ".join(f"{count} {reason}" for reason, count in sorted(skip_reasons.items())) + ")"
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
        f"- mode: {MAPPING_ONLY_NOTE if facts.mapping_only else 'mapping and semantic completion'}",
        f"- playback: {rate_text(facts.rate_hz)}, after a {facts.warm_up_ms:.0f} ms kernel warm-up",
        f"- frames: {frames_line(frames, facts.skip_reasons)}",
    ]
    if facts.interrupted:
        lines.append("- **interrupted** (Ctrl-C): the outputs hold the frames integrated until then")
    if facts.map_counts:
        lines.append("- map: " + ", ".join(f"{count} {name}" for name, count in facts.map_counts.items()))
    lines += ["", "## Runtime (ms per call)", "", "| Stage | mean ms | std ms | p95 ms | count |", "|---|---:|---:|---:|---:|"]
    lines += ["| " + " | ".join(row) + " |" for row in runtime_rows(timings, off)]
    if facts.outputs:
        lines += ["", "## Files", ""] + [f"- `{name}`" for name in facts.outputs]
    return "\n".join(lines) + "\n"
