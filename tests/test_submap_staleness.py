"""Staleness counts against numpy on hand-built maps, the due test at its thresholds, and the
bounded queue: order, dedupe, bound, drop count."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti.config import Config, load_config
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.submap import BoxStaleness, DueQueue, measure_staleness, pop_still_due, queue_due_boxes
from scfusion_ti.testing.dense_map import box_slices, voxel_mask, write_dense

ORIGIN = np.array([-3.2, -0.4, -3.2])
TAU_T = 30


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=["map.extent=[6.4, 3.2, 6.4]", "map.below_camera=1.6", f"submap.tau_t={TAU_T}"])


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config) -> OccupancyMap:
    return OccupancyMap(config.map, ORIGIN, world_to_map_for_up("z"))


def test_counts_match_numpy_on_a_random_map(occupancy_map, config):
    rng = np.random.default_rng(3)
    shape = occupancy_map.shape
    allocated_blocks = rng.random(occupancy_map.grid_blocks) < 0.4
    stamps = rng.integers(-1, 80, size=shape).astype(np.int32)
    stamps[rng.random(shape) < 0.2] = -1
    write_dense(occupancy_map, {"completion_stamp": stamps}, allocated_blocks)
    occupancy_map.frame_count = 75
    # Aligned, unaligned, partly outside the extent (below, above, beyond), wholly outside.
    anchors = np.array([[0, 0, 0], [64, 0, 64], [13, -5, 40], [-20, 8, 100], [90, 30, -33], [300, 0, 0]])
    measured = measure_staleness(occupancy_map, anchors, config.submap.size, config.submap.tau_t)
    allocated = voxel_mask(allocated_blocks, occupancy_map.block_size)
    stale = allocated & ((stamps == -1) | (occupancy_map.frame_count - stamps > TAU_T))
    for n, anchor in enumerate(anchors):
        in_map, _ = box_slices(anchor, 64, shape)
        assert measured.allocated[n] == allocated[in_map].sum()
        assert measured.stale[n] == stale[in_map].sum()
    assert measured.allocated[-1] == 0 and measured.allocated[:-1].min() > 0
    np.testing.assert_array_equal(measured.anchors, anchors)


def test_tau_t_boundary_and_never_completed(occupancy_map, config):
    """One allocated block: stamps exactly tau_t old (fresh), tau_t + 1 old (stale), -1 (stale)."""
    blocks = np.zeros(occupancy_map.grid_blocks, bool)
    blocks[2, 1, 3] = True
    stamps = np.full(occupancy_map.shape, 7, np.int32)
    block = (slice(16, 24), slice(8, 16), slice(24, 32))
    stamps[block] = 100 - TAU_T  # exactly tau_t frames ago: not stale
    stamps[16, 8, 24:27] = 100 - TAU_T - 1  # 3 voxels one frame older: stale
    stamps[17, 9, 24:29] = -1  # 5 voxels never completed
    write_dense(occupancy_map, {"completion_stamp": stamps}, blocks)
    occupancy_map.frame_count = 100
    measured = measure_staleness(occupancy_map, np.array([[0, 0, 0]]), config.submap.size, config.submap.tau_t)
    assert (measured.allocated[0], measured.stale[0]) == (512, 8)


def test_due_at_the_stale_fraction_threshold():
    staleness = BoxStaleness(
        anchors=np.zeros((4, 3), np.int32),
        allocated=np.array([512, 512, 0, 1000]),
        stale=np.array([128, 127, 0, 1000]),
    )
    np.testing.assert_array_equal(staleness.due(0.25), [True, False, False, True])
    np.testing.assert_allclose(staleness.stale_fraction, [0.25, 127 / 512, 0.0, 1.0])
    # A box without allocated voxels is never due, whatever the threshold.
    assert not staleness.due(0.0)[2]


def test_queue_pops_most_stale_first_ties_most_recently_seen_first():
    queue = DueQueue(capacity=8)
    for n, fraction in enumerate([0.4, 0.9, 0.4, 0.6, 1.0, 1.0]):
        assert queue.offer((n, 0, 0), fraction, frame=10 + n)
    queue.offer((4, 0, 0), 1.0, frame=20)  # seen again: now the most recent of the two at 1.0
    assert len(queue) == 6
    popped = [queue.pop() for _ in range(6)]
    assert [box.anchor for box in popped] == [(4, 0, 0), (5, 0, 0), (1, 0, 0), (3, 0, 0), (2, 0, 0), (0, 0, 0)]
    assert [box.queued_frame for box in popped] == [14, 15, 11, 13, 12, 10]
    assert queue.pop() is None and len(queue) == 0 and queue.dropped == 0


def test_queue_updates_a_waiting_box_instead_of_duplicating():
    queue = DueQueue(capacity=4)
    queue.offer(np.array([64, 8, 0], np.int32), 0.5, frame=3)
    queue.offer((64, 8, 0), 0.8, frame=9)
    queue.offer((0, 8, 0), 0.7, frame=9)
    assert len(queue) == 2 and (64, 8, 0) in queue
    first = queue.pop()
    assert first.anchor == (64, 8, 0)
    assert (first.stale_fraction, first.queued_frame, first.measured_frame) == (0.8, 3, 9)


def test_queue_bound_drops_the_least_stale_and_counts():
    queue = DueQueue(capacity=3)
    for n, fraction in enumerate([0.5, 0.9, 0.7]):
        queue.offer((n, 0, 0), fraction, frame=n)
    assert queue.offer((3, 0, 0), 0.8, frame=3)  # 0.5 is dropped
    assert not queue.offer((4, 0, 0), 0.6, frame=4)  # the newcomer is the least stale: dropped
    assert queue.offer((5, 0, 0), 0.7, frame=5)  # ties with (2, 0, 0), seen at frame 2: that one goes
    assert len(queue) == 3 and queue.dropped == 3 and (2, 0, 0) not in queue
    assert [box.anchor for box in queue.waiting()] == [(1, 0, 0), (3, 0, 0), (5, 0, 0)]
    # Updating a waiting box never drops anything.
    assert queue.offer((5, 0, 0), 0.95, frame=6)
    assert queue.dropped == 3 and queue.pop().anchor == (5, 0, 0)


def test_queue_due_boxes_offers_due_and_withdraws_resolved():
    queue = DueQueue(capacity=4)
    queue.offer((0, 0, 0), 0.9, frame=1)
    staleness = BoxStaleness(
        anchors=np.array([[0, 0, 0], [64, 0, 0], [128, 0, 0]], np.int32),
        allocated=np.array([100, 100, 0]),
        stale=np.array([10, 50, 0]),
    )
    settings = Config().submap.model_copy(update={"tau_s": 0.3})
    assert queue_due_boxes(queue, staleness, settings, frame=2) == 1
    # (0, 0, 0) is no longer due (10%): withdrawn without counting as dropped.
    assert [box.anchor for box in queue.waiting()] == [(64, 0, 0)]
    assert queue.waiting()[0].stale_fraction == 0.5 and queue.dropped == 0


def test_volume_priority_and_the_minimum_allocated_share():
    """By hand, 16^3 boxes (4096 voxels): A has 400 allocated voxels, all stale (fraction 1.0, volume
    400/4096); B has 4000 allocated, 2000 stale (0.5, 2000/4096); C has 30 allocated, all stale."""
    staleness = BoxStaleness(
        anchors=np.array([[0, 0, 0], [16, 0, 0], [32, 0, 0]], np.int32),
        allocated=np.array([400, 4000, 30]),
        stale=np.array([400, 2000, 30]),
    )
    np.testing.assert_allclose(staleness.priority("fraction", 16), [1.0, 0.5, 1.0])
    np.testing.assert_allclose(staleness.priority("volume", 16), [400 / 4096, 2000 / 4096, 30 / 4096])
    # min_allocated 0.05 of 4096 = 204.8 voxels: C is too thinly observed to be due.
    np.testing.assert_array_equal(staleness.due(0.3, 0.05, 16), [True, True, False])
    for rule, first in (("fraction", (0, 0, 0)), ("volume", (16, 0, 0))):
        queue = DueQueue(capacity=4)
        settings = Config().submap.model_copy(update={"size": 16, "priority": rule, "min_allocated": 0.05})
        assert queue_due_boxes(queue, staleness, settings, frame=1) == 2
        assert queue.pop().anchor == first


def test_pop_still_due_skips_boxes_completed_meanwhile(occupancy_map, config):
    """Three queued boxes over one allocated block each; the most stale one's block gets completion
    stamps before the worker asks: it is skipped, and the next is returned re-measured."""
    blocks = np.zeros(occupancy_map.grid_blocks, bool)
    blocks[0, 0, 0] = blocks[8, 0, 0] = blocks[0, 0, 8] = True
    stamps = np.full(occupancy_map.shape, -1, np.int32)
    write_dense(occupancy_map, {"completion_stamp": stamps}, blocks)
    occupancy_map.frame_count = 50
    queue = DueQueue(capacity=4)
    queue.offer((0, 0, 0), 1.0, frame=40)
    queue.offer((64, 0, 0), 0.9, frame=40)
    queue.offer((0, 0, 64), 0.5, frame=40)
    stamps[0:8, 0:8, 0:8] = 49  # box (0, 0, 0) fused meanwhile
    stamps[64:72, 0:8, 0:8] = 10  # box (64, 0, 0) completed long ago: still stale
    write_dense(occupancy_map, {"completion_stamp": stamps}, blocks)
    occupancy_map.frame_count = 50
    box = pop_still_due(queue, occupancy_map, config.submap)
    assert box.anchor == (64, 0, 0) and box.stale_fraction == 1.0 and box.measured_frame == 50
    assert len(queue) == 1 and queue.dropped == 0
    assert pop_still_due(queue, occupancy_map, config.submap).anchor == (0, 0, 64)
    assert pop_still_due(queue, occupancy_map, config.submap) is None


def test_pop_takes_the_most_stale_box_it_is_allowed_and_leaves_the_rest():
    queue = DueQueue(capacity=4)
    for n, fraction in enumerate([0.9, 0.8, 0.7]):
        queue.offer((64 * n, 0, 0), fraction, frame=n)
    box = queue.pop(accept=lambda anchor: anchor[0] != 0)  # the most stale one is refused
    assert box.anchor == (64, 0, 0)
    assert [b.anchor for b in queue.waiting()] == [(0, 0, 0), (128, 0, 0)] and queue.dropped == 0
    assert queue.pop(accept=lambda anchor: False) is None and len(queue) == 2
    assert queue.pop().anchor == (0, 0, 0)
