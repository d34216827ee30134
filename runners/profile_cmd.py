"""`scfusion profile SOURCE`: which input size and voxel size hold the sensor rate with completion on."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from runners.options import (
    BackendFlags,
    CameraSpeed,
    CheckpointOption,
    ConfigFile,
    CRFSwitch,
    Every,
    ScanPath,
    SetOverrides,
    SimSensor,
    UpAxis,
    parse_camera_speed,
    parse_scan_path,
    parse_sim_sensor,
)
from scfusion_ti.cli_support import reader_options, resolve_config
from scfusion_ti.config import replace
from scfusion_ti.errors import UserError
from scfusion_ti.bench.steal import cpu_times, steal_percent
from scfusion_ti.run.max_rate import find_max_rate, rate_range
from scfusion_ti.run.rate_sweep import parse_size, parse_sweep, write_sweep_plot
from scfusion_ti.sensor.registry import open_source
from sim_sensor.source import sim_seed

DEFAULT_SIZES = ("320x240", "640x480")
DEFAULT_VOXELS = (0.05, 0.08)


def profile(
    source: str = typer.Argument(..., help="A recorded sequence (ScanNet export or .sens, TUM, Redwood, 7-Scenes, Replica), or sim:SEED."),
    size: Optional[list[str]] = typer.Option(
        None, "--size", help="Input size WIDTHxHEIGHT (repeatable; default 320x240 and 640x480); depth is "
        "resized by nearest neighbour, the intrinsics scaled."
    ),
    voxel: Optional[list[float]] = typer.Option(
        None, "--voxel", help="Voxel size in metres (repeatable; default 0.05 and 0.08)."
    ),
    frames: int = typer.Option(
        150, "--frames", min=1, help="Frames per setting (--find-max-rate: at least this many per run, and above "
        "--frames / (2 x --max-lag-s) Hz as many as stream for twice the lag bound, so completion can be judged)."
    ),
    rate: float = typer.Option(30.0, "--rate", min=1.0, help="Sensor rate in Hz."),
    every: int = Every,
    up: Optional[str] = UpAxis,
    crf: Optional[bool] = CRFSwitch,
    checkpoint: Optional[Path] = CheckpointOption,
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the rows to this JSON file."),
    find_max_rate: bool = typer.Option(
        False, "--find-max-rate", help="Instead of one rate: find, by bisection over live runs, the highest rate at "
        "which the front-end drops no frame (p95 within the frame budget) and, separately, at which completion's "
        "mean lag stays within --max-lag-s (default setting: 640x480, 0.05 m)."
    ),
    max_lag_s: float = typer.Option(
        3.0, "--max-lag-s", min=0.0, help="The completion lag bound, s (--find-max-rate's criterion; the "
        "'limited by' column weighs completion's lag against it)."
    ),
    verify: bool = typer.Option(
        False, "--verify", help="--find-max-rate: then check each answer by two more runs at the rate found and "
        "two at 20 % above it (the first should hold, the second fail)."
    ),
    repeats: int = typer.Option(
        1, "--repeats", min=1, help="--find-max-rate: live runs per rate tried; a rate holds only if every one does "
        "(2: a steadier, more conservative answer, twice the time)."
    ),
    range_repeats: int = typer.Option(
        3, "--range-repeats", min=0, help="--find-max-rate: then this many runs at the rate found, above and below "
        "it, for the range and the rate to plan with (the highest rate every one of them held; 0: no range)."
    ),
    sensor: Optional[str] = SimSensor,
    camera_speed: Optional[float] = CameraSpeed,
    path: Optional[str] = ScanPath,
    sweep: Optional[list[str]] = typer.Option(
        None, "--sweep", help="--find-max-rate over one setting, the others at their defaults: AXIS=V1,V2,... with "
        "AXIS sensor (sim:), size, voxel, speed (the camera k times faster: sim: renders the walk k times faster, a "
        "recording plays every k-th frame, k whole) or threads (the completion worker's torch threads); repeatable, one axis at a time."
    ),
    plot: Optional[Path] = typer.Option(None, "--plot", help="--sweep: also draw the rates held per setting (PNG)."),
    decode_live: bool = typer.Option(
        False, "--decode-live", help="Decode the recording during each run, in the playback thread, as `scfusion run "
        "--rate` does (default: decoded once before the runs, as a live sensor hands over images: the timings are "
        "then the system's, not the PNG decoder's)."
    ),
) -> None:
    """Short live runs with completion on at the sensor rate, one per input size and voxel size:
    whether the front-end holds the rate (no frame dropped, p95 within 1000 / rate ms), the front-end
    mean and p95, completion throughput and lag. Writes nothing unless --json.

    Examples: scfusion profile sim:0 --frames 300 --voxel 0.05 --voxel 0.04

      scfusion profile sim:0 --find-max-rate --frames 120 --json max_rate.json

      scfusion profile sim:0 --sensor realsense_d435 --size 848x480 --find-max-rate --verify

      scfusion profile sim:0 --find-max-rate --sweep sensor=kinect_v1,realsense_d435 --sweep speed=1,2,3 --plot rates.png
    """
    # Taichi and torch load only for this command (run.profile, run.session), not for `scfusion --help`
    from scfusion_ti import runtime
    from scfusion_ti.run.profile import limiting_stage, profile_rows
    from scfusion_ti.run.session import load_network

    sizes = [parse_size(text) for text in (size or (("640x480",) if find_max_rate else DEFAULT_SIZES))]
    voxels = list(voxel or ((0.05,) if find_max_rate else DEFAULT_VOXELS))
    if any(v <= 0 for v in voxels):
        raise UserError("--voxel: voxel sizes must be > 0")
    config = resolve_config(config_file, overrides, *BackendFlags(crf=crf, checkpoint=checkpoint).overrides(),
                            "pipeline.completion=true", "pipeline.sync_completion=false")
    _check_maps_fit(config, voxels)
    if verify and not find_max_rate:
        raise UserError("--verify checks --find-max-rate's answer: give both")
    axes = [parse_sweep(text) for text in sweep or ()]
    if axes and not find_max_rate:
        raise UserError("--sweep varies --find-max-rate's setting: give both")
    if plot is not None and not axes:
        raise UserError("--plot draws a --sweep: give both")
    for axis in (axis for axis in axes if axis.name == "sensor"):
        if sensor is not None:
            raise UserError("--sweep sensor=... and --sensor: give one of them")
        for name in axis.values:
            parse_sim_sensor(name, source)  # sim: only, known names: before anything runs
    for axis in (axis for axis in axes if axis.name == "speed"):
        if camera_speed is not None:
            raise UserError("--sweep speed=... and --camera-speed: give one of them")
        _check_speeds(axis.values, source)
    seen_by = {**parse_sim_sensor(sensor, source), **parse_camera_speed(camera_speed, source),
               **parse_scan_path(path, source)}
    # A search plays at least --frames per run and more at high rates (_SearchOptions.frames_at).
    selected = None if find_max_rate else frames
    reader = open_source(source, reader_options(up, every, selected, None, None), **seen_by)
    if reader.first_valid_pose() is None:
        raise UserError(f"{reader.root}: no frame with a usable pose among {len(reader)} selected")
    completer, config, network = load_network(config)
    threads = config.pipeline.taichi_threads
    runtime.init_taichi(config.pipeline.arch, threads)
    # Twelve columns: at least 130 characters wide, never squeezed into ellipses.
    console = Console(highlight=False, soft_wrap=True, width=max(Console().width, 130))
    search = _SearchOptions(max_lag_s, verify, repeats, not decode_live, frames, range_repeats)
    played = (f"at least {frames} frames per run (more above {search.longer_above_hz:.0f} Hz, up to {len(reader)})"
              if find_max_rate else f"{len(reader)} frames per setting at {rate:g} Hz")
    console.print(f"scfusion profile {source}: {played}; network {network}; Taichi threads {threads or 'all'}, torch "
                  f"{config.pipeline.torch_threads}; frames " + ("decoded during each run" if decode_live else
                                                                 "decoded before the runs"))
    if axes:
        settings = _SweepBase(source, up, every, size is not None, sizes[0], voxels[0], seen_by, reader, config,
                              completer)
        entries = _sweep(console, settings, axes, search)
        _write_outputs(console, entries, json_out, plot)
        return
    if find_max_rate:
        _write_outputs(console, _find_max_rates(console, reader, config, completer, sizes, voxels, search), json_out,
                       None)
        return
    table = _table(rate)
    rows = []
    for row in profile_rows(reader, config, completer, sizes, voxels, rate, decode_ahead=not decode_live):
        rows.append(row)
        _add_row(table, row, max_lag_s)
        limit = limiting_stage(row, max_lag_s)
        console.print(f"  {row.width}x{row.height}, voxel {row.voxel_size:g} m: holds {rate:g} Hz: "
                      f"{'yes' if row.holds_rate else 'no'} (front-end p95 {row.front_end_p95_ms:.1f} ms, "
                      f"{row.dropped} of {row.received} frames dropped); limited by {limit.stage}: {limit.why}")
    console.print(table)
    _write_outputs(console, [_row_document(row, max_lag_s) for row in rows], json_out, None)


@dataclass(frozen=True)
class _SearchOptions:
    """How --find-max-rate searches: the lag bound, --verify, --repeats, whether frames are decoded
    before the runs, and --frames, the fewest frames a run plays."""

    max_lag_s: float
    verify: bool
    repeats: int
    decode_ahead: bool
    min_frames: int
    range_repeats: int = 0  # runs per rate of the range around the answer (0: no range)

    @property
    def _judging_s(self) -> float:
        """The shortest stream that can judge completion's lag (ProfileRow.long_enough)."""
        from scfusion_ti.run.profile import LAG_BOUNDS_PER_RUN  # Taichi loads with run.profile

        return LAG_BOUNDS_PER_RUN * self.max_lag_s

    @property
    def longer_above_hz(self) -> float:
        """The rate above which --frames no longer stream long enough, so runs play more."""
        return self.min_frames / self._judging_s

    def frames_at(self, rate: float, available: int) -> int:
        """Frames a run at `rate` plays: --frames, or enough to stream long enough to judge
        completion's lag, whichever is more, up to the recording's."""
        return min(available, max(self.min_frames, math.ceil(rate * self._judging_s) + 1))


