"""Dense CRF regularisation of one sub-map's labels (DESIGN.md section 5; paper section 3.2.4).

Nodes are the voxels the caller marks occupied whose label is not 0 (empty is not a CRF label) and,
with `config.unlabelled_nodes`, also the occupied voxels without a label (where the network's
softmax is at hand, only those it calls empty with probability below `unlabelled_max_empty`: an
occupied voxel the network is sure is empty is more often depth noise than a missed surface). Each node i takes one of
the L = 11 semantic labels l = 1..11. The energy minimised is the fully connected Potts CRF of
Kraehenbuehl and Koltun (2011) with one Gaussian kernel on voxel coordinates:

    E(x) = sum_i psi_i(x_i) + sum_{i < j} w * k(i, j) * [x_i != x_j]

    psi_i(l) = -log m_i(l) - a * log s_i(l)
    m_i(label_i) = p_i,   m_i(l) = (1 - p_i) / (L - 1) otherwise;   m_i = 1 / L for an unlabelled node
    p_i      = min(max(W_i / U, p_min), unary_max)
    s_i(l)   = the network's softmax of label l at i, renormalised over the 11 labels (a > 0 only)
    k(i, j)  = exp(-|c_i - c_j|^2 / (2 sigma^2))   (unnormalised; c = integer voxel coordinates),
               0 where |c_i - c_j| exceeds the truncation radius along any axis (a cube),

with w = config.weight, sigma = config.sigma, a = config.network_weight (the box's softmax, which
the completion worker holds for the box it just completed), and U = config.confidence_unit (1: the
largest weight one completion gives), or W_max where it is null (DESIGN.md's p = W / W_max, which
clamps every voxel completed once to p_min: see docs/RESULTS.md). Mean field approximates
P(x) ~ exp(-E(x)) by a product of per-node marginals Q_i and iterates

    m_i(l) = sum_{j node, j != i} k(i, j) Q_j(l)
    Q_i(l) = softmax_l( -psi_i(l) - w * sum_{l' != l} m_i(l') )
           = softmax_l( log u_i(l) + w * m_i(l) ),   log u_i = -psi_i

(the second form because sum_l' m_i(l') does not depend on l, and softmax ignores a per-node
constant), starting from Q = softmax(log u). Non-nodes neither send nor receive messages.

How the message is computed (ours): the Gaussian factorises over the axes, so the filter is
three 1-D passes; each pass is a matrix product with the banded (truncated) Gaussian matrix of
that axis, which needs no permutes, runs as GEMM (on this 2-core CPU 15-30x faster than conv1d
on the reshaped tensor) and works unchanged on CUDA tensors. The product of the three centre
taps is 1, so subtracting Q_i removes exactly k(i, i). The truncation is a cube: |d| <= r along
each axis, r = floor(truncate * sigma). Two shortcuts: the grid is cropped to the bounding box of
the nodes (exact: outside it there is nobody to send), and the labels that are no node's label
(nor, with the network term, any node's network argmax) share one channel, counted with its
multiplicity in the softmax. Without the network term this is exact (their unaries, hence their
marginals, are equal at every node by symmetry); with it, the shared channel's s is the mean of
theirs, an approximation over labels that nothing in the box votes for.

Write-back (`config.write_back`), at nodes only, every other voxel unchanged:
- "scale" (DESIGN.md): label = argmax_l Q and W = Q(label) * write_back_scale (null: W_max),
  capped at W_max.
- "bounded" (ours): never more confident than the evidence. A labelled node whose argmax is its
  own label keeps label and weight; one whose argmax is another label l takes it only where
  Q(l) - Q(label) >= relabel_margin, with W = min(W, Q(l) * U), so the next completion of the
  place can still overturn it.
In both, an unlabelled node takes argmax Q only where Q(best) exceeds the runner-up by more than
max(relabel_margin, UNLABELLED_EVIDENCE) (a node no labelled neighbour reaches stays unlabelled),
with W = min(Q(best) * U, W_max): at most what one completion gives.
`merge_write_back` defines how the result meets a map that moved on meanwhile: voxels whose label
or weight changed after the snapshot are skipped. ``config.enabled`` is the caller's switch;
`regularize` always runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from scfusion_ti.config import CRFConfig
from scfusion_ti.labels import NUM_SEMANTIC

# Softmax exponents (relative to a node's largest) are floored at -60: exp of a float32 that
# underflows towards the denormal range takes a slow path (10x on x86), and a marginal moves
# by under 1e-26, far below float32 resolution of the marginals that matter.
LOG_MARGINAL_FLOOR = -60.0
# An unlabelled node is labelled only where its best label's marginal beats the runner-up by more than
# this: with no labelled node within the kernel's reach its marginals are uniform (ties everywhere).
UNLABELLED_EVIDENCE = 1e-3
# The network's renormalised softmax is floored here before its log (a hard 0 would forbid a label).
SOFTMAX_FLOOR = 1e-6

# Applies the full Gaussian k (self term included) to a (C, X, Y, Z) tensor; same shape out.
GaussianFilter = Callable[[torch.Tensor], torch.Tensor]
# Builds a GaussianFilter from ((C, X, Y, Z), sigma, radius, device, dtype).
FilterFactory = Callable[[tuple[int, int, int, int], float, int, torch.device, torch.dtype], GaussianFilter]


@dataclass(frozen=True)
class CRFResult:
    """What the CRF would write: full-box arrays, equal to the input away from `nodes`."""

    labels: np.ndarray  # uint8 (X, Y, Z)
    weight: np.ndarray  # float32 (X, Y, Z)
    nodes: np.ndarray  # bool (X, Y, Z): the voxels the CRF regularised
    marginals: np.ndarray | None = None  # float32 (X, Y, Z, 11), Q(label id - 1); 0 off nodes


@dataclass(frozen=True)
class WriteBack:
    """The map arrays after merging a CRF result, and how many nodes were written or skipped."""

    labels: np.ndarray  # uint8 (X, Y, Z)
    weight: np.ndarray  # float32 (X, Y, Z)
    written: int
    skipped: int


def kernel_radius(config: CRFConfig) -> int:
    """Taps with |d| <= truncate * sigma are kept (d integer, so the floor of it)."""
    return int(math.floor(config.truncate * config.sigma + 1e-9))


def gaussian_band_matrix(
    length: int, sigma: float, radius: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """(length, length) matrix T[a, b] = exp(-(a - b)^2 / (2 sigma^2)) for |a - b| <= radius, else 0.

    Multiplying by T along an axis is the truncated 1-D Gaussian filter with zero padding.
    """
    index = torch.arange(length, device=device, dtype=torch.float64)
    offset = index[:, None] - index[None, :]
    band = torch.exp(-offset * offset / (2.0 * sigma * sigma))
    band = torch.where(offset.abs() <= radius, band, torch.zeros_like(band))
    return band.to(dtype)


def separable_gaussian_filter(
    shape: tuple[int, int, int, int], sigma: float, radius: int, device: torch.device, dtype: torch.dtype
) -> GaussianFilter:
    """The 3-D Gaussian on (C, X, Y, Z) as three 1-D passes, each a product with a banded matrix.

    The passes write into two buffers allocated once: a fresh 10 MB result per pass costs as much
    as the product itself in page faults on the CPU. So the returned tensor is overwritten by the
    next call.
    """
    channels, size_x, size_y, size_z = shape
    band_x, band_y, band_z = (gaussian_band_matrix(n, sigma, radius, device, dtype) for n in shape[1:])
    # Stride-0 batches of one matrix: bmm then runs one GEMM per (channel, x) slice.
    band_y_batched = band_y.expand(channels * size_x, size_y, size_y)
    band_x_batched = band_x.expand(channels, size_x, size_x)
    along_z = torch.empty(shape, dtype=dtype, device=device)
    along_y = torch.empty(shape, dtype=dtype, device=device)

    def apply(values: torch.Tensor) -> torch.Tensor:
        assert values.shape == shape, f"filter built for {shape}, got {tuple(values.shape)}"
        # The bands are symmetric, so right- and left-multiplication both filter.
        torch.matmul(values.reshape(-1, size_z), band_z, out=along_z.view(-1, size_z))
        torch.bmm(band_y_batched, along_z.view(-1, size_y, size_z), out=along_y.view(-1, size_y, size_z))
        torch.bmm(band_x_batched, along_y.view(channels, size_x, -1), out=along_z.view(channels, size_x, -1))
        return along_z

    return apply


def mean_field(
    log_unary: torch.Tensor,
    log_multiplicity: torch.Tensor,
    node_index: torch.Tensor,
    grid_shape: tuple[int, int, int],
    weight: float,
    iterations: int,
    gaussian_filter: GaussianFilter,
) -> torch.Tensor:
    """Mean-field marginals (C, N) of one label of each channel at each node.

    log_unary: (C, N) log u at the N nodes; log_multiplicity: (C,) log of how many labels share
    each channel (0 for a label of its own), since the softmax runs over labels, not channels;
    node_index: int64 (N,) flat indices of the nodes in a grid of grid_shape, where messages are
    filtered (non-nodes stay 0 there, so they neither send nor receive).
    """
    channels = log_unary.shape[0]
    shift = log_multiplicity.view(-1, 1)
    inverse_multiplicity = torch.exp(-shift)

    def normalised(logits: torch.Tensor) -> torch.Tensor:
        counted = logits + shift
        exponent = counted - counted.amax(dim=0, keepdim=True)
        scaled = exponent.clamp_(min=LOG_MARGINAL_FLOOR).exp_()
        return scaled.div_(scaled.sum(dim=0, keepdim=True)).mul_(inverse_multiplicity)

    grid = torch.zeros(channels, math.prod(grid_shape), dtype=log_unary.dtype, device=log_unary.device)
    marginals = normalised(log_unary)
    for _ in range(iterations):
        grid.index_copy_(1, node_index, marginals)
        filtered = gaussian_filter(grid.view(channels, *grid_shape)).reshape(channels, -1)
        message = filtered.index_select(1, node_index).sub_(marginals)  # drops k(i, i) = 1
        marginals = normalised(torch.add(log_unary, message, alpha=weight))
    return marginals


def needs_network_softmax(config: CRFConfig) -> bool:
    """Whether `regularize` with this config reads the network's softmax: for the network term of the
    unary, or to choose the unlabelled nodes (the completion worker keeps the softmax only then)."""
    return config.network_weight > 0 or (config.unlabelled_nodes and config.unlabelled_max_empty < 1.0)


def regularize(
    labels: np.ndarray,
    label_weight: np.ndarray,
    node_mask: np.ndarray,
    config: CRFConfig,
    w_max: float,
    *,
    network_softmax: np.ndarray | None = None,
    device: str | torch.device = "cpu",
    return_marginals: bool = False,
    share_absent_labels: bool = True,
    filter_factory: FilterFactory = separable_gaussian_filter,
) -> CRFResult:
    """Mean-field dense CRF over the box's nodes and its write-back rule (module docstring).

    labels: uint8 (X, Y, Z) ids 0..11; label_weight: float32 (X, Y, Z) confidence W >= 0;
    node_mask: bool (X, Y, Z), the occupied voxels; w_max: config.fusion.label_weight_max;
    network_softmax: float32 (12, X, Y, Z), the network's softmax of this box (class 0 = empty),
    used where config.network_weight > 0 (ignored otherwise, and the term is dropped without it).
    The computation runs in float32 on `device`; the arrays come back as numpy.
    """
    _check_inputs(labels, label_weight, node_mask, w_max)
    use_network = network_softmax is not None and config.network_weight > 0
    if use_network:
        assert network_softmax.shape == (NUM_SEMANTIC + 1, *labels.shape), (
            f"network_softmax must be (12, X, Y, Z) = {(NUM_SEMANTIC + 1, *labels.shape)}"
        )
    nodes = _nodes(labels, node_mask, config, network_softmax)
    new_labels = labels.copy()
    new_weight = label_weight.copy()
    marginals_out = np.zeros(labels.shape + (NUM_SEMANTIC,), np.float32) if return_marginals else None
    if not nodes.any() or (not (nodes & (labels != 0)).any() and not use_network):
        # No node carries any evidence: nothing can be regularised (unlabelled nodes stay so).
        return CRFResult(new_labels, new_weight, nodes & (labels != 0), marginals_out)

    crop = _bounding_box(nodes)
    crop_nodes = nodes[crop]
    node_labels = labels[crop][crop_nodes]
    node_softmax = _semantic_softmax(network_softmax[(slice(None), *crop)][:, crop_nodes]) if use_network else None
    voted = node_labels if node_softmax is None else np.concatenate([node_labels, node_softmax.argmax(0) + 1])
    channel_labels, channel_of_label, log_multiplicity = _channel_layout(voted, share_absent_labels)

    device = torch.device(device)
    to_device = lambda array: torch.from_numpy(array).to(device)  # noqa: E731
    unit = w_max if config.confidence_unit is None else config.confidence_unit
    node_weight = label_weight[crop][crop_nodes]
    log_unary = _log_unary(to_device(node_labels.astype(np.int64)), to_device(node_weight),
                           to_device(channel_labels), config, unit)
    if node_softmax is not None:
        log_unary += config.network_weight * to_device(_channel_log_softmax(node_softmax, channel_labels))
    grid_shape = crop_nodes.shape
    gaussian_filter = filter_factory(
        (channel_labels.size, *grid_shape), config.sigma, kernel_radius(config), device, torch.float32
    )
    channel_marginals = mean_field(
        log_unary, to_device(log_multiplicity), to_device(np.flatnonzero(crop_nodes)), grid_shape,
        config.weight, config.iterations, gaussian_filter,
    )

    label_marginals = channel_marginals[to_device(channel_of_label)].T.cpu().numpy()  # (N, 11): label id - 1
    written_labels, written_weight = _write_back_rule(label_marginals, node_labels, node_weight, config, unit, w_max)
    new_labels[crop][crop_nodes] = written_labels
    new_weight[crop][crop_nodes] = written_weight
    if marginals_out is not None:
        marginals_out[crop][crop_nodes] = label_marginals
    return CRFResult(new_labels, new_weight, nodes, marginals_out)


def _nodes(labels: np.ndarray, node_mask: np.ndarray, config: CRFConfig, network_softmax: np.ndarray | None) -> np.ndarray:
    """The labelled occupied voxels and, with config.unlabelled_nodes, the unlabelled occupied ones
    whose network probability of empty is below config.unlabelled_max_empty (all of them where no
    softmax is at hand)."""
    labelled = node_mask & (labels != 0)
    if not config.unlabelled_nodes:
        return labelled
    unlabelled = node_mask & (labels == 0)
    if network_softmax is not None and config.unlabelled_max_empty < 1.0:
        unlabelled &= network_softmax[0] < config.unlabelled_max_empty
    return labelled | unlabelled


def _write_back_rule(
    marginals: np.ndarray, labels: np.ndarray, weight: np.ndarray, config: CRFConfig, unit: float, w_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 labels and float32 weights written at the N nodes (module docstring, "Write-back").

    marginals: (N, 11) Q of label id - 1; labels: uint8 (N,) before the CRF (0: unlabelled);
    weight: float32 (N,) before the CRF."""
    order = np.argsort(-marginals, axis=1, kind="stable")
    best = order[:, 0]
    rows = np.arange(marginals.shape[0])
    best_q = marginals[rows, best]
    runner_up_q = marginals[rows, order[:, 1]]
    best_label = (best + 1).astype(np.uint8)
    unlabelled = labels == 0

    if config.write_back == "scale":
        scale = w_max if config.write_back_scale is None else config.write_back_scale
        out_labels = best_label.copy()
        out_weight = np.minimum(best_q * scale, w_max).astype(np.float32)
    else:
        own_q = marginals[rows, np.maximum(labels.astype(np.int64) - 1, 0)]
        relabel = (best_label != labels) & (best_q - own_q >= max(config.relabel_margin, 1e-7))
        out_labels = np.where(relabel, best_label, labels).astype(np.uint8)
        out_weight = np.where(relabel, np.minimum(weight, best_q * unit), weight).astype(np.float32)

    evident = best_q - runner_up_q > max(config.relabel_margin, UNLABELLED_EVIDENCE)
    label_it = unlabelled & evident
    out_labels = np.where(unlabelled, np.where(label_it, best_label, 0), out_labels).astype(np.uint8)
    out_weight = np.where(unlabelled, np.where(label_it, np.minimum(best_q * unit, w_max), weight),
                          out_weight).astype(np.float32)
    return out_labels, out_weight


