"""The CRF's snapshot of a box and the write-back of its result: against numpy on the dense map,
skipping voxels changed in between, and agreeing with crf.merge_write_back on random data."""

from __future__ import annotations

import numpy as np
import pytest

from scfusion_ti.config import Config, load_config
from scfusion_ti.crf import CRFResult, merge_write_back, regularize
from scfusion_ti.fusion import fuse_submap, read_crf_snapshot, write_back_crf
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.testing.dense_map import box_slices, read_dense, voxel_mask, write_dense

SIZE = 16
ORIGIN = np.array([-0.8, -0.4, -0.8])


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(overrides=["map.extent=[1.6, 1.6, 1.6]", "map.below_camera=0.8", f"submap.size={SIZE}"])


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config) -> OccupancyMap:
    return OccupancyMap(config.map, ORIGIN, world_to_map_for_up("z"))


def random_labelled_map(occupancy_map: OccupancyMap, rng: np.random.Generator) -> None:
    """Unknown, empty and occupied voxels with random labels and weights in random blocks."""
    shape = occupancy_map.shape
    state = rng.integers(0, 3, size=shape)
    fields = {
        "log_odds": np.select([state == 1, state == 2], [-2.0, 2.0], 0.0).astype(np.float32),
        "depth_weight": np.where(state == 0, 0, rng.integers(1, 20, size=shape)).astype(np.uint8),
        "label": rng.integers(0, 12, size=shape).astype(np.uint8),
        "label_weight": rng.uniform(0, 10, size=shape).astype(np.float32),
    }
    write_dense(occupancy_map, fields, rng.random(occupancy_map.grid_blocks) < 0.7)


def box_of(array: np.ndarray, anchor, fill) -> np.ndarray:
    """The box of a dense extent array, `fill` outside the extent."""
    out = np.full((SIZE,) * 3, fill, array.dtype)
    in_map, in_box = box_slices(anchor, SIZE, array.shape)
    out[in_box] = array[in_map]
    return out


@pytest.mark.parametrize("anchor", [(8, 8, 8), (-5, 20, 3)], ids=["inside", "partly-outside"])
def test_snapshot_matches_numpy(occupancy_map, anchor):
    random_labelled_map(occupancy_map, np.random.default_rng(1))
    fields, blocks = read_dense(occupancy_map)
    snapshot = read_crf_snapshot(occupancy_map, np.array(anchor), SIZE)
    allocated = voxel_mask(blocks, occupancy_map.block_size)
    occupied = allocated & (fields["depth_weight"] > 0) & (fields["log_odds"] > 0)  # labelled or not
    np.testing.assert_array_equal(snapshot.labels, box_of(fields["label"], anchor, 0))
    np.testing.assert_array_equal(snapshot.label_weight, box_of(fields["label_weight"], anchor, 0))
    np.testing.assert_array_equal(snapshot.node_mask, box_of(occupied, anchor, False))
    assert snapshot.node_mask.dtype == np.bool_ and 0 < snapshot.node_mask.sum() < SIZE**3


def random_result(snapshot, rng: np.random.Generator) -> CRFResult:
    labels = snapshot.labels.copy()
    weight = snapshot.label_weight.copy()
    nodes = snapshot.node_mask
    labels[nodes] = rng.integers(1, 12, size=int(nodes.sum()))
    weight[nodes] = rng.uniform(0, 10, size=int(nodes.sum()))
    return CRFResult(labels, weight, nodes.copy())


@pytest.mark.parametrize("anchor", [(8, 8, 8), (20, -3, 25)], ids=["inside", "partly-outside"])
def test_write_back_agrees_with_merge_write_back(occupancy_map, anchor):
    rng = np.random.default_rng(2)
    random_labelled_map(occupancy_map, rng)
    anchor = np.array(anchor)
    snapshot = read_crf_snapshot(occupancy_map, anchor, SIZE)
    result = random_result(snapshot, rng)
    # The map moves on between snapshot and write-back: some labels, some weights change.
    fields, blocks = read_dense(occupancy_map)
    in_map, _ = box_slices(anchor, SIZE, occupancy_map.shape)
    changed_label = rng.random(occupancy_map.shape) < 0.1
    changed_weight = rng.random(occupancy_map.shape) < 0.1
    fields["label"][changed_label] = (fields["label"][changed_label] + 1) % 12
    fields["label_weight"][changed_weight] += np.float32(0.25)
    write_dense(occupancy_map, fields, blocks)
    current, _ = read_dense(occupancy_map)
    expected = merge_write_back(snapshot.labels, snapshot.label_weight, box_of(current["label"], anchor, 0),
                                box_of(current["label_weight"], anchor, 0), result)
    counts = write_back_crf(occupancy_map, snapshot, result)
    after, _ = read_dense(occupancy_map)
    assert (counts.written, counts.skipped) == (expected.written, expected.skipped)
    assert expected.written > 0 and expected.skipped > 0
    np.testing.assert_array_equal(box_of(after["label"], anchor, 0), expected.labels)
    np.testing.assert_array_equal(box_of(after["label_weight"], anchor, 0), expected.weight)
    # Outside the box, and in every other field, nothing moved.
    outside = np.ones(occupancy_map.shape, bool)
    outside[in_map] = False
    for name in after:
        where = outside if name in ("label", "label_weight") else np.ones_like(outside)
        np.testing.assert_array_equal(after[name][where], current[name][where], err_msg=name)