def _check_maps_fit(config, voxels: list[float]) -> None:
    """Every --voxel's map fits here (a one-line error before the first setting runs, not after the others)."""
    from scfusion_ti.mapping.occupancy_map import check_map_fits  # Taichi loads only for this command

    for voxel_size in voxels:
        check_map_fits(replace(config, map={"voxel_size": float(voxel_size)}).map)


def _find_max_rates(console: Console, reader, config, completer, sizes: list[tuple[int, int]], voxels: list[float],
                    search: _SearchOptions) -> list[dict]:
    from scfusion_ti.run.profile import DecodedFrames, profile_setting  # Taichi loads only for this command

    max_lag_s, verify, repeats = search.max_lag_s, search.verify, search.repeats
    document = []
    for width, height in sizes:
        # Decoded once for every trial, as far as the longest run asks.
        decoded = DecodedFrames(reader, width, height) if search.decode_ahead else None
        for voxel_size in voxels:
            setting = f"{width}x{height}, voxel {voxel_size:g} m"
            trials: dict[float, list] = {}  # `repeats` live runs per rate, shared by both searches

            def run_once(rate: float):
                count = search.frames_at(rate, len(reader))
                frames = decoded.first(count) if decoded is not None else None
                row = profile_setting(reader, config, completer, width, height, voxel_size, rate, frames, count)
                console.print(f"  {setting} at {rate:.1f} Hz: {row.dropped}/{row.received} dropped, front-end "
                              f"p95 {row.front_end_p95_ms:.1f} ms, {row.submaps} sub-maps, lag {row.lag_s:.1f} s")
                return row

            def trial(rate: float) -> list:
                if rate not in trials:
                    trials[rate] = [run_once(rate) for _ in range(repeats)]
                return trials[rate]

            criteria = (
                ("front_end", "front-end (no frame dropped, p95 within the frame budget)", lambda row: row.holds_rate),
                ("completion", f"completion (mean lag <= {max_lag_s:g} s)",
                 lambda row: row.completion_keeps_up(max_lag_s)),
            )
            # Both searches first (they share the trials), then each one's report and --verify.
            # A trial holds only if every one of its runs holds: with repeats > 1 the answer is conservative.
            before = cpu_times()
            searches = {name: find_max_rate(lambda rate, holds=holds: all(holds(row) for row in trial(rate)))
                        for name, _, holds in criteria}
            ranges = _ranges(searches, criteria, run_once, search.range_repeats)
            stolen = steal_percent(before, cpu_times())
            entry = {"width": width, "height": height, "voxel_size": voxel_size, "max_lag_s": max_lag_s,
                     "decoded_ahead": search.decode_ahead, "min_frames": search.min_frames, "steal_percent": stolen}
            for name, criterion, holds in criteria:
                found = searches[name]
                # Per rate, the run that decided the trial: the first that failed, else the first.
                runs = {rate: next((row for row in rows if not holds(row)), rows[0]) for rate, rows in trials.items()}
                console.print(_max_rate_line(setting, name, criterion, found, runs, max_lag_s))
                if name in ranges:
                    console.print(_range_line(name, ranges[name], search.range_repeats, stolen))
                    entry[f"{name}_plan_hz"] = ranges[name].plan_hz
                    entry[f"{name}_range_hz"] = [ranges[name].plan_hz, ranges[name].high_hz]
                    entry[f"{name}_range_trials"] = ranges[name].trials
                entry[f"{name}_max_hz"] = found.held_hz
                entry[f"{name}_failed_hz"] = found.failed_hz
                # Which stage stopped the rate above the answer (None: even the highest rate held).
                entry[f"{name}_limited_by"] = (None if found.failed_hz is None
                                               else _failure_cause(name, runs[found.failed_hz], max_lag_s))
                if verify and found.held_hz is not None:
                    entry[f"{name}_verify"] = checks = _verify(found.held_hz, holds, run_once)
                    console.print(f"  check of {name.replace('_', '-')} {found.held_hz:.1f} Hz: " + "; ".join(
                        f"{c['rate_hz']:.1f} Hz held {c['held']}/{len(c['runs'])} (expected {c['expected']})"
                        for c in checks))
            entry["runs"] = [_row_document(row, max_lag_s) for rows in trials.values() for row in rows]
            document.append(entry)
    return document


