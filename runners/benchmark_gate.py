"""`scfusion accuracy --save-baseline / --baseline`: the command line's side of the regression gate
(the records and the comparison: scfusion_ti/bench/baseline.py). `open_gate` loads the baseline and
checks the plan against it before any run (a wrong baseline costs seconds, not the runs);
`close_gate`, after the runs, saves the record, prints the deltas and the verdict, and exits 1 when
a metric dropped beyond the tolerance."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Sequence

import typer
from rich.console import Console
from rich.table import Table

from scfusion_ti import __version__
from scfusion_ti.bench import baseline as gate_logic
from scfusion_ti.bench.scene import machine_description
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.config import config_to_dict
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.metrics import TABLE_COLUMNS
from scfusion_ti.text import printable

if TYPE_CHECKING:
    from scfusion_ti.bench.scene_plan import Job, Method, Protocol

TABLE_WIDTH = 200  # logs and pipes get the whole table; a terminal keeps its own width


@dataclass(frozen=True)
class Gate:
    baseline_path: Optional[Path]
    baseline: Optional[dict[str, Any]]
    save_path: Optional[Path]
    tolerance: float
    latency_tolerance: float
    identity: dict[str, Any]
    methods: dict[str, str]  # key: label, as run


def open_gate(baseline_path: Optional[Path], save_path: Optional[Path], tolerance: float, latency_tolerance: float,
              plan: Sequence[tuple[Protocol, list[int]]], methods: Sequence[Method], checkpoint: Optional[Path],
              settings: Sequence[str], command: str) -> Optional[Gate]:
    """None without --baseline and --save-baseline; else the gate, with the baseline loaded and the
    plan (protocols with their seeds, methods) checked against it: a UserError before any run."""
    if baseline_path is None and save_path is None:
        return None
    gate_logic.check_tolerances(tolerance, latency_tolerance)
    if save_path is not None and not save_path.parent.is_dir():
        raise UserError(f"{save_path}: --save-baseline folder {save_path.parent} not found")
    baseline = gate_logic.load_baseline(baseline_path) if baseline_path is not None else None
    if baseline is not None:
        problem = _compares_nothing(baseline, latency_tolerance)
        if problem:
            raise UserError(f"{printable(baseline_path)}: the baseline compares nothing ({problem}); "
                            "make it again with --save-baseline")
    gate = Gate(baseline_path, baseline, save_path, tolerance, latency_tolerance,
                _identity(checkpoint, settings, command), {method.key: method.label for method in methods})
    if baseline is not None:
        planned = {protocol.key: gate_logic.protocol_entry(protocol, seeds, gate.methods) for protocol, seeds in plan}
        gate_logic.check_compatible(baseline, gate_logic.new_record(gate.identity, planned))
    return gate


# A frame always takes time: a baseline whose front-end latency is 0 (or absent) would gate nothing.
_FRONT_END_LATENCY = ("per_frame.mean_ms", "per_frame.p95_ms")
_NETWORK_LATENCY, _NETWORK_COUNT = "stages.completion.mean_ms", "stages.completion.count"


def _compares_nothing(baseline: dict[str, Any], latency_tolerance: float) -> Optional[str]:
    """Why a (well-formed) baseline would let the gate pass without comparing anything, or None: a
    protocol without rooms or methods, a method without a finished room, a run without an IoU, and,
    with latency gated, a run whose front-end latency is missing or not above 0, or whose network
    latency is 0 although sub-maps were completed (a stage that did not run records 0 ms, count 0)."""
    for key, entry in baseline["protocols"].items():
        if not entry["rooms"] or not entry["methods"]:
            return f"protocol {key} has no {'rooms' if not entry['rooms'] else 'methods'}"
        for method in entry["methods"]:
            runs = entry["runs"].get(method) or {}
            finished = [str(room) for room in entry["rooms"] if str(room) in runs]
            if not finished:
                return f"protocol {key}, method {method}: no finished run"
            for room in finished:
                quality, latency = runs[room]["quality"], runs[room]["latency"]
                where = f"protocol {key}, method {method}, room {room}"
                if not any(value is not None and gate_logic.GATED_QUALITY.match(name) for name, value in quality.items()):
                    return f"{where}: no IoU among its quality metrics"
                if not latency_tolerance:
                    continue  # latency reported, not gated
                for metric in _FRONT_END_LATENCY:
                    value = latency.get(metric)
                    if value is None or not value > 0:
                        return f"{where}: latency {metric} is {value!r} (give --latency-tolerance 0 to leave latency ungated)"
                network, count = latency.get(_NETWORK_LATENCY), latency.get(_NETWORK_COUNT)
                if network is not None and not network > 0 and (network != 0 or count is None or count > 0):
                    completed = "an unrecorded number of" if count is None else f"{count:g}"
                    return f"{where}: latency {_NETWORK_LATENCY} is {network!r} with {completed} sub-maps completed"
    return None


def _identity(checkpoint: Optional[Path], settings: Sequence[str], command: str) -> dict[str, Any]:
    config = resolve_config(None, list(settings))
    # The weights every completing run loads: --checkpoint, else network.checkpoint, else the shipped ones.
    chosen = checkpoint if checkpoint is not None else config.network.checkpoint
    weights = (gate_logic.weights_identity(Path(chosen), shipped=False) if chosen is not None
               else gate_logic.weights_identity(gate_logic.shipped_weights_path(), shipped=True))
    return gate_logic.identity(__version__, command, settings, config_to_dict(config), weights,
                               machine_description(), time.strftime("%Y-%m-%d %H:%M %Z"))


def close_gate(gate: Optional[Gate], finished: Sequence[tuple[Protocol, list[Job]]], out: Path) -> None:
    """After the runs: save the record (--save-baseline), then compare with the baseline (--baseline),
    write the comparison beside the runs, print the deltas, and exit 1 if the gate failed."""
    if gate is None:
        return
    entries = {protocol.key: gate_logic.protocol_entry(protocol, sorted({job.seed for job in jobs}), gate.methods,
                                                       gate_logic.load_runs(jobs, out))
               for protocol, jobs in finished}
    record = gate_logic.new_record(gate.identity, entries)
    if gate.save_path is not None:
        gate_logic.save_baseline(gate.save_path, record)
        typer.echo(f"wrote baseline {printable(gate.save_path)}")
    if gate.baseline is None or gate.baseline_path is None:
        return
    comparison = gate_logic.compare(gate.baseline, record, gate.tolerance, gate.latency_tolerance)
    name = printable(gate.baseline_path)
    detail = out / gate_logic.COMPARISON_FILE
    detail.write_text(json.dumps(gate_logic.comparison_json(comparison, name), indent=1) + "\n")
    console = Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else TABLE_WIDTH)
    for key, entry in gate.baseline["protocols"].items():
        console.print(_quality_table(key, entry, comparison))
        console.print(_latency_table(key, entry, comparison))
    for note in comparison.notes:
        console.print(f"note: {note}")
    console.print(f"per-room detail: {printable(detail)}")
    if not comparison.passed:
        typer.echo(gate_logic.failure_line(comparison, name), err=True)
        raise typer.Exit(1)
    if not any(d.gated and d.kind == "quality" and d.delta is not None for d in comparison.deltas):
        # open_gate refuses such a baseline up front; this is the last guard against a hollow pass.
        raise UserError(f"{name}: the benchmark gate compared no quality metric; no verdict")
    console.print(gate_logic.pass_line(comparison, name))


def _quality_table(key: str, entry: dict[str, Any], comparison: gate_logic.Comparison) -> Table:
    """The IoU deltas in table 2's layout: a row per method for -s and -f, a column per class."""
    table = Table(title=f"{key}: IoU change against the baseline, mean over rooms {_rooms(entry)} "
                        f"(red: dropped by more than {comparison.tolerance:g}; green: improved by more)")
    for column in ("Method", *TABLE_COLUMNS, "Mean", "Geo IoU", "Geo IoU unobs."):
        table.add_column(column, justify="left" if column == "Method" else "right")
    found = {(d.method, d.metric): d for d in comparison.deltas if d.protocol == key and d.kind == "quality"}
    for suffix, part in (("-s", "surface"), ("-f", "filled")):
        for method, label in entry["methods"].items():
            cells = [_delta_cell(found.get((method, f"{part}.IoU.{column}")), comparison.tolerance)
                     for column in (*TABLE_COLUMNS, "Mean")]
            geometric = ["", ""]
            if part == "filled":  # one number per run, shown once as the benchmark's table does
                geometric = [_delta_cell(found.get((method, f"geometric.{scope}.IoU")), comparison.tolerance)
                             for scope in ("all", "unobserved")]
            table.add_row(f"{label} ({suffix})", *cells, *geometric)
    return table


