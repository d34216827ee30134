"""Benchmark baselines and the regression gate behind `scfusion accuracy --save-baseline / --baseline`.

A *record* (the JSON a baseline file holds) is one benchmark: per protocol, method and room, every score
the benchmark computed for that room (scene_scores of its confusions: per-class IoU, precision and
recall on -s and -f, their means, the geometric completion scores) and every number the run's
timings.json and benchmark_job.json hold (latency, frame and completion counts, the run's seconds),
together with what produced it: the protocol's definition (trajectory frames, every, sync, rate), the
rooms, the methods, and the identity (--set settings, the resolved config, the weights' sha256, the
scfusion version, the command, the machine).

`compare` gates a new record against a baseline, per protocol, method and metric on the mean over the
baseline's rooms:
- quality: the IoU family (per-class IoU and its mean on -s and -f, the geometric IoU on all voxels and
  on those never observed) fails when it drops by more than `tolerance` (absolute). Precision and recall
  are compared and reported but not gated: a completion that fills more trades one for the other, and
  IoU is what the paper's table ranks by.
- latency: the front-end's mean and p95 per frame and the network's mean per sub-map fail when new/old
  exceeds `latency_tolerance` (0: reported, never failed; a baseline from another machine).
Improvements never fail.

What must match (`check_compatible`), because a pass would otherwise be hollow: every protocol of the
baseline was run with the same definition, and every method and room of the baseline was run. Extra
protocols, methods or rooms are compared nowhere and said so; different settings, config, weights or
version are said, not refused: they are what a gate is for.

Load and save are the only I/O besides `load_runs` (the run folders' files); the rest is dicts in,
dicts and dataclasses out.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

import numpy as np

from scfusion_ti.bench.scene import JOB_FILE
from scfusion_ti.bench.scene_plan import CONFUSIONS_FILE, Job, Protocol, load_confusions
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scene import scene_scores

FORMAT = "scfusion-benchmark-baseline"
FORMAT_VERSION = 1
COMPARISON_FILE = "baseline_comparison.json"  # written beside the runs by the command

# The quality metrics that fail the gate (flattened keys of scene_scores); the others are reported.
GATED_QUALITY = re.compile(r"^(surface|filled)\.IoU\.[^.]+$|^geometric\.[^.]+\.IoU$")
# The latency metrics that fail the gate (flattened keys of timings.json): what a user waits for.
GATED_LATENCY = ("per_frame.mean_ms", "per_frame.p95_ms", "stages.completion.mean_ms")
# A drop of exactly `tolerance` passes although float rounding makes it a hair larger.
_EPSILON = 1e-9

Metrics = dict[str, Optional[float]]


# --- building a record ---------------------------------------------------------------------------

def flatten(tree: Mapping[str, Any], prefix: str = "") -> Metrics:
    """The numeric leaves of a nested dict as {"a.b.c": value}; None stays (a class absent from the
    ground truth), strings are skipped (e.g. timings' colour mode), booleans too."""
    flat: Metrics = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{dotted}."))
        elif value is None:
            flat[dotted] = None
        elif isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
            flat[dotted] = None if math.isnan(float(value)) else float(value)
    return flat


def run_metrics(scores: Mapping[str, Any], timings: Optional[Mapping[str, Any]] = None,
                seconds: Optional[float] = None) -> dict[str, Metrics]:
    """One run's entry in a record: its scene scores as "quality", its timings.json and the run's
    wall seconds (benchmark_job.json) as "latency"."""
    latency = flatten(timings or {})
    if seconds is not None:
        latency["run.seconds"] = float(seconds)
    return {"quality": flatten(scores), "latency": latency}


def protocol_definition(protocol: Protocol) -> dict[str, Any]:
    """What a protocol runs, as JSON: the part that must match between a baseline and a new run."""
    return asdict(protocol)


def protocol_entry(protocol: Protocol, seeds: Iterable[int], methods: Mapping[str, str],
                   runs: Optional[Mapping[str, Mapping[str, Any]]] = None) -> dict[str, Any]:
    """A record's section for one protocol: definition, rooms, {method key: label}, and the runs
    ({method: {room: run_metrics}}; empty for a plan not yet run)."""
    return {"definition": protocol_definition(protocol), "rooms": sorted(int(seed) for seed in seeds),
            "methods": dict(methods), "runs": {method: dict(rooms) for method, rooms in (runs or {}).items()}}


def new_record(identity: Mapping[str, Any], protocols: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """A whole record: the identity (`identity()`) and {protocol key: protocol_entry}."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "identity": dict(identity),
            "protocols": dict(protocols)}


def identity(version: str, command: str, settings: Iterable[str], config: Mapping[str, Any],
             weights: Mapping[str, Any], machine: str, created: str) -> dict[str, Any]:
    """What produced a record, for a reader and for `identity_notes`."""
    return {"scfusion": version, "command": command, "settings": list(settings), "config": dict(config),
            "weights": dict(weights), "machine": machine, "created": created}


def weights_identity(path: Path, shipped: bool) -> dict[str, Any]:
    """The weights as a name and the sha256 of the file's bytes (a retrained network changes it)."""
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest() if Path(path).is_file() else None
    return {"name": f"{Path(path).name} (shipped)" if shipped else str(path), "sha256": digest}


def shipped_weights_path() -> Path:
    """completion.predictor.SHIPPED_CHECKPOINT, without importing torch (seconds) into the benchmark's
    own process, which never runs the network (a test keeps the two equal)."""
    return Path(__file__).resolve().parents[1] / "weights" / "completion.pt"


def load_runs(jobs: Iterable[Job], out: Path) -> dict[str, dict[str, dict[str, Metrics]]]:
    """{method key: {room: run_metrics}} of the jobs' finished runs (those with scores) under `out`."""
    runs: dict[str, dict[str, dict[str, Metrics]]] = {}
    for job in jobs:
        folder = job.folder(out)
        if not (folder / CONFUSIONS_FILE).is_file():
            continue
        scores = scene_scores(load_confusions(folder / CONFUSIONS_FILE))
        timings = _read_json(folder / "timings.json")
        seconds = _read_json(folder / JOB_FILE).get("seconds")
        runs.setdefault(job.method.key, {})[str(job.seed)] = run_metrics(scores, timings, seconds)
    return runs


def _read_json(path: Path) -> dict[str, Any]:
    # A run folder without the file (an older run) records no latency rather than failing the gate.
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


# --- files ---------------------------------------------------------------------------------------

def save_baseline(path: Path, record: Mapping[str, Any]) -> None:
    """Write a record as a baseline file (indented JSON, a trailing newline: diffs read well)."""
    try:
        Path(path).write_text(json.dumps(record, indent=1, sort_keys=False) + "\n")
    except OSError as error:
        raise UserError(f"{path}: cannot write the baseline ({error.strerror or error})") from None


def load_baseline(path: Path) -> dict[str, Any]:
    """A baseline file, checked for shape; a missing, unreadable or malformed file is a UserError
    naming it."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: baseline file not found")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as error:
        raise UserError(f"{path}: cannot read the baseline ({error})") from None
    except ValueError as error:
        raise UserError(f"{path}: not a benchmark baseline (invalid JSON: {error})") from None
    problem = record_problem(record)
    if problem:
        raise UserError(f"{path}: not a usable benchmark baseline ({problem})")
    return record


def record_problem(record: Any) -> Optional[str]:
    """What is wrong with a record's shape, or None: the comparison then never meets a KeyError."""
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        return f"expected \"format\": \"{FORMAT}\""
    if record.get("format_version") != FORMAT_VERSION:
        return f"format_version {record.get('format_version')!r}, this scfusion reads {FORMAT_VERSION}"
    if not isinstance(record.get("identity"), dict):
        return "no identity"
    protocols = record.get("protocols")
    if not isinstance(protocols, dict) or not protocols:
        return "no protocols"
    for key, entry in protocols.items():
        problem = _entry_problem(entry)
        if problem:
            return f"protocol {key}: {problem}"
    return None


def _entry_problem(entry: Any) -> Optional[str]:
    if not isinstance(entry, dict) or not isinstance(entry.get("definition"), dict):
        return "no definition"
    rooms, methods, runs = entry.get("rooms"), entry.get("methods"), entry.get("runs")
    if not isinstance(rooms, list) or not all(isinstance(room, int) for room in rooms):
        return "rooms must be a list of seeds"
    if not isinstance(methods, dict) or not isinstance(runs, dict):
        return "no methods or runs"
    for method, by_room in runs.items():
        if not isinstance(by_room, dict):
            return f"runs of {method} are not a mapping of rooms"
        for room, run in by_room.items():
            if not isinstance(run, dict) or not all(_is_metrics(run.get(kind)) for kind in ("quality", "latency")):
                return f"{method} room {room}: quality and latency must map names to numbers"
    return None


def _is_metrics(value: Any) -> bool:
    return isinstance(value, dict) and all(
        v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in value.values())


# --- what must match -----------------------------------------------------------------------------

def check_compatible(baseline: Mapping[str, Any], record: Mapping[str, Any]) -> list[str]:
    """Notes on what the baseline does not cover; a UserError when the record (a plan or a finished
    run) does not cover the baseline: a protocol not run or defined differently, a method or room of
    the baseline not run."""
    notes: list[str] = []
    new_protocols = record["protocols"]
    for key, old in baseline["protocols"].items():
        if key not in new_protocols:
            raise UserError(f"baseline protocol {key} ({old['definition'].get('label')}) was not run "
                            f"(this run: {', '.join(new_protocols)})")
        new = new_protocols[key]
        _check_definition(key, old["definition"], new["definition"])
        _check_covered(key, "method", list(old["methods"]), list(new["methods"]), "--method")
        _check_covered(key, "room", old["rooms"], new["rooms"], "--rooms/--first-seed")
        extra_methods = [m for m in new["methods"] if m not in old["methods"]]
        extra_rooms = [r for r in new["rooms"] if r not in old["rooms"]]
        if extra_methods or extra_rooms:
            notes.append(f"{key}: not in the baseline, so not gated: "
                         + "; ".join(part for part in (_listed("method", extra_methods), _listed("room", extra_rooms))
                                     if part))
    for key in new_protocols:
        if key not in baseline["protocols"]:
            notes.append(f"protocol {key} is not in the baseline, so not gated")
    return notes


def _check_definition(key: str, old: Mapping[str, Any], new: Mapping[str, Any]) -> None:
    # The label is prose; what the runs did is in the other fields.
    differing = [name for name in ("trajectory_frames", "every", "sync", "rate_hz")
                 if old.get(name) != new.get(name)]
    if differing:
        raise UserError(f"protocol {key} differs from the baseline's: "
                        + ", ".join(f"{name} {new.get(name)!r} (baseline {old.get(name)!r})" for name in differing))


def _check_covered(key: str, what: str, old: list, new: list, flag: str) -> None:
    missing = [item for item in old if item not in new]
    if missing:
        raise UserError(f"{key}: the baseline's {_listed(what, missing)} not run here ({flag}); "
                        f"a gate passes only on what it guards")


def _listed(what: str, items: list) -> str:
    if not items:
        return ""
    return f"{what}{'s' if len(items) > 1 else ''} {', '.join(map(str, items))}"


def identity_notes(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """What differs between two records' identities (settings, config keys, weights, version,
    machine): said beside the gate's verdict, never refused."""
    notes = []
    if old.get("settings") != new.get("settings"):
        notes.append(f"--set differs: {_settings(new.get('settings'))} (baseline {_settings(old.get('settings'))})")
    old_config, new_config = flatten_config(old.get("config") or {}), flatten_config(new.get("config") or {})
    changed = sorted(key for key in old_config.keys() | new_config.keys() if old_config.get(key) != new_config.get(key))
    if changed:
        shown = ", ".join(f"{key} {new_config.get(key)!r} (baseline {old_config.get(key)!r})" for key in changed[:4])
        notes.append(f"config differs: {shown}" + (f" and {len(changed) - 4} more" if len(changed) > 4 else ""))
    old_weights, new_weights = old.get("weights") or {}, new.get("weights") or {}
    if old_weights.get("sha256") != new_weights.get("sha256"):
        notes.append(f"weights differ: {new_weights.get('name')} sha256 {str(new_weights.get('sha256'))[:12]} "
                     f"(baseline {old_weights.get('name')} {str(old_weights.get('sha256'))[:12]})")
    if old.get("scfusion") != new.get("scfusion"):
        notes.append(f"scfusion {new.get('scfusion')} (baseline {old.get('scfusion')})")
    if old.get("machine") != new.get("machine"):
        notes.append(f"baseline recorded on another machine ({old.get('machine')}): latency ratios compare machines")
    return notes


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A config dict as {"section.key": value}, lists kept whole (map.extent is one setting)."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _settings(settings: Any) -> str:
    return " ".join(f"--set {s}" for s in settings) if settings else "none"


# --- the comparison ------------------------------------------------------------------------------

@dataclass(frozen=True)
class MetricDelta:
    """One metric of one method, the mean over the baseline's rooms, old and new."""

    protocol: str
    method: str
    metric: str  # flattened key, e.g. "filled.IoU.Wall", "per_frame.p95_ms"
    kind: str  # "quality" or "latency"
    gated: bool
    old: Optional[float]
    new: Optional[float]
    failed: bool
    per_room: dict[str, dict[str, Optional[float]]] = field(default_factory=dict)

    @property
    def delta(self) -> Optional[float]:
        return None if self.old is None or self.new is None else self.new - self.old

    @property
    def ratio(self) -> Optional[float]:
        """new / old (latency); None when the baseline's value is 0 (a stage that did not run)."""
        return None if self.old is None or self.new is None or self.old == 0 else self.new / self.old


@dataclass(frozen=True)
class Comparison:
    """Every metric's delta, the notes on what differs or was not compared, and the tolerances."""

    deltas: list[MetricDelta]
    notes: list[str]
    tolerance: float
    latency_tolerance: float

    @property
    def failures(self) -> list[MetricDelta]:
        return [delta for delta in self.deltas if delta.failed]

    @property
    def passed(self) -> bool:
        return not self.failures


def check_tolerances(tolerance: float, latency_tolerance: float) -> None:
    """UserError unless the tolerance is >= 0 and the latency tolerance 0 (off) or a ratio >= 1."""
    if not tolerance >= 0:
        raise UserError(f"--tolerance must be >= 0 (an absolute drop in IoU; got {tolerance})")
    if not (latency_tolerance == 0 or latency_tolerance >= 1):
        raise UserError(f"--latency-tolerance must be 0 (not gated) or a ratio >= 1 (got {latency_tolerance})")


def compare(baseline: Mapping[str, Any], record: Mapping[str, Any], tolerance: float = 0.01,
            latency_tolerance: float = 1.5) -> Comparison:
    """Gate `record` against `baseline` (both records; `check_compatible` raises first on a mismatch)."""
    check_tolerances(tolerance, latency_tolerance)
    notes = check_compatible(baseline, record) + identity_notes(baseline["identity"], record["identity"])
    deltas: list[MetricDelta] = []
    for key, old in baseline["protocols"].items():
        new = record["protocols"][key]
        for method in old["methods"]:
            old_runs, new_runs = old["runs"].get(method, {}), new["runs"].get(method, {})
            rooms = [str(room) for room in old["rooms"] if str(room) in old_runs]
            if not rooms:
                notes.append(f"{key} {method}: the baseline holds no finished room, nothing compared")
                continue
            missing = [room for room in rooms if room not in new_runs]
            if missing:
                raise UserError(f"{key} {method}: no finished run for room(s) {', '.join(missing)} to compare")
            for kind in ("quality", "latency"):
                deltas += _method_deltas(key, method, kind, {r: old_runs[r][kind] for r in rooms},
                                         {r: new_runs[r][kind] for r in rooms}, tolerance, latency_tolerance)
    return Comparison(deltas, notes, tolerance, latency_tolerance)


def _method_deltas(protocol: str, method: str, kind: str, old: Mapping[str, Metrics], new: Mapping[str, Metrics],
                   tolerance: float, latency_tolerance: float) -> list[MetricDelta]:
    metrics = dict.fromkeys(name for room in old.values() for name in room)  # baseline order, every metric
    deltas = []
    for metric in metrics:
        per_room = {room: {"old": old[room].get(metric), "new": new[room].get(metric)} for room in old}
        # Rooms where both have the metric: a class absent from a room's ground truth has no IoU there.
        both = [values for values in per_room.values() if values["old"] is not None and values["new"] is not None]
        measured_before = any(values["old"] is not None for values in per_room.values())
        old_mean = _mean(v["old"] for v in both) if both else None
        new_mean = _mean(v["new"] for v in both) if both else None
        gated = bool(GATED_QUALITY.match(metric)) if kind == "quality" else metric in GATED_LATENCY
        failed = gated and _fails(kind, old_mean, new_mean, measured_before, tolerance, latency_tolerance)
        deltas.append(MetricDelta(protocol, method, metric, kind, gated, old_mean, new_mean, failed, per_room))
    return deltas


def _mean(values: Iterable[Optional[float]]) -> float:
    return float(np.mean([float(v) for v in values if v is not None]))


def _fails(kind: str, old: Optional[float], new: Optional[float], measured_before: bool, tolerance: float,
           latency_tolerance: float) -> bool:
    if kind == "quality":
        if old is None:  # measured before but in no room now: the score is gone, which is a drop
            return measured_before
        return new - old < -tolerance - _EPSILON
    if latency_tolerance == 0 or old is None or old <= 0:
        return False  # not gated, or a stage that did not run in the baseline
    return new / old > latency_tolerance + _EPSILON


# --- reporting -----------------------------------------------------------------------------------

def failure_line(comparison: Comparison, baseline_name: str, shown: int = 4) -> str:
    """One line naming what dropped (or slowed down) beyond the tolerances, the worst first."""
    failures = comparison.failures
    quality = sorted((d for d in failures if d.kind == "quality"), key=lambda d: d.delta if d.delta is not None else -1)
    latency = sorted((d for d in failures if d.kind == "latency"), key=lambda d: -(d.ratio or math.inf))
    parts = []
    if quality:
        parts.append(f"{len(quality)} quality metric(s) dropped by more than {comparison.tolerance:g}: "
                     + _worst(quality, shown, _quality_text))
    if latency:
        parts.append(f"{len(latency)} latency metric(s) above {comparison.latency_tolerance:g}x: "
                     + _worst(latency, shown, _latency_text))
    return f"benchmark gate failed against {baseline_name}: " + "; ".join(parts)


def _worst(deltas: list[MetricDelta], shown: int, text) -> str:
    listed = ", ".join(text(delta) for delta in deltas[:shown])
    return listed + (f" and {len(deltas) - shown} more" if len(deltas) > shown else "")


def _quality_text(delta: MetricDelta) -> str:
    if delta.new is None:
        return f"{delta.method} {delta.metric} no longer measured"
    return f"{delta.method} {delta.metric} {delta.old:.3f} -> {delta.new:.3f} ({delta.delta:+.3f})"


def _latency_text(delta: MetricDelta) -> str:
    return f"{delta.method} {delta.metric} {delta.old:.1f} -> {delta.new:.1f} ({delta.ratio:.2f}x)"


def pass_line(comparison: Comparison, baseline_name: str) -> str:
    """One line for a gate that passed: what was gated and how much improved."""
    quality = [d for d in comparison.deltas if d.gated and d.kind == "quality" and d.delta is not None]
    improved = sum(1 for d in quality if d.delta > comparison.tolerance)
    latency = [d for d in comparison.deltas if d.gated and d.kind == "latency" and d.ratio is not None]
    gate = (f"within {comparison.latency_tolerance:g}x" if comparison.latency_tolerance
            else "reported, not gated (--latency-tolerance 0)")
    return (f"benchmark gate passed against {baseline_name}: {len(quality)} quality metrics within "
            f"{comparison.tolerance:g} ({improved} improved by more), {len(latency)} latency metrics {gate}")


def comparison_json(comparison: Comparison, baseline_name: str) -> dict[str, Any]:
    """The whole comparison, with each metric's per-room values, for the file beside the runs."""
    return {
        "baseline": baseline_name, "passed": comparison.passed, "tolerance": comparison.tolerance,
        "latency_tolerance": comparison.latency_tolerance, "notes": comparison.notes,
        "metrics": [{**asdict(delta), "delta": delta.delta, "ratio": delta.ratio} for delta in comparison.deltas],
    }