def _ranges(searches: dict, criteria: tuple, run_once, repeats: int) -> dict:
    """Per criterion, the range around its answer (run/max_rate.rate_range), from `repeats` more runs
    per rate; both criteria read the same runs (the k-th run at a rate is made once)."""
    if repeats < 1:
        return {}
    rows: dict[float, list] = {}

    def nth_row(rate: float, number: int):
        while len(rows.setdefault(rate, [])) <= number:
            rows[rate].append(run_once(rate))
        return rows[rate][number]

    found = {}
    for name, _, holds in criteria:
        counts: dict[float, int] = {}

        def run_holds(rate: float, holds=holds, counts=counts) -> bool:
            number = counts[rate] = counts.get(rate, -1) + 1
            return bool(holds(nth_row(rate, number)))

        found[name] = rate_range(run_holds, searches[name], repeats=repeats)
    return found


def _range_line(name: str, found, repeats: int, stolen: Optional[float]) -> str:
    steal = "steal not reported" if stolen is None else f"CPU steal during the search {stolen:.1f} %"
    label = name.replace("_", "-")
    if found.high_hz is None:
        return f"  {label}: no rate held, so no range; {steal}"
    if found.plan_hz is None:
        return (f"  {label}: no rate near the answer held in all {repeats} repeated runs (highest held once: "
                f"{found.high_hz:.1f} Hz); plan below it; {steal}")
    return (f"  {label}: plan with {found.plan_hz:.1f} Hz (held in {repeats} of {repeats} runs); range "
            f"{found.plan_hz:.1f}-{found.high_hz:.1f} Hz from {sum(runs for _, _, runs in found.trials)} more runs; "
            f"{steal}")


