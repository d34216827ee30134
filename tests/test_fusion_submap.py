"""State-gated and naive sub-map fusion on hand-built maps: each rule on its own, the label fusion
equations, block allocation and stamps, a numpy re-implementation of the rules on random maps, and a
property test that depth-observed voxels never change occupancy or depth weight.

Boxes of 16^3 voxels in a 32^3-voxel map keep the arrays small; the kernels take the box size from
the arrays, so nothing here depends on it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scfusion_ti.config import Config, load_config
from scfusion_ti.fusion import FusionCounts, fuse_submap
from scfusion_ti.geometry import world_to_map_for_up
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.testing.dense_map import box_slices, read_dense, voxel_mask, write_dense

SIZE = 16
ORIGIN = np.array([-0.8, -0.4, -0.8])
COMPLETION_LOG_ODDS = np.float32(math.log2(0.51 / 0.49))
W_MAX = 10.0
FRAME = 42


@pytest.fixture(scope="module")
def config() -> Config:
    # The paper's rules, uniform confidence; the border ramp (ours) has its own test at the end.
    return load_config(overrides=["map.extent=[1.6, 1.6, 1.6]", "map.below_camera=0.8", f"submap.size={SIZE}",
                                  "fusion.border_voxels=0"])


@pytest.fixture(scope="module")
def occupancy_map(taichi_cpu, config) -> OccupancyMap:
    return OccupancyMap(config.map, ORIGIN, world_to_map_for_up("z"))


def uniform_map(occupancy_map: OccupancyMap, log_odds: float, weight: int, label: int = 0, label_weight: float = 0.0,
                allocated: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every allocated voxel in the same state; returns the fields as read back."""
    shape = occupancy_map.shape
    fields = {
        "log_odds": np.full(shape, log_odds, np.float32),
        "depth_weight": np.full(shape, weight, np.uint8),
        "label": np.full(shape, label, np.uint8),
        "label_weight": np.full(shape, label_weight, np.float32),
        "completion_stamp": np.full(shape, 3, np.int32),
    }
    write_dense(occupancy_map, fields, np.ones(occupancy_map.grid_blocks, bool) if allocated is None else allocated)
    return read_dense(occupancy_map)[0]


