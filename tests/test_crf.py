"""The dense CRF against an O(N^2) brute-force mean field, on noisy blocky labels, and its write-back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scfusion_ti.config import CRFConfig
from scfusion_ti.crf import merge_write_back, regularize
from scfusion_ti.labels import NUM_SEMANTIC

W_MAX = 10.0
# DESIGN.md's CRF: p = W / W_max, labelled nodes only, kernel weight 3, W = Q x W_max written back.
LEGACY = dict(confidence_unit=None, network_weight=0.0, unlabelled_nodes=False, write_back="scale", weight=3.0)


def legacy(**changes) -> CRFConfig:
    return CRFConfig(**{**LEGACY, **changes})


def brute_force_marginals(
    labels: np.ndarray, weight: np.ndarray, nodes: np.ndarray, config: CRFConfig, w_max: float, radius: int | None,
    softmax: np.ndarray | None = None,
) -> np.ndarray:
    """Kraehenbuehl-Koltun mean field with an explicit N x N kernel, float64, all 11 labels.

    radius None: no truncation; else pairs farther than radius along any axis do not interact.
    softmax: (12, X, Y, Z) network softmax, entering as network_weight * log of its 11 semantic
    classes renormalised; unlabelled nodes have a uniform map unary.
    """
    unit = w_max if config.confidence_unit is None else config.confidence_unit
    coords = np.argwhere(nodes).astype(np.float64)
    node_labels = labels[nodes].astype(np.int64)
    p = np.clip(np.maximum(weight[nodes].astype(np.float64) / unit, config.p_min), None, config.unary_max)
    unary = np.repeat(((1.0 - p) / (NUM_SEMANTIC - 1))[:, None], NUM_SEMANTIC, axis=1)
    labelled = node_labels > 0
    unary[np.flatnonzero(labelled), node_labels[labelled] - 1] = p[labelled]
    unary[~labelled] = 1.0 / NUM_SEMANTIC
    log_unary = np.log(unary)
    if softmax is not None:
        semantic = softmax[1:][:, nodes].T.astype(np.float64)
        semantic /= semantic.sum(axis=1, keepdims=True)
        log_unary += config.network_weight * np.log(np.maximum(semantic, 1e-6))
    offsets = coords[:, None, :] - coords[None, :, :]
    kernel = np.exp(-np.sum(offsets**2, axis=2) / (2.0 * config.sigma**2))
    if radius is not None:
        kernel[np.abs(offsets).max(axis=2) > radius] = 0.0
    np.fill_diagonal(kernel, 0.0)
    q = np.exp(log_unary - log_unary.max(axis=1, keepdims=True))
    q /= q.sum(axis=1, keepdims=True)
    for _ in range(config.iterations):
        logits = log_unary + config.weight * (kernel @ q)
        logits -= logits.max(axis=1, keepdims=True)
        q = np.exp(logits)
        q /= q.sum(axis=1, keepdims=True)
    full = np.zeros(labels.shape + (NUM_SEMANTIC,))
    full[nodes] = q
    return full


def random_box(rng: np.random.Generator, shape: tuple[int, int, int], label_pool: np.ndarray, occupied: float):
    labels = rng.choice(label_pool, size=shape).astype(np.uint8)
    labels[rng.random(shape) < 0.15] = 0  # some occupied voxels without a label: not nodes
    weight = rng.uniform(0.0, 1.2 * W_MAX, size=shape).astype(np.float32)  # some above W_max: clamped
    node_mask = rng.random(shape) < occupied
    return labels, weight, node_mask


@pytest.mark.parametrize(
    "shape, label_pool",
    [
        ((8, 8, 8), np.arange(0, NUM_SEMANTIC + 1)),  # every label present
        ((7, 9, 6), np.array([0, 2, 5, 11])),  # non-cubic, 8 labels absent (their shared channel)
    ],
)
def test_marginals_match_brute_force_when_kernel_covers_box(rng, shape, label_pool):
    labels, weight, node_mask = random_box(rng, shape, label_pool, occupied=0.6)
    # Radius 20 > every offset in the box, so nothing is truncated.
    config = legacy(truncate=10.0)
    result = regularize(labels, weight, node_mask, config, W_MAX, return_marginals=True)
    expected = brute_force_marginals(labels, weight, result.nodes, config, W_MAX, radius=None)
    assert result.nodes.sum() > 100
    assert np.abs(result.marginals - expected).max() < 1e-4


def test_truncated_kernel_matches_brute_force_cube_truncation(rng):
    labels, weight, node_mask = random_box(rng, (14, 13, 12), np.arange(0, NUM_SEMANTIC + 1), occupied=0.4)
    config = legacy()  # sigma 2, truncate 3: radius 6 < box side, so truncation matters
    result = regularize(labels, weight, node_mask, config, W_MAX, return_marginals=True)
    expected = brute_force_marginals(labels, weight, result.nodes, config, W_MAX, radius=6)
    untruncated = brute_force_marginals(labels, weight, result.nodes, config, W_MAX, radius=None)
    assert np.abs(result.marginals - expected).max() < 1e-4
    assert np.abs(untruncated - expected).max() > 1e-6  # the case really exercises truncation


def test_zero_iterations_give_the_unary_by_hand():
    labels = np.zeros((3, 3, 3), np.uint8)
    weight = np.zeros((3, 3, 3), np.float32)
    labels[1, 1, 1], weight[1, 1, 1] = 4, 6.0  # p = 0.6
    labels[0, 0, 0], weight[0, 0, 0] = 7, 0.2  # p = max(0.02, 0.1) = 0.1
    labels[2, 2, 2], weight[2, 2, 2] = 1, 50.0  # p = min(5, 0.999) = 0.999
    node_mask = np.ones((3, 3, 3), bool)
    result = regularize(labels, weight, node_mask, legacy(iterations=0), W_MAX, return_marginals=True)
    for index, label, p in (((1, 1, 1), 4, 0.6), ((0, 0, 0), 7, 0.1), ((2, 2, 2), 1, 0.999)):
        expected = np.full(NUM_SEMANTIC, (1.0 - p) / 10.0)
        expected[label - 1] = p
        np.testing.assert_allclose(result.marginals[index], expected, atol=1e-6)  # float32 1 - p
        assert result.labels[index] == label
        assert result.weight[index] == pytest.approx(p * W_MAX, rel=1e-5)
    assert result.nodes.sum() == 3


def test_write_back_values_only_at_nodes(rng):
    labels, weight, node_mask = random_box(rng, (10, 10, 10), np.arange(0, NUM_SEMANTIC + 1), occupied=0.5)
    result = regularize(labels, weight, node_mask, legacy(), W_MAX, return_marginals=True)
    nodes = result.nodes
    np.testing.assert_array_equal(nodes, node_mask & (labels != 0))
    np.testing.assert_array_equal(result.labels[~nodes], labels[~nodes])
    np.testing.assert_array_equal(result.weight[~nodes], weight[~nodes])
    node_q = result.marginals[nodes]
    np.testing.assert_array_equal(result.labels[nodes], node_q.argmax(axis=1) + 1)
    np.testing.assert_allclose(result.weight[nodes], node_q.max(axis=1) * W_MAX, rtol=1e-6)
    np.testing.assert_allclose(node_q.sum(axis=1), 1.0, atol=1e-5)
    assert not result.marginals[~nodes].any()
    assert result.labels.dtype == np.uint8 and result.weight.dtype == np.float32


def test_write_back_scale_of_the_authors_code(rng):
    labels, weight, node_mask = random_box(rng, (8, 8, 8), np.arange(0, NUM_SEMANTIC + 1), occupied=0.5)
    ours = regularize(labels, weight, node_mask, legacy(), W_MAX, return_marginals=True)
    authors = regularize(labels, weight, node_mask, legacy(write_back_scale=2.0), W_MAX)
    nodes = ours.nodes
    np.testing.assert_array_equal(authors.labels, ours.labels)  # the scale changes W only
    np.testing.assert_allclose(authors.weight[nodes], ours.marginals[nodes].max(axis=1) * 2.0, rtol=1e-6)
    np.testing.assert_array_equal(authors.weight[~nodes], weight[~nodes])


def blocky_scene(size: int) -> np.ndarray:
    """Ground-truth labels: four slabs along x, with a box of a fifth label inside."""
    truth = np.empty((size, size, size), np.uint8)
    for slab, label in enumerate((2, 3, 8, 10)):
        truth[slab * size // 4 : (slab + 1) * size // 4] = label
    quarter = size // 4
    truth[quarter : 3 * quarter, quarter : 2 * quarter, quarter : 3 * quarter] = 5
    return truth


def test_crf_removes_label_noise_on_blocky_scene():
    rng = np.random.default_rng(7)
    size = 64
    truth = blocky_scene(size)
    node_mask = rng.random(truth.shape) < 0.3
    weight = rng.uniform(0.3 * W_MAX, W_MAX, size=truth.shape).astype(np.float32)
    noisy = truth.copy()
    corrupt = node_mask & (rng.random(truth.shape) < 0.3)
    # A different label each, so exactly these voxels are wrong, with confidences as high as the clean ones.
    noisy[corrupt] = (truth[corrupt] - 1 + rng.integers(1, NUM_SEMANTIC, corrupt.sum())) % NUM_SEMANTIC + 1
    weight[corrupt] = rng.uniform(0.0, W_MAX, corrupt.sum())

    result = regularize(noisy, weight, node_mask, legacy(), W_MAX)
    accuracy_before = np.mean(noisy[node_mask] == truth[node_mask])
    accuracy_after = np.mean(result.labels[node_mask] == truth[node_mask])
    assert accuracy_before == pytest.approx(0.7, abs=0.02)
    assert accuracy_after > accuracy_before + 0.2
    assert accuracy_after > 0.95


def test_merge_skips_voxels_modified_after_the_snapshot(rng):
    labels, weight, node_mask = random_box(rng, (10, 10, 10), np.arange(0, NUM_SEMANTIC + 1), occupied=0.5)
    result = regularize(labels, weight, node_mask, CRFConfig(), W_MAX)
    node_indices = [tuple(index) for index in np.argwhere(result.nodes)]
    relabelled, reweighted = node_indices[0], node_indices[1]
    outside = tuple(np.argwhere(~result.nodes)[0])

    current_labels, current_weight = labels.copy(), weight.copy()
    current_labels[relabelled] = labels[relabelled] % NUM_SEMANTIC + 1  # fusion changed its label
    current_weight[reweighted] = weight[reweighted] + 0.5  # fusion changed only its confidence
    current_labels[outside], current_weight[outside] = 9, 1.25  # a non-node changed too

    merged = merge_write_back(labels, weight, current_labels, current_weight, result)
    assert merged.skipped == 2
    assert merged.written == result.nodes.sum() - 2
    for index in (relabelled, reweighted, outside):
        assert merged.labels[index] == current_labels[index]
        assert merged.weight[index] == current_weight[index]
    untouched = result.nodes.copy()
    untouched[relabelled] = untouched[reweighted] = False
    np.testing.assert_array_equal(merged.labels[untouched], result.labels[untouched])
    np.testing.assert_array_equal(merged.weight[untouched], result.weight[untouched])
    assert merged.labels[outside] == 9 and merged.weight[outside] == np.float32(1.25)


def test_no_nodes_leaves_everything_unchanged(rng):
    labels, weight, _ = random_box(rng, (6, 6, 6), np.arange(0, NUM_SEMANTIC + 1), occupied=0.5)
    result = regularize(labels, weight, np.zeros(labels.shape, bool), CRFConfig(), W_MAX)
    assert not result.nodes.any()
    np.testing.assert_array_equal(result.labels, labels)
    np.testing.assert_array_equal(result.weight, weight)
    merged = merge_write_back(labels, weight, labels, weight, result)
    assert merged.written == 0 and merged.skipped == 0


def test_rejects_wrong_dtypes(rng):
    labels, weight, node_mask = random_box(rng, (4, 4, 4), np.arange(0, NUM_SEMANTIC + 1), occupied=0.5)
    with pytest.raises(AssertionError, match="label_weight"):
        regularize(labels, weight.astype(np.float64), node_mask, CRFConfig(), W_MAX)
    with pytest.raises(AssertionError, match="label ids"):
        regularize(np.full_like(labels, 12), weight, node_mask, CRFConfig(), W_MAX)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_brute_force(rng):
    labels, weight, node_mask = random_box(rng, (8, 8, 8), np.arange(0, NUM_SEMANTIC + 1), occupied=0.6)
    config = legacy(truncate=10.0)
    result = regularize(labels, weight, node_mask, config, W_MAX, device="cuda", return_marginals=True)
    expected = brute_force_marginals(labels, weight, result.nodes, config, W_MAX, radius=None)
    assert np.abs(result.marginals - expected).max() < 1e-4


# --- the unary from what the system knows, and the bounded write-back -------------------------------


def random_softmax(rng: np.random.Generator, shape: tuple[int, int, int]) -> np.ndarray:
    logits = rng.normal(0.0, 2.0, size=(NUM_SEMANTIC + 1, *shape))
    softmax = np.exp(logits - logits.max(axis=0))
    return (softmax / softmax.sum(axis=0)).astype(np.float32)


@pytest.mark.parametrize("unlabelled_nodes", [False, True])
def test_network_and_confidence_unary_match_brute_force(rng, unlabelled_nodes):
    labels, weight, node_mask = random_box(rng, (7, 8, 6), np.arange(0, NUM_SEMANTIC + 1), occupied=0.6)
    weight /= W_MAX  # confidences of one completion or so, where U = 1 matters
    softmax = random_softmax(rng, labels.shape)
    config = CRFConfig(truncate=10.0, confidence_unit=1.0, network_weight=0.7, unlabelled_nodes=unlabelled_nodes)
    # Every label is a channel of its own: the pooled channel is the only approximation with the network term.
    result = regularize(labels, weight, node_mask, config, W_MAX, network_softmax=softmax, return_marginals=True,
                        share_absent_labels=False)
    expected = brute_force_marginals(labels, weight, result.nodes, config, W_MAX, radius=None, softmax=softmax)
    np.testing.assert_array_equal(result.nodes, node_mask if unlabelled_nodes else node_mask & (labels != 0))
    assert np.abs(result.marginals - expected).max() < 1e-4


def test_zero_iterations_with_unit_one_give_the_unary_by_hand():
    labels = np.zeros((2, 2, 2), np.uint8)
    weight = np.zeros((2, 2, 2), np.float32)
    labels[0, 0, 0], weight[0, 0, 0] = 4, 0.6  # one completion at softmax 0.6: p = 0.6 (DESIGN.md: 0.1)
    labels[1, 1, 1], weight[1, 1, 1] = 2, 3.0  # p = min(3, 0.999)
    result = regularize(labels, weight, np.ones((2, 2, 2), bool), CRFConfig(iterations=0, confidence_unit=1.0),
                        W_MAX, return_marginals=True)
    for index, label, p in (((0, 0, 0), 4, 0.6), ((1, 1, 1), 2, 0.999)):
        expected = np.full(NUM_SEMANTIC, (1.0 - p) / 10.0)
        expected[label - 1] = p
        np.testing.assert_allclose(result.marginals[index], expected, atol=1e-6)


def uniform_region_with_one_odd_voxel(odd_weight: float):
    """A 9^3 box all labelled 3 at weight 0.9 (one completion), its centre labelled 8 at `odd_weight`."""
    labels = np.full((9, 9, 9), 3, np.uint8)
    weight = np.full(labels.shape, 0.9, np.float32)
    labels[4, 4, 4], weight[4, 4, 4] = 8, odd_weight
    return labels, weight, np.ones(labels.shape, bool)


def test_a_confident_voxel_keeps_its_label():
    # Kernel weight 0.05: a full 9^3 neighbourhood sends about 0.05 x 116 = 5.8 nats, less than the
    # 9.2 of p = 0.999 (six agreeing completions).
    labels, weight, nodes = uniform_region_with_one_odd_voxel(odd_weight=6.0)
    result = regularize(labels, weight, nodes, CRFConfig(confidence_unit=1.0, weight=0.05), W_MAX)
    assert result.labels[4, 4, 4] == 8 and result.weight[4, 4, 4] == 6.0
    np.testing.assert_array_equal(result.labels, labels)
    # DESIGN.md's CRF (weight 3: about 350 nats of neighbours against p = 6 / W_max) gives it up.
    assert regularize(labels, weight, nodes, legacy(), W_MAX).labels[4, 4, 4] == 3


def test_an_unlabelled_occupied_voxel_takes_its_regions_label():
    labels, weight, nodes = uniform_region_with_one_odd_voxel(odd_weight=0.0)
    labels[4, 4, 4] = 0  # occupied, never labelled (e.g. predicted empty where depth saw a surface)
    result = regularize(labels, weight, nodes, CRFConfig(unlabelled_nodes=True, confidence_unit=1.0), W_MAX)
    assert result.labels[4, 4, 4] == 3
    assert 0.0 < result.weight[4, 4, 4] <= 1.0  # at most what one completion gives
    assert regularize(labels, weight, nodes, CRFConfig(unlabelled_nodes=False), W_MAX).labels[4, 4, 4] == 0


def test_an_unlabelled_voxel_out_of_reach_of_any_label_stays_unlabelled():
    labels = np.zeros((20, 3, 3), np.uint8)
    weight = np.zeros(labels.shape, np.float32)
    labels[0], weight[0] = 5, 0.8
    # One iteration: a label reaches the kernel's radius (6 voxels), no farther; x >= 10 is out of reach.
    config = CRFConfig(unlabelled_nodes=True, iterations=1)
    result = regularize(labels, weight, np.ones(labels.shape, bool), config, W_MAX)
    assert (result.labels[1:4] == 5).all()
    assert (result.labels[10:] == 0).all() and (result.weight[10:] == 0).all()


def test_bounded_write_back_never_raises_a_confidence(rng):
    labels, weight, node_mask = random_box(rng, (12, 12, 12), np.arange(0, NUM_SEMANTIC + 1), occupied=0.6)
    weight /= 4.0
    config = CRFConfig(write_back="bounded", confidence_unit=1.0, unlabelled_nodes=True, network_weight=0.5)
    result = regularize(labels, weight, node_mask, config, W_MAX, network_softmax=random_softmax(rng, labels.shape),
                        return_marginals=True)
    labelled = result.nodes & (labels != 0)
    assert (result.weight[labelled] <= weight[labelled]).all()
    changed = labelled & (result.labels != labels)
    assert changed.sum() > 20  # the case really relabels
    kept = labelled & ~changed
    np.testing.assert_array_equal(result.weight[kept], weight[kept])  # a kept label keeps its weight exactly
    newly = result.nodes & (labels == 0) & (result.labels != 0)
    assert newly.any() and (result.weight[newly] <= 1.0).all()
    q_new = np.take_along_axis(result.marginals[changed], result.labels[changed, None].astype(np.int64) - 1, 1)[:, 0]
    np.testing.assert_allclose(result.weight[changed], np.minimum(weight[changed], q_new), rtol=1e-6)


def test_relabel_margin_keeps_labels_without_a_clear_majority(rng):
    labels, weight, node_mask = random_box(rng, (10, 10, 10), np.arange(1, NUM_SEMANTIC + 1), occupied=0.7)
    weight /= W_MAX
    # Kernel weight 0.3: random labels meet both clear and unclear neighbourhood majorities.
    loose = regularize(labels, weight, node_mask, CRFConfig(relabel_margin=0.0, weight=0.3), W_MAX,
                       return_marginals=True)
    strict = regularize(labels, weight, node_mask, CRFConfig(relabel_margin=0.5, weight=0.3), W_MAX)
    labelled = loose.nodes & (labels != 0)  # random_box leaves some unlabelled: their rule is the runner-up's
    q = loose.marginals[labelled]
    own = np.take_along_axis(q, labels[labelled, None].astype(np.int64) - 1, 1)[:, 0]
    clear = q.max(axis=1) - own >= 0.5
    np.testing.assert_array_equal(strict.labels[labelled] != labels[labelled], clear)
    assert 0 < clear.sum() < (loose.labels[labelled] != labels[labelled]).sum()


def test_unlabelled_voxels_the_network_is_sure_are_empty_are_no_nodes():
    labels, weight, nodes = uniform_region_with_one_odd_voxel(odd_weight=0.0)
    labels[4, 4, 4] = labels[2, 2, 2] = 0
    softmax = np.full((NUM_SEMANTIC + 1, *labels.shape), 0.01, np.float32)
    softmax[3] = 0.89  # label 3 where labelled
    softmax[:, 4, 4, 4], softmax[0, 4, 4, 4], softmax[3, 4, 4, 4] = 0.005, 0.9, 0.045  # sure it is empty
    softmax[:, 2, 2, 2], softmax[0, 2, 2, 2], softmax[3, 2, 2, 2] = 0.02, 0.6, 0.2  # unsure
    config = CRFConfig(unlabelled_nodes=True, unlabelled_max_empty=0.7)
    result = regularize(labels, weight, nodes, config, W_MAX, network_softmax=softmax)
    assert not result.nodes[4, 4, 4] and result.labels[4, 4, 4] == 0 and result.weight[4, 4, 4] == 0
    assert result.nodes[2, 2, 2] and result.labels[2, 2, 2] == 3
    everything = regularize(labels, weight, nodes, config.model_copy(update={"unlabelled_max_empty": 1.0}), W_MAX,
                            network_softmax=softmax)
    assert everything.labels[4, 4, 4] == 3