def _write_outputs(console: Console, document: list[dict], json_out: Optional[Path], plot: Optional[Path]) -> None:
    if json_out is not None:
        json_out.write_text(json.dumps(document, indent=2) + "\n")
        console.print(f"wrote {json_out}")
    if plot is not None:
        write_sweep_plot(plot, document)
        console.print(f"wrote {plot}")


@dataclass(frozen=True)
class _SweepBase:
    """What every swept variant starts from: the command's source, options and default setting."""

    source: str
    up: Optional[str]
    every: int
    size_given: bool
    size: tuple[int, int]
    voxel: float
    seen_by: dict  # the sim: recording's options (--sensor, --camera-speed, --path)
    reader: object
    config: object
    completer: object

    def open(self, every_factor: int = 1, **seen_by: object):
        """The source again, every frame a search may play (`every_factor` times sparser), with these
        sim: options over the command's."""
        options = reader_options(self.up, self.every * every_factor, None, None, None)
        return open_source(self.source, options, **{**self.seen_by, **seen_by})


def _sweep(console: Console, base: _SweepBase, axes, search: _SearchOptions) -> list[dict]:
    """--find-max-rate once per value of each swept axis, the other settings at the base's."""
    from scfusion_ti.run.session import load_network  # Taichi and torch load only for this command

    entries = []
    for axis in axes:
        for value in axis.values:
            reader, config, completer, size, voxel = base.reader, base.config, base.completer, base.size, base.voxel
            if axis.name == "sensor":
                reader = base.open(**parse_sim_sensor(value, base.source))
                size = base.size if base.size_given else (reader.image_size() or base.size)
            elif axis.name == "size":
                size = parse_size(value)
            elif axis.name == "voxel":
                voxel = float(value)
            elif axis.name == "speed" and sim_seed(base.source) is not None:  # the walk rendered faster
                reader = base.open(**parse_camera_speed(float(value), base.source))
            elif axis.name == "speed":  # a recording: every k-th frame, so the camera moves k times as far
                reader = base.open(every_factor=int(value))
            elif axis.name == "threads":
                config = replace(base.config, pipeline={"torch_threads": int(value)})
                completer, config, _ = load_network(config)
            console.print(f"sweep {axis.name}={value}: {size[0]}x{size[1]}, voxel {voxel:g} m")
            (entry,) = _find_max_rates(console, reader, config, completer, [size], [voxel], search)
            entries.append({"axis": axis.name, "value": value, **entry})
    console.print(_sweep_table(entries))
    return entries