def prediction(label: int, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full((SIZE,) * 3, label, np.uint8), np.full((SIZE,) * 3, confidence, np.float32)


def in_box(anchor, shape) -> np.ndarray:
    mask = np.zeros(shape, bool)
    mask[box_slices(anchor, SIZE, shape)[0]] = True
    return mask


def assert_unchanged(before: dict, after: dict, names, where: np.ndarray | None = None) -> None:
    for name in names:
        a, b = before[name], after[name]
        if where is not None:
            a, b = a[where], b[where]
        np.testing.assert_array_equal(a, b, err_msg=name)


OTHER_FIELDS = ("log_odds", "depth_weight", "label", "label_weight", "naive_label")


# --- each rule on its own ----------------------------------------------------------------------------


def test_predicted_empty_fuses_nothing_but_the_stamp(occupancy_map, config):
    before = uniform_map(occupancy_map, 3.0, 6, label=5, label_weight=2.0)
    labels, confidence = prediction(0, 0.9)
    counts = fuse_submap(occupancy_map, np.array([8, 8, 8]), labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    assert counts == FusionCounts(0, 0, 0, 0)
    assert_unchanged(before, after, OTHER_FIELDS)
    box = in_box((8, 8, 8), occupancy_map.shape)
    assert np.all(after["completion_stamp"][box] == FRAME) and np.all(after["completion_stamp"][~box] == 3)


@pytest.mark.parametrize("log_odds", [-5.0, 0.0], ids=["free", "L=0"])
def test_map_empty_voxels_are_discarded(occupancy_map, config, log_odds):
    before = uniform_map(occupancy_map, log_odds, 4, label=3, label_weight=2.0)
    labels, confidence = prediction(5, 0.9)
    counts = fuse_submap(occupancy_map, np.array([8, 8, 8]), labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    assert counts == FusionCounts(labelled=0, completed=0, discarded=SIZE**3, blocks_allocated=0)
    assert_unchanged(before, after, OTHER_FIELDS)


def test_unknown_voxels_become_occupied_but_not_observed(occupancy_map, config):
    before = uniform_map(occupancy_map, 0.0, 0)
    labels, confidence = prediction(7, 0.6)
    labels[:, : SIZE // 2] = 0  # the lower half predicted empty
    counts = fuse_submap(occupancy_map, np.array([8, 8, 8]), labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    half = SIZE**3 // 2
    assert counts == FusionCounts(labelled=half, completed=half, discarded=0, blocks_allocated=0)
    fused = np.zeros(occupancy_map.shape, bool)
    fused[8:24, 16:24, 8:24] = True
    assert np.all(after["log_odds"][fused] == COMPLETION_LOG_ODDS) and np.all(after["depth_weight"][fused] == 1)
    assert np.all(after["label"][fused] == 7)
    np.testing.assert_allclose(after["label_weight"][fused], 0.6, rtol=1e-7)
    # Occupied (L > 0, w > 0) but not observed by depth (w < 2).
    assert np.all(after["log_odds"][fused] > 0) and np.all(after["depth_weight"][fused] < 2)
    assert_unchanged(before, after, OTHER_FIELDS, where=~fused)


@pytest.mark.parametrize("log_odds, weight", [(3.0, 6), (COMPLETION_LOG_ODDS, 1)], ids=["observed", "completed"])
def test_occupied_voxels_get_labels_but_keep_occupancy(occupancy_map, config, log_odds, weight):
    before = uniform_map(occupancy_map, log_odds, weight, label=5, label_weight=4.0)
    labels, confidence = prediction(5, 0.5)
    counts = fuse_submap(occupancy_map, np.array([8, 8, 8]), labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    assert counts == FusionCounts(labelled=SIZE**3, completed=0, discarded=0, blocks_allocated=0)
    assert_unchanged(before, after, ("log_odds", "depth_weight", "label", "naive_label"))
    box = in_box((8, 8, 8), occupancy_map.shape)
    np.testing.assert_allclose(after["label_weight"][box], 4.5, rtol=1e-7)
    assert np.all(after["label_weight"][~box] == 4.0)


# (map label, W, predicted label, c) -> (label, W): DESIGN.md section 5, by hand.
LABEL_CASES = {
    "same label adds": ((5, 3.0, 5, 0.7), (5, 3.7)),
    "different, W > c, subtracts and keeps": ((5, 3.0, 8, 0.7), (5, 2.3)),
    "different, W == c, keeps": ((5, 0.5, 8, 0.5), (5, 0.0)),
    "different, W < c, switches": ((5, 0.2, 8, 0.9), (8, 0.7)),
    "unlabelled takes the prediction": ((0, 0.0, 8, 0.4), (8, 0.4)),
    "same label clamps at W_max": ((5, 9.8, 5, 0.6), (5, W_MAX)),
    "at W_max stays there": ((5, W_MAX, 5, 1.0), (5, W_MAX)),
}


@pytest.mark.parametrize("weight", [6, 0], ids=["occupied", "unknown"])
def test_label_fusion_equations(occupancy_map, config, weight):
    """One voxel per case, all in one box, in occupied or in unknown voxels."""
    shape = occupancy_map.shape
    fields = {"log_odds": np.full(shape, 3.0 if weight else 0.0, np.float32),
              "depth_weight": np.full(shape, weight, np.uint8)}
    labels, confidence = prediction(0, 0.0)
    anchor = np.array([8, 8, 8])
    fields["label"], fields["label_weight"] = np.zeros(shape, np.uint8), np.zeros(shape, np.float32)
    for n, ((label, w, predicted, c), _) in enumerate(LABEL_CASES.values()):
        fields["label"][8 + n, 8, 8], fields["label_weight"][8 + n, 8, 8] = label, w
        labels[n, 0, 0], confidence[n, 0, 0] = predicted, c
    write_dense(occupancy_map, fields, np.ones(occupancy_map.grid_blocks, bool))
    counts = fuse_submap(occupancy_map, anchor, labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    assert counts.labelled == len(LABEL_CASES) and counts.completed == (0 if weight else len(LABEL_CASES))
    for n, (name, (_, (label, w))) in enumerate(LABEL_CASES.items()):
        assert after["label"][8 + n, 8, 8] == label, name
        assert after["label_weight"][8 + n, 8, 8] == pytest.approx(w, abs=1e-6), name


def test_blocks_allocated_where_the_prediction_fills_unreached_space(occupancy_map, config):
    """Map: only block (0, 1, 2) allocated. Box from (-4, 4, 20), partly outside the extent in x and
    z, overlaps blocks x 0..1, y 0..2, z 2..3 of the grid. Predicted occupied: the box's voxel
    x in [0, 8) of the box (map x -4..3: block x 0 and outside), y in [4, 12) (map y 8..15: block
    y 1), all z (map 20..35: blocks z 2, 3 and outside)."""
    allocated = np.zeros(occupancy_map.grid_blocks, bool)
    allocated[0, 1, 2] = True
    before = uniform_map(occupancy_map, 0.0, 0, allocated=allocated)
    labels, confidence = prediction(0, 0.8)
    labels[0:8, 4:12, :] = 10
    anchor = np.array([-4, 4, 20])
    counts = fuse_submap(occupancy_map, anchor, labels, confidence, FRAME, config.fusion, config.sensor_model)
    after, blocks = read_dense(occupancy_map)
    expected_blocks = allocated.copy()
    expected_blocks[0, 1, 3] = True  # block (0, 1, 2) was allocated already
    np.testing.assert_array_equal(blocks, expected_blocks)
    assert counts.blocks_allocated == 1
    # Inside the extent the prediction covers map x 0..3, y 8..15, z 20..31: 4 * 8 * 12 voxels.
    assert counts.completed == counts.labelled == 4 * 8 * 12
    filled = np.zeros(occupancy_map.shape, bool)
    filled[0:4, 8:16, 20:32] = True
    assert np.all(after["label"][filled] == 10) and np.all(after["depth_weight"][filled] == 1)
    # The new block's other voxels stay unknown but carry the stamp, like every allocated voxel of the box.
    new_block = np.zeros(occupancy_map.shape, bool)
    new_block[0:8, 8:16, 24:32] = True
    assert np.all(after["depth_weight"][new_block & ~filled] == 0)
    stamped = voxel_mask(expected_blocks, 8) & in_box(anchor, occupancy_map.shape)
    assert np.all(after["completion_stamp"][stamped] == FRAME)
    assert np.all(after["completion_stamp"][voxel_mask(expected_blocks, 8) & ~stamped] == 3)
    assert_unchanged(before, after, OTHER_FIELDS, where=~filled & voxel_mask(allocated, 8))


# --- a numpy re-implementation on random maps --------------------------------------------------------


def random_fields(rng: np.random.Generator, shape, state_weights=(1, 1, 1, 1)) -> dict[str, np.ndarray]:
    """States drawn per voxel: unknown, empty (some at L = 0 exactly), occupied observed, completion
    only. Label weights and confidences on a quarter grid, so that ties W == c are common."""
    p = np.asarray(state_weights, float) / np.sum(state_weights)
    state = rng.choice(4, size=shape, p=p)
    weight = np.select([state == 0, state == 3], [0, 1], rng.integers(2, 101, size=shape)).astype(np.uint8)
    magnitude = rng.uniform(0.01, 60, size=shape)
    magnitude[rng.random(shape) < 0.1] = 0.0
    log_odds = np.select([state == 0, state == 1, state == 2], [0.0, -magnitude, np.maximum(magnitude, 0.01)],
                         COMPLETION_LOG_ODDS).astype(np.float32)
    return {
        "log_odds": log_odds,
        "depth_weight": weight,
        "label": rng.integers(0, 12, size=shape).astype(np.uint8),
        "label_weight": (rng.integers(0, 41, size=shape) / 4).astype(np.float32),
        "completion_stamp": rng.integers(-1, 40, size=shape).astype(np.int32),
        "naive_label": rng.integers(0, 12, size=shape).astype(np.uint8),
    }


def random_prediction(rng: np.random.Generator, occupied_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    labels = np.where(rng.random((SIZE,) * 3) < occupied_fraction, rng.integers(1, 12, size=(SIZE,) * 3), 0)
    confidence = (rng.integers(1, 5, size=(SIZE,) * 3) / 4).astype(np.float32)
    return labels.astype(np.uint8), confidence


def reference_fusion(fields, blocks, anchor, labels, confidence, frame, mode, config):
    """DESIGN.md section 5 in numpy over the whole extent: (fields, blocks, counts) after fusion."""
    f = {name: array.copy() for name, array in fields.items()}
    shape = f["label"].shape
    in_map, in_prediction = box_slices(anchor, SIZE, shape)
    predicted = np.zeros(shape, np.uint8)
    predicted[in_map] = labels[in_prediction]
    c = np.zeros(shape, np.float32)
    c[in_map] = confidence[in_prediction]
    block = config.map.block_size
    occupied_blocks = (predicted != 0).reshape(shape[0] // block, block, shape[1] // block, block,
                                               shape[2] // block, block).any(axis=(1, 3, 5))
    new_blocks = occupied_blocks & ~blocks
    blocks = blocks | occupied_blocks
    target = voxel_mask(blocks, block) & in_box(anchor, shape)
    f["completion_stamp"][target] = frame
    if mode == "naive":
        f["naive_label"][target] = predicted[target]
        counts = FusionCounts(int((target & (predicted != 0)).sum()), 0, 0, int(new_blocks.sum()))
        return f, blocks, counts
    w, log_odds, label, weight = f["depth_weight"], f["log_odds"], f["label"], f["label_weight"]
    empty = (w > 0) & (log_odds <= 0)
    candidate = target & (predicted != 0)
    fuse = candidate & ~empty
    unknown = fuse & (w == 0)
    same = fuse & (label == predicted)
    keep = fuse & ~same & (weight >= c)
    switch = fuse & ~same & (weight < c)
    new_weight = weight.copy()
    new_weight[same] = weight[same] + c[same]
    new_weight[keep] = weight[keep] - c[keep]
    new_weight[switch] = c[switch] - weight[switch]
    label[switch] = predicted[switch]
    weight[fuse] = np.minimum(new_weight[fuse], np.float32(config.fusion.label_weight_max))
    log_odds[unknown] = log_odds[unknown] + COMPLETION_LOG_ODDS
    w[unknown] = 1
    counts = FusionCounts(int(fuse.sum()), int(unknown.sum()), int((candidate & empty).sum()), int(new_blocks.sum()))
    return f, blocks, counts


@pytest.mark.parametrize("mode", ["gated", "naive"])
def test_fusion_matches_numpy_on_random_maps(occupancy_map, config, mode):
    rng = np.random.default_rng(21)
    for anchor in ([8, 8, 8], [-5, 3, 21], [19, -9, 0], [0, 0, 0]):
        allocated = rng.random(occupancy_map.grid_blocks) < 0.5
        write_dense(occupancy_map, random_fields(rng, occupancy_map.shape), allocated)
        before, blocks = read_dense(occupancy_map)
        labels, confidence = random_prediction(rng, 0.4)
        counts = fuse_submap(occupancy_map, np.array(anchor), labels, confidence, FRAME, config.fusion, config.sensor_model, mode=mode)
        after, blocks_after = read_dense(occupancy_map)
        expected, expected_blocks, expected_counts = reference_fusion(
            before, blocks, np.array(anchor), labels, confidence, FRAME, mode, config)
        assert counts == expected_counts
        assert counts.labelled > 0 and counts.blocks_allocated > 0 and (mode == "naive" or counts.discarded > 0)
        np.testing.assert_array_equal(blocks_after, expected_blocks)
        for name in expected:
            np.testing.assert_array_equal(after[name], expected[name], err_msg=name)


def test_naive_mode_writes_only_naive_label(occupancy_map, config):
    rng = np.random.default_rng(8)
    write_dense(occupancy_map, random_fields(rng, occupancy_map.shape), np.ones(occupancy_map.grid_blocks, bool))
    before, _ = read_dense(occupancy_map)
    labels, _ = random_prediction(rng, 0.5)
    counts = fuse_submap(occupancy_map, np.array([8, 8, 8]), labels, None, FRAME, config.fusion, config.sensor_model, mode="naive")
    after, _ = read_dense(occupancy_map)
    assert_unchanged(before, after, ("log_odds", "depth_weight", "label", "label_weight"))
    box = (slice(8, 24),) * 3
    np.testing.assert_array_equal(after["naive_label"][box], labels)  # predicted empty overwrites too
    outside = ~in_box((8, 8, 8), occupancy_map.shape)
    assert_unchanged(before, after, ("naive_label",), where=outside)
    assert counts.labelled == int((labels != 0).sum()) and counts.completed == counts.discarded == 0


# --- the property: depth-observed voxels keep their occupancy ----------------------------------------


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    state_weights=st.tuples(*[st.integers(0, 4)] * 4).filter(lambda t: sum(t) > 0),
    allocated_fraction=st.floats(0.0, 1.0),
    anchor=st.tuples(*[st.integers(-SIZE, 32)] * 3),
    occupied_fraction=st.floats(0.0, 1.0),
    mode=st.sampled_from(["gated", "naive"]),
)
def test_fusion_never_changes_occupancy_observed_by_depth(
    occupancy_map, config, seed, state_weights, allocated_fraction, anchor, occupied_fraction, mode
):
    rng = np.random.default_rng(seed)
    allocated = rng.random(occupancy_map.grid_blocks) < allocated_fraction
    write_dense(occupancy_map, random_fields(rng, occupancy_map.shape, state_weights), allocated)
    before, _ = read_dense(occupancy_map)
    labels, confidence = random_prediction(rng, occupied_fraction)
    fuse_submap(occupancy_map, np.array(anchor), labels, confidence, FRAME, config.fusion, config.sensor_model, mode=mode)
    after, _ = read_dense(occupancy_map)
    observed = before["depth_weight"] >= 2
    np.testing.assert_array_equal(after["log_odds"][observed], before["log_odds"][observed])
    np.testing.assert_array_equal(after["depth_weight"][observed], before["depth_weight"][observed])
    # Nothing outside the box changes at all.
    outside = ~in_box(anchor, occupancy_map.shape)
    assert_unchanged(before, after, tuple(before), where=outside)


def test_border_voxels_scale_the_label_confidence_towards_the_side_faces(occupancy_map, config):
    """fusion.border_voxels=4, border_weight=0.25: a uniform prediction (label 5, c = 0.8) into unknown
    voxels leaves W = 0.8 * f, with f by hand from each voxel's distance d to the nearer x or z face of
    the box (0 at the face): 0.25 + 0.75 * min(d / 4, 1), the lesser of x and z; y (up) plays no part.
    Occupancy and depth weight are completed as without it."""
    settings = config.fusion.model_copy(update={"border_voxels": 4, "border_weight": 0.25})
    uniform_map(occupancy_map, 0.0, 0)
    labels, confidence = prediction(5, 0.8)
    anchor = np.array([8, 8, 8])
    counts = fuse_submap(occupancy_map, anchor, labels, confidence, FRAME, settings, config.sensor_model)
    after, _ = read_dense(occupancy_map)
    assert counts.completed == counts.labelled == SIZE**3
    for i, j, k in [(0, 0, 0), (0, 7, 9), (1, 3, 8), (2, 15, 2), (3, 5, 12), (4, 4, 4), (8, 0, 8), (15, 9, 6), (9, 2, 14)]:
        d = min(i, SIZE - 1 - i, k, SIZE - 1 - k)
        expected = 0.8 * (0.25 + 0.75 * min(d / 4, 1.0))
        voxel = (8 + i, 8 + j, 8 + k)
        assert after["label_weight"][voxel] == pytest.approx(expected, abs=1e-6), (i, j, k)
        assert after["label"][voxel] == 5 and after["depth_weight"][voxel] == 1
        assert after["log_odds"][voxel] == pytest.approx(COMPLETION_LOG_ODDS, abs=1e-6)
