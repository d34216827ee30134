"""Per-box timings of the back-end's map operations (issue 5 targets), behind `scfusion speed backend`.

Each operation is a `BackendCase`: a call timed per 64^3 box, a target, and a reference
measured in the same run, so the printed ratio does not depend on how loaded the machine is.
To add an operation, write a function `(Config, Generator) -> list[BackendCase]` and append it to
`CASE_BUILDERS`. Cases on the Taichi map (`uses_torch=False`) run once, in their own table: Taichi's
thread count is fixed per process (pipeline.taichi_threads), torch's is what the command varies.

The map cases run on the analytic room of room_scan, in the box of the last view's covering with the
most allocated voxels; their references do the same operation in numpy on the map's dense export
(scfusion_ti.testing.references).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from scfusion_ti.config import Config, SubmapConfig
from scfusion_ti.labels import CHAIR, FLOOR, FURNITURE, NUM_SEMANTIC, OBJECTS, SOFA, TABLE, WALL

# torch, Taichi and what needs them are imported inside the functions: the CLI imports this module
# at start-up, and importing them there would slow down every other subcommand.
if TYPE_CHECKING:
    import torch

    from scfusion_ti.bench.room_scan import RoomScan
    from scfusion_ti.crf import GaussianFilter


@dataclass(frozen=True)
class BackendCase:
    name: str
    run: Callable[[], object]
    target_ms: float | None
    reference_name: str
    reference: Callable[[], object]
    note: str = ""  # one line printed under the table, e.g. how far the two agree
    uses_torch: bool = True  # False: timed once, not per torch thread count


CaseBuilder = Callable[[Config, np.random.Generator], list[BackendCase]]


@dataclass(frozen=True)
class TimedCase:
    """One case's medians, ours and the reference's, in ms."""

    case: BackendCase
    ms: float
    reference_ms: float


def median_ms(call: Callable[[], object], runs: int, warm_up: bool = True) -> float:
    """Median wall time of `runs` calls, in ms, after one untimed call unless `warm_up` is False."""
    if warm_up:  # first-call allocations and lazy initialisation are not per-box costs
        call()
    samples = []
    for _ in range(runs):
        start = time.perf_counter()
        call()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


# --- CRF -------------------------------------------------------------------------------------

SCENE_LABELS = np.array([FLOOR, WALL, CHAIR, SOFA, TABLE, FURNITURE, OBJECTS], np.uint8)


def synthetic_fused_box(
    size: int, occupancy: float, noise: float, w_max: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels, label weights and occupied mask of a room corner after fusion: floor, two walls,
    furniture boxes until `occupancy` of the box is occupied, `noise` of the labels wrong
    (drawn from the scene's labels, as a network confuses them), weights uniform in [0, w_max]."""
    labels = np.zeros((size, size, size), np.uint8)
    thickness = max(1, size // 16)
    labels[:, :thickness, :] = FLOOR
    labels[:thickness, :, :] = WALL
    labels[:, :, :thickness] = WALL
    furniture = SCENE_LABELS[2:]
    while np.mean(labels != 0) < occupancy:
        extent = rng.integers(size // 8, size // 3, size=3)
        corner = rng.integers(thickness, size - extent, size=3)
        corner[1] = thickness  # furniture stands on the floor
        box = tuple(slice(c, c + e) for c, e in zip(corner, extent))
        labels[box] = rng.choice(furniture)
    occupied = labels != 0
    wrong = occupied & (rng.random(labels.shape) < noise)
    labels[wrong] = rng.choice(SCENE_LABELS, size=int(wrong.sum()))
    weight = rng.uniform(0.0, w_max, size=labels.shape).astype(np.float32)
    return labels, weight, occupied


def dense_conv3d_filter(
    shape: tuple[int, int, int, int], sigma: float, radius: int, device: torch.device, dtype: torch.dtype
) -> GaussianFilter:
    """The reference: the same truncated Gaussian as one (2r+1)^3 conv3d kernel, not three 1-D passes."""
    import torch
    import torch.nn.functional as F

    offsets = torch.arange(-radius, radius + 1, device=device, dtype=torch.float64)
    taps = torch.exp(-offsets * offsets / (2.0 * sigma * sigma))
    kernel = (taps[:, None, None] * taps[None, :, None] * taps[None, None, :]).to(dtype)
    kernel = kernel.view(1, 1, *kernel.shape)

    def apply(values: torch.Tensor) -> torch.Tensor:
        return F.conv3d(values.unsqueeze(1), kernel, padding=radius).squeeze(1)

    return apply


def synthetic_softmax(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """float32 (12, X, Y, Z): a network's softmax that mostly agrees with `labels` (logit +3 on them)."""
    logits = rng.normal(0.0, 1.0, size=(NUM_SEMANTIC + 1, *labels.shape)).astype(np.float32)
    index = labels[None].astype(np.int64)
    np.put_along_axis(logits, index, np.take_along_axis(logits, index, 0) + 3.0, 0)
    logits -= logits.max(axis=0, keepdims=True)
    softmax = np.exp(logits)
    return softmax / softmax.sum(axis=0, keepdims=True)


def crf_cases(config: Config, rng: np.random.Generator, occupancy: float = 0.25) -> list[BackendCase]:
    """The CRF as configured (config.crf): with the network's softmax in the unary where
    crf.network_weight > 0, and with 5 % of the occupied voxels unlabelled (nodes where
    crf.unlabelled_nodes)."""
    from scfusion_ti.crf import regularize

    w_max = config.fusion.label_weight_max
    labels, weight, occupied = synthetic_fused_box(config.submap.size, occupancy, 0.2, w_max, rng)
    softmax = synthetic_softmax(labels, rng) if config.crf.network_weight > 0 else None
    labels[occupied & (rng.random(labels.shape) < 0.05)] = 0
    voted = set(np.unique(labels[occupied]).tolist()) - {0}
    if softmax is not None:
        voted |= set((softmax[1:, occupied].argmax(axis=0) + 1).tolist())
    channels = len(voted) + (len(voted) < NUM_SEMANTIC)  # the voted labels plus the shared one

    def ours(share: bool = True, return_marginals: bool = False):
        return regularize(labels, weight, occupied, config.crf, w_max, network_softmax=softmax,
                          share_absent_labels=share, return_marginals=return_marginals)

    def reference(share: bool = True, return_marginals: bool = False):
        return regularize(labels, weight, occupied, config.crf, w_max, network_softmax=softmax,
                          share_absent_labels=share, return_marginals=return_marginals,
                          filter_factory=dense_conv3d_filter)

    # The ratio is only meaningful if both compute the same CRF; check once, untimed.
    difference = np.abs(ours(return_marginals=True).marginals - reference(return_marginals=True).marginals).max()
    reference_name = "same, one 13^3 conv3d"
    unary = "map + network softmax" if softmax is not None else "map only"
    note = (f"crf: {occupied.mean():.0%} of the box occupied, unary {unary}, unlabelled nodes "
            f"{'on' if config.crf.unlabelled_nodes else 'off'}, {channels} of {NUM_SEMANTIC} label channels "
            f"(labels nobody votes for share one); max |Q - Q_reference| = {difference:.1e}")
    return [
        BackendCase(f"crf, {channels} channels", ours, 100.0, reference_name, reference, note),
        BackendCase(f"crf, all {NUM_SEMANTIC} channels", lambda: ours(share=False), 100.0, reference_name,
                    lambda: reference(share=False)),
    ]


# --- map operations (Taichi) -----------------------------------------------------------------


def map_cases(config: Config, rng: np.random.Generator) -> list[BackendCase]:
    """Extraction, gated and naive fusion, the CRF's snapshot and write-back, the floor estimate and
    one frame's covering with its staleness counts, each against numpy on the map's dense export."""
    from scfusion_ti.bench.room_scan import scan_room
    from scfusion_ti.crf import CRFResult, merge_write_back
    from scfusion_ti.fusion import fuse_submap, read_crf_snapshot, write_back_crf
    from scfusion_ti.runtime import init_taichi
    from scfusion_ti.submap import cover_frustum, estimate_floor_height, extract_submap, measure_staleness
    from scfusion_ti.testing.references import DenseRegion

    init_taichi(config.pipeline.arch, config.pipeline.taichi_threads)
    scan = scan_room(config, rng)
    occupancy_map, anchor, frame = scan.occupancy_map, scan.anchor, scan.occupancy_map.frame_count
    submap, fusion = config.submap, config.fusion
    size = submap.size
    view = (occupancy_map, scan.last_pose, scan.intrinsics, scan.width, scan.height, 0.0, submap)
    covering = cover_frustum(*view)
    observed_weight = config.sensor_model.observed_weight
    sensor_model = config.sensor_model
    camera_height = float(scan.last_pose[2, 3])  # world z up: the map's y
    buffer = np.empty((2,) + scan.labels.shape, np.float32)
    agreement = _map_agreement(scan, covering, buffer, submap, observed_weight)
    # The first fusion allocates the blocks the prediction fills; the timed runs see the fused box.
    first_fusion = fuse_submap(occupancy_map, anchor, scan.labels, scan.confidence, frame, fusion, sensor_model)
    dense = DenseRegion(occupancy_map, covering, size)
    snapshot = read_crf_snapshot(occupancy_map, anchor, size)
    # The timed write-back writes the snapshot's own values: every node passes the check and is
    # written, and the map stays the same for the next run.
    same_values = CRFResult(snapshot.labels, snapshot.label_weight, snapshot.node_mask)

    def numpy_write_back() -> object:
        _, box = dense.box(anchor)
        merged = merge_write_back(snapshot.labels, snapshot.label_weight, box["label"], box["label_weight"],
                                  same_values)
        box["label"][...], box["label_weight"][...] = merged.labels, merged.weight
        return merged

    note = (f"map: {scan.frames} frames of {scan.width}x{scan.height}, {occupancy_map.num_active_blocks()} blocks; "
            f"box {tuple(int(a) for a in anchor)} of {len(covering)}: first fusion {first_fusion}, "
            f"{int(snapshot.node_mask.sum())} CRF nodes after it; {agreement}. Timed fusion runs find the blocks "
            f"allocated; the timed write-back writes every node. The floor estimate runs over the whole map "
            f"(found {estimate_floor_height(occupancy_map, camera_height, observed_weight)} m), its reference over "
            "the covering.")
    numpy_name = "numpy on the export"
    cases = [
        ("extraction", lambda: extract_submap(occupancy_map, anchor, size, observed_weight, out=buffer), 2.0,
         numpy_name, lambda: dense.extraction(anchor, observed_weight)),
        ("fusion, gated",
         lambda: fuse_submap(occupancy_map, anchor, scan.labels, scan.confidence, frame, fusion, sensor_model),
         3.0, numpy_name, lambda: dense.fuse_gated(anchor, scan.labels, scan.confidence, frame, fusion)),
        ("fusion, naive",
         lambda: fuse_submap(occupancy_map, anchor, scan.labels, None, frame, fusion, sensor_model, "naive"),
         3.0, numpy_name, lambda: dense.fuse_naive(anchor, scan.labels, frame)),
        ("crf snapshot", lambda: read_crf_snapshot(occupancy_map, anchor, size), None,
         numpy_name, lambda: dense.crf_snapshot(anchor)),
        ("crf write-back", lambda: write_back_crf(occupancy_map, snapshot, same_values), None,
         "crf.merge_write_back", numpy_write_back),
        ("floor estimate", lambda: estimate_floor_height(occupancy_map, camera_height, observed_weight), None,
         numpy_name, lambda: dense.upward_surfaces(observed_weight)),
        (f"cover+stale, {len(covering)} boxes",
         lambda: measure_staleness(occupancy_map, cover_frustum(*view), size, submap.tau_t), None,
         numpy_name, lambda: dense.staleness(covering, occupancy_map.frame_count, submap.tau_t)),
    ]
    return [BackendCase(*case, note=note if n == 0 else "", uses_torch=False) for n, case in enumerate(cases)]


def _map_agreement(scan: RoomScan, covering: np.ndarray, buffer: np.ndarray, submap: SubmapConfig,
                   observed_weight: float) -> str:
    """Untimed, before any fusion: how far extraction and staleness agree with numpy."""
    from scfusion_ti.submap import extract_submap, measure_staleness
    from scfusion_ti.testing.references import DenseRegion

    occupancy_map = scan.occupancy_map
    dense = DenseRegion(occupancy_map, covering, submap.size)
    extracted = extract_submap(occupancy_map, scan.anchor, submap.size, observed_weight, out=buffer).network_input
    difference = np.abs(extracted - dense.extraction(scan.anchor, observed_weight)).max()
    measured = measure_staleness(occupancy_map, covering, submap.size, submap.tau_t)
    same = np.array_equal(np.c_[measured.allocated, measured.stale],
                          dense.staleness(covering, occupancy_map.frame_count, submap.tau_t))
    return f"max |extraction - numpy| = {difference:.1e}, staleness counts equal to numpy: {same}"


CASE_BUILDERS: list[CaseBuilder] = [map_cases, crf_cases]


# --- timing ----------------------------------------------------------------------------------


def build_cases(config: Config, seed: int) -> list[BackendCase]:
    """Every builder's cases, each builder drawing from its own generator seeded with `seed`."""
    return [case for build in CASE_BUILDERS for case in build(config, np.random.default_rng(seed))]


def time_cases(cases: list[BackendCase], runs: int, reference_runs: int) -> list[TimedCase]:
    """Each case's median over `runs` (after a warm-up call) and its reference's over `reference_runs`."""
    return [TimedCase(case, median_ms(case.run, runs), median_ms(case.reference, reference_runs, warm_up=False))
            for case in cases]


def timing_tables(cases: list[BackendCase], config: Config, thread_counts: list[int], runs: int,
                  reference_runs: int) -> Iterator[tuple[str, list[TimedCase]]]:
    """(title, timings) per table as each is measured: the Taichi cases once, then the torch cases at
    each torch thread count (torch's own count is restored afterwards)."""
    import torch

    taichi_cases = [case for case in cases if not case.uses_torch]
    if taichi_cases:
        from scfusion_ti.runtime import current_arch

        timed = time_cases(taichi_cases, runs, reference_runs)
        yield f"taichi {current_arch()}, threads: {config.pipeline.taichi_threads or 'all cores'}", timed
    previous_threads = torch.get_num_threads()
    try:
        for count in thread_counts:
            torch.set_num_threads(count)
            timed = time_cases([case for case in cases if case.uses_torch], runs, reference_runs)
            yield f"torch threads {torch.get_num_threads()}", timed
    finally:
        torch.set_num_threads(previous_threads)