def _check_speeds(values: tuple[str, ...], source: str) -> None:
    """A sim: walk renders at any speed > 0; a recording can only skip frames: whole numbers."""
    if sim_seed(source) is None:
        for value in values:
            if not value.isdigit() or int(value) < 1:
                raise UserError(f"--sweep speed: '{value}' is not a whole number >= 1 (a recording plays every k-th "
                                "frame; sim: sources take any factor > 0)")


def _sweep_table(entries: list[dict]) -> Table:
    table = Table(title="Highest sustained rate per setting (Hz)", title_justify="left")
    for name in ("axis", "value", "input", "voxel", "front-end Hz", "front-end limit", "completion Hz",
                 "completion limit"):
        table.add_column(name, justify="right" if name.endswith("Hz") or name == "voxel" else "left", no_wrap=True)

    def rate(value) -> str:
        return "-" if value is None else f"{value:.1f}"

    for entry in entries:
        table.add_row(entry["axis"], str(entry["value"]), f"{entry['width']}x{entry['height']}", f"{entry['voxel_size']:g}",
                      rate(entry["front_end_max_hz"]), entry["front_end_limited_by"] or "-",
                      rate(entry["completion_max_hz"]), entry["completion_limited_by"] or "-")
    return table


VERIFY_RUNS = 2
VERIFY_ABOVE = 1.2