def test_write_back_skips_a_voxel_fused_in_between(occupancy_map, config):
    """extract/fuse, snapshot, CRF, then a second fusion touches one node before the write-back."""
    shape = occupancy_map.shape
    write_dense(occupancy_map, {"log_odds": np.full(shape, 2.0, np.float32),
                                "depth_weight": np.full(shape, 6, np.uint8)}, np.ones(occupancy_map.grid_blocks, bool))
    anchor = np.array([8, 8, 8])
    rng = np.random.default_rng(4)
    labels = rng.choice(np.array([3, 5, 10], np.uint8), size=(SIZE,) * 3)
    confidence = rng.uniform(0.3, 1.0, size=(SIZE,) * 3).astype(np.float32)
    fuse_submap(occupancy_map, anchor, labels, confidence, frame=1, settings=config.fusion,
                sensor_model=config.sensor_model)
    snapshot = read_crf_snapshot(occupancy_map, anchor, SIZE)
    assert snapshot.node_mask.all()
    result = regularize(snapshot.labels, snapshot.label_weight, snapshot.node_mask, config.crf,
                        config.fusion.label_weight_max)
    # Meanwhile one voxel gets another prediction.
    touched = (3, 4, 5)
    second = np.zeros((SIZE,) * 3, np.uint8)
    second[touched] = 11
    fuse_submap(occupancy_map, anchor, second, np.full((SIZE,) * 3, 0.9, np.float32), frame=2,
                settings=config.fusion,
                sensor_model=config.sensor_model)
    touched_before, _ = read_dense(occupancy_map)
    in_map = tuple(a + t for a, t in zip(anchor, touched))
    kept_label, kept_weight = touched_before["label"][in_map], touched_before["label_weight"][in_map]
    counts = write_back_crf(occupancy_map, snapshot, result)
    after, _ = read_dense(occupancy_map)
    assert (counts.written, counts.skipped) == (SIZE**3 - 1, 1)
    assert (after["label"][in_map], after["label_weight"][in_map]) == (kept_label, kept_weight)
    box = (slice(8, 24),) * 3
    written = np.ones((SIZE,) * 3, bool)
    written[touched] = False
    np.testing.assert_array_equal(after["label"][box][written], result.labels[written])
    np.testing.assert_array_equal(after["label_weight"][box][written], result.weight[written])
    # The CRF did change something, so the comparison above is not vacuous.
    assert (result.labels != snapshot.labels).any()


@pytest.mark.parametrize("write_back", ["bounded", "scale"])
def test_a_later_completion_can_still_correct_what_the_crf_relabelled(occupancy_map, config, write_back):
    """One odd voxel in a uniform box: the CRF relabels it to its neighbours' label; the next completion
    predicts the odd label again with confidence 0.9. The bounded write-back (W <= its pre-CRF 0.35)
    lets that prediction win; DESIGN.md's W = Q x W_max (about 10) locks the smoothed label in."""
    shape = occupancy_map.shape
    write_dense(occupancy_map, {"log_odds": np.full(shape, 2.0, np.float32),
                                "depth_weight": np.full(shape, 6, np.uint8)}, np.ones(occupancy_map.grid_blocks, bool))
    anchor, odd = np.array([8, 8, 8]), (7, 7, 7)
    labels = np.full((SIZE,) * 3, 3, np.uint8)
    confidence = np.full((SIZE,) * 3, 0.9, np.float32)
    labels[odd], confidence[odd] = 8, 0.35
    fuse_submap(occupancy_map, anchor, labels, confidence, frame=1, settings=config.fusion,
                sensor_model=config.sensor_model)
    snapshot = read_crf_snapshot(occupancy_map, anchor, SIZE)
    crf_config = config.crf.model_copy(update={"write_back": write_back, "confidence_unit": 1.0, "weight": 1.0})
    result = regularize(snapshot.labels, snapshot.label_weight, snapshot.node_mask, crf_config,
                        config.fusion.label_weight_max)
    write_back_crf(occupancy_map, snapshot, result)
    in_map = tuple(a + o for a, o in zip(anchor, odd))
    relabelled, _ = read_dense(occupancy_map)
    assert relabelled["label"][in_map] == 3  # the CRF relabelled it

    again = np.zeros((SIZE,) * 3, np.uint8)
    again[odd] = 8
    fuse_submap(occupancy_map, anchor, again, np.full((SIZE,) * 3, 0.9, np.float32), frame=2,
                settings=config.fusion,
                sensor_model=config.sensor_model)
    after, _ = read_dense(occupancy_map)
    if write_back == "bounded":
        assert relabelled["label_weight"][in_map] <= np.float32(0.35)
        assert after["label"][in_map] == 8
    else:
        assert relabelled["label_weight"][in_map] > 9.0
        assert after["label"][in_map] == 3