def _semantic_softmax(softmax: np.ndarray) -> np.ndarray:
    """(12, N) softmax with class 0 = empty -> (11, N) over the semantic labels, renormalised and floored."""
    semantic = np.maximum(softmax[1:].astype(np.float32), 0.0)
    total = semantic.sum(axis=0, keepdims=True)
    semantic = np.where(total > 0, semantic / np.maximum(total, 1e-30), 1.0 / NUM_SEMANTIC)
    return np.maximum(semantic, SOFTMAX_FLOOR).astype(np.float32)


def _channel_log_softmax(node_softmax: np.ndarray, channel_labels: np.ndarray) -> np.ndarray:
    """(C, N) log s per channel; the shared channel (label id 0) takes the mean of its labels' s."""
    rows = []
    present = channel_labels[channel_labels != 0]
    for label in channel_labels:
        if label != 0:
            rows.append(node_softmax[label - 1])
        else:
            absent = np.setdiff1d(np.arange(1, NUM_SEMANTIC + 1), present)
            rows.append(node_softmax[absent - 1].mean(axis=0))
    return np.log(np.stack(rows)).astype(np.float32)


def merge_write_back(
    snapshot_labels: np.ndarray,
    snapshot_weight: np.ndarray,
    current_labels: np.ndarray,
    current_weight: np.ndarray,
    result: CRFResult,
) -> WriteBack:
    """The map after writing `result` (computed from the snapshot) into its current state.

    A node is written only if its current label and weight still equal the snapshot's exactly;
    otherwise fusion or mapping touched it meanwhile and the CRF's value is stale, so it is
    skipped. Voxels that are not nodes keep their current values.
    """
    shape = snapshot_labels.shape
    for name, array in (("snapshot_weight", snapshot_weight), ("current_labels", current_labels),
                        ("current_weight", current_weight), ("result.labels", result.labels)):
        assert array.shape == shape, f"{name} must have shape {shape} (got {array.shape})"
    unchanged = (current_labels == snapshot_labels) & (current_weight == snapshot_weight)
    write = result.nodes & unchanged
    merged_labels = np.where(write, result.labels, current_labels).astype(np.uint8)
    merged_weight = np.where(write, result.weight, current_weight).astype(np.float32)
    written = int(write.sum())
    return WriteBack(merged_labels, merged_weight, written, int(result.nodes.sum()) - written)