def _verify(held_hz: float, holds, run_again) -> list[dict]:
    """Two fresh runs at the rate found (expected to hold) and two at 20 % above (expected to fail)."""
    checks = []
    for rate, expected in ((held_hz, "hold"), (held_hz * VERIFY_ABOVE, "fail")):
        rows = [run_again(rate) for _ in range(VERIFY_RUNS)]
        checks.append({"rate_hz": rate, "expected": expected, "held": sum(bool(holds(row)) for row in rows),
                       "runs": [asdict(row) for row in rows]})
    return checks


# The stages each criterion depends on: the front-end's answer is not limited by completion's lag.
CRITERION_STAGES = {"front_end": ("front-end", "input queue", "reader"), "completion": ("completion", "reader")}


def _criterion_limit(criterion: str, row, max_lag_s: float):
    from scfusion_ti.run.profile import stage_loads  # Taichi loads with run.profile

    return next(load for load in stage_loads(row, max_lag_s) if load.stage in CRITERION_STAGES[criterion])


RUN_TOO_SHORT = "run too short"


def _failure_cause(criterion: str, row, max_lag_s: float) -> str:
    """The stage that failed a trial, or RUN_TOO_SHORT where completion could not be judged."""
    if criterion == "completion" and row.played_rate and not row.long_enough(max_lag_s):
        return RUN_TOO_SHORT
    return _criterion_limit(criterion, row, max_lag_s).stage


def _row_document(row, max_lag_s: float) -> dict:
    from scfusion_ti.run.profile import stage_loads  # Taichi loads with run.profile

    loads = stage_loads(row, max_lag_s)
    return {**asdict(row), "holds_rate": row.holds_rate, "limited_by": loads[0].stage,
            "stage_loads": [asdict(load) for load in loads]}


def _max_rate_line(setting: str, name: str, criterion: str, search, runs: dict, max_lag_s: float) -> str:
    if search.held_hz is None:
        return f"{setting}: {criterion}: not even at {search.failed_hz:g} Hz"
    row = runs[search.held_hz]
    above = "the highest rate tried" if search.failed_hz is None else f"fails at {search.failed_hz:.1f} Hz"
    line = (f"{setting}: {criterion}: holds {search.held_hz:.1f} Hz ({above}); there: front-end mean "
            f"{row.front_end_mean_ms:.1f} ms, p95 {row.front_end_p95_ms:.1f} ms, {row.submaps_per_second:.2f} "
            f"sub-maps/s, lag {row.lag_s:.1f} s; {len(search.tried)} trials")
    if search.failed_hz is not None:
        failed = runs[search.failed_hz]
        if _failure_cause(name, failed, max_lag_s) == RUN_TOO_SHORT:
            line += (f". At {search.failed_hz:.1f} Hz {failed.received} frames stream for only {failed.run_s:.1f} s, "
                     f"too short to judge a {max_lag_s:g} s lag bound: raise --frames to test higher rates")
        else:
            limit = _criterion_limit(name, failed, max_lag_s)
            line += f". At {search.failed_hz:.1f} Hz the limit is the {limit.stage}: {limit.why}"
    return line


def _table(rate: float) -> Table:
    table = Table(title=f"Profile at {rate:g} Hz, completion on (front-end ms; lag in frames)", title_justify="left")
    for name in ("input", "voxel", f"{rate:g} Hz", "dropped", "mean", "p95", "sub-maps", "per s", "lag", "lag p95",
                 "errors", "limited by"):
        table.add_column(name, justify="left" if name == "input" else "right", no_wrap=True)
    return table


def _add_row(table: Table, row, max_lag_s: float) -> None:
    from scfusion_ti.run.profile import limiting_stage  # Taichi loads with run.profile

    limit = limiting_stage(row, max_lag_s)
    table.add_row(
        f"{row.width}x{row.height}", f"{row.voxel_size:g}", "yes" if row.holds_rate else "no",
        f"{row.dropped}/{row.received}", f"{row.front_end_mean_ms:.1f}", f"{row.front_end_p95_ms:.1f}",
        str(row.submaps), f"{row.submaps_per_second:.2f}", f"{row.lag_frames_mean:.0f}", f"{row.lag_frames_p95:.0f}",
        str(row.worker_errors), f"{limit.stage} ({limit.load:.0%})",
    )


def register(app: typer.Typer) -> None:
    app.command("profile")(profile)