def _delta_cell(delta: Optional[gate_logic.MetricDelta], tolerance: float) -> str:
    if delta is None or delta.delta is None:
        return "[bold red]gone[/]" if delta is not None and delta.failed else "-"
    text = f"{delta.delta:+.3f}"
    if delta.failed:
        return f"[bold red]{text}[/]"
    return f"[green]{text}[/]" if delta.delta > tolerance else text


def _latency_table(key: str, entry: dict[str, Any], comparison: gate_logic.Comparison) -> Table:
    """The gated latencies, baseline -> now in ms and the ratio, a row per method."""
    limit = (f"red: above {comparison.latency_tolerance:g}x" if comparison.latency_tolerance
             else "not gated: --latency-tolerance 0")
    table = Table(title=f"{key}: latency against the baseline, mean over rooms {_rooms(entry)} ({limit})")
    table.add_column("Method")
    for metric in gate_logic.GATED_LATENCY:
        table.add_column(metric, justify="right")
    found = {(d.method, d.metric): d for d in comparison.deltas if d.protocol == key and d.kind == "latency"}
    for method, label in entry["methods"].items():
        table.add_row(label, *(_latency_cell(found.get((method, metric))) for metric in gate_logic.GATED_LATENCY))
    return table


def _latency_cell(delta: Optional[gate_logic.MetricDelta]) -> str:
    if delta is None or delta.ratio is None:
        return "-"
    text = f"{delta.old:.1f} -> {delta.new:.1f} ms ({delta.ratio:.2f}x)"
    return f"[bold red]{text}[/]" if delta.failed else text


def _rooms(entry: dict[str, Any]) -> str:
    rooms = entry["rooms"]
    return f"{rooms[0]}..{rooms[-1]}" if len(rooms) > 2 else ", ".join(map(str, rooms))