def _check_inputs(labels: np.ndarray, label_weight: np.ndarray, node_mask: np.ndarray, w_max: float) -> None:
    assert labels.ndim == 3 and labels.dtype == np.uint8, "labels must be (X, Y, Z) uint8"
    assert label_weight.shape == labels.shape and label_weight.dtype == np.float32, (
        "label_weight must be float32 with the labels' shape"
    )
    assert node_mask.shape == labels.shape and node_mask.dtype == np.bool_, "node_mask must be bool, labels' shape"
    assert int(labels.max(initial=0)) <= NUM_SEMANTIC, f"label ids must be 0..{NUM_SEMANTIC}"
    assert w_max > 0, "w_max must be > 0"


def _bounding_box(mask: np.ndarray) -> tuple[slice, slice, slice]:
    """The smallest box of slices holding every True voxel (mask has at least one)."""
    bounds = []
    for axis in range(3):
        other_axes = tuple(a for a in range(3) if a != axis)
        hits = np.flatnonzero(mask.any(axis=other_axes))
        bounds.append(slice(int(hits[0]), int(hits[-1]) + 1))
    return tuple(bounds)  # type: ignore[return-value]


def _channel_layout(node_labels: np.ndarray, share_absent_labels: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """int64 label of each channel, int64 channel of each label id - 1, float32 log multiplicities.

    node_labels: the label ids the nodes vote for (0: none). The shared channel for the labels
    nobody votes for gets label id 0, which is no node's own label.
    """
    all_labels = np.arange(1, NUM_SEMANTIC + 1, dtype=np.int64)
    present = np.unique(node_labels).astype(np.int64)
    present = present[present != 0]  # unlabelled nodes vote for no label
    if not share_absent_labels or present.size == NUM_SEMANTIC:
        return all_labels, all_labels - 1, np.zeros(NUM_SEMANTIC, np.float32)
    channel_labels = np.append(present, 0)
    channel_of_label = np.where(np.isin(all_labels, present), np.searchsorted(present, all_labels), present.size)
    log_multiplicity = np.zeros(channel_labels.size, np.float32)
    log_multiplicity[-1] = math.log(NUM_SEMANTIC - present.size)
    return channel_labels, channel_of_label.astype(np.int64), log_multiplicity


def _log_unary(
    labels: torch.Tensor, weight: torch.Tensor, channel_labels: torch.Tensor, config: CRFConfig, unit: float
) -> torch.Tensor:
    """(C, N) log m at the nodes: log p for the node's own label, log((1 - p) / 10) for the others,
    log(1 / 11) everywhere for an unlabelled node; p = clamp(W / unit, p_min, unary_max)."""
    confidence = torch.clamp(weight.to(torch.float32) / unit, min=config.p_min, max=config.unary_max)
    own = torch.log(confidence)
    other = torch.log((1.0 - confidence) / (NUM_SEMANTIC - 1))
    is_own = labels.unsqueeze(0) == channel_labels.view(-1, 1)
    log_unary = torch.where(is_own, own.unsqueeze(0), other.unsqueeze(0))
    unlabelled = (labels == 0).unsqueeze(0).expand_as(log_unary)
    return torch.where(unlabelled, torch.full_like(log_unary, -math.log(NUM_SEMANTIC)), log_unary)
