"""Fusion kernels (DESIGN.md section 5, paper sections 3.2.3-3.2.4): a network prediction into a
box of the map by the state-gated rules or the naive baseline, and the CRF's snapshot and
write-back. Boxes are as in kernels.submap: `size`^3 voxels from an anchor (the prediction's shape
gives the size), voxels outside the extent never read nor written.

Counts go to a small int32 array (slots below), accumulated per row of voxels and added once per
row, so the atomics stay off the per-voxel path.
"""

# No `from __future__ import annotations`: Taichi reads these annotations as types at decoration time.

import taichi as ti

from scfusion_ti.kernels.mapping import ensure_block_active
from scfusion_ti.kernels.submap import (
    block_in_grid, blocks_spanned, box_run, observed_empty, occupied, overlap,
)

# Slots of the counts array.
LABELLED = 0
COMPLETED = 1
DISCARDED = 2
BLOCKS_ALLOCATED = 3
WRITTEN = 4
SKIPPED = 5
NUM_COUNTS = 6


@ti.kernel
def allocate_predicted_blocks(
    m: ti.template(),
    anchor: ti.math.ivec3,
    labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """Activate every unallocated block of the extent in which the box predicts some voxel occupied
    (label != 0): space the camera never reached, which fusion is about to fill. One task per block."""
    size = labels.shape[0]
    span = blocks_spanned(m, size)
    for bi, bj, bk in ti.ndrange(span, span, span):
        b = anchor // m.block_size + ti.Vector([bi, bj, bk])
        if block_in_grid(m, b):
            if not ti.is_active(m.blocks, b):
                low, high = overlap(m, anchor, size, b)
                predicted = 0
                # Nested ranges, not one ndrange: ndrange's flattened index costs a division per voxel.
                for i in range(low[0] - anchor[0], high[0] - anchor[0]):
                    for j in range(low[1] - anchor[1], high[1] - anchor[1]):
                        for k in range(low[2] - anchor[2], high[2] - anchor[2]):
                            if labels[i, j, k] != 0:
                                predicted = 1
                if predicted == 1:
                    ensure_block_active(m, b)
                    ti.atomic_add(counts[BLOCKS_ALLOCATED], 1)


@ti.func
def fuse_label(m: ti.template(), g: ti.math.ivec3, predicted: ti.u8, confidence: ti.f32, label_weight_max: ti.f32):
    """Label confidence fusion: same label W += c; different and W >= c: W -= c, label kept (ties
    keep); different and W < c: label = predicted, W = c - W; then W clamped to label_weight_max."""
    weight = m.label_weight[g]
    if m.label[g] == predicted:
        weight += confidence
    elif weight >= confidence:
        weight -= confidence
    else:
        m.label[g] = predicted
        weight = confidence - weight
    m.label_weight[g] = ti.min(weight, label_weight_max)


@ti.kernel
def fuse_gated(
    m: ti.template(),
    anchor: ti.math.ivec3,
    labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    confidence: ti.types.ndarray(dtype=ti.f32, ndim=3),
    stamp: ti.i32,
    completion_log_odds: ti.f32,
    completion_weight: ti.i32,
    label_weight_max: ti.f32,
    log_odds_min: ti.f32,
    log_odds_max: ti.f32,
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """The state-gated rules at every allocated voxel of the box (allocate_predicted_blocks first):
    the completion stamp is set to `stamp`; a voxel predicted empty (label 0), or empty in the map
    (w > 0, L <= 0), is otherwise left alone (the latter counted as discarded); an unknown (w == 0)
    or occupied (w > 0, L > 0) voxel gets the label fused; an unknown one also gets
    L += completion_log_odds (clamped to the sensor model's [log_odds_min, log_odds_max], as depth
    updates are) and w = completion_weight (occupied, still not observed by depth)."""
    size = labels.shape[0]
    for i, j in ti.ndrange(size, size):
        labelled = 0
        completed = 0
        discarded = 0
        k = 0
        while k < size:
            start, run, allocated = box_run(m, anchor, i, j, k, size)
            if allocated:
                for r in range(run):
                    g = start + ti.Vector([0, 0, r])
                    m.completion_stamp[g] = stamp
                    predicted = labels[i, j, k + r]
                    if predicted != 0:
                        if observed_empty(m, g):
                            discarded += 1
                        else:
                            if m.depth_weight[g] == 0:
                                updated = m.log_odds[g] + completion_log_odds
                                m.log_odds[g] = ti.math.clamp(updated, log_odds_min, log_odds_max)
                                m.depth_weight[g] = ti.cast(completion_weight, ti.u8)
                                completed += 1
                            fuse_label(m, g, predicted, confidence[i, j, k + r], label_weight_max)
                            labelled += 1
            k += run
        ti.atomic_add(counts[LABELLED], labelled)
        ti.atomic_add(counts[COMPLETED], completed)
        ti.atomic_add(counts[DISCARDED], discarded)


@ti.kernel
def fuse_naive(
    m: ti.template(),
    anchor: ti.math.ivec3,
    labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    stamp: ti.i32,
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """The naive baseline: naive_label = the prediction (0 included) at every allocated voxel of the
    box, and the completion stamp set; label, weights and occupancy untouched."""
    size = labels.shape[0]
    for i, j in ti.ndrange(size, size):
        labelled = 0
        k = 0
        while k < size:
            start, run, allocated = box_run(m, anchor, i, j, k, size)
            if allocated:
                for r in range(run):
                    g = start + ti.Vector([0, 0, r])
                    predicted = labels[i, j, k + r]
                    m.naive_label[g] = predicted
                    m.completion_stamp[g] = stamp
                    if predicted != 0:
                        labelled += 1
            k += run
        ti.atomic_add(counts[LABELLED], labelled)


# --- the CRF's snapshot and write-back -------------------------------------------------------------


@ti.kernel
def read_label_snapshot(
    m: ti.template(),
    anchor: ti.math.ivec3,
    labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    label_weight: ti.types.ndarray(dtype=ti.f32, ndim=3),
    nodes: ti.types.ndarray(dtype=ti.u8, ndim=3),
):
    """The box's labels and label weights (0 where unallocated) and its occupied voxels (w > 0,
    L > 0), labelled or not: the CRF's candidate nodes (crf.regularize picks its nodes among them)."""
    size = labels.shape[0]
    for i, j in ti.ndrange(size, size):
        k = 0
        while k < size:
            start, run, allocated = box_run(m, anchor, i, j, k, size)
            for r in range(run):
                label = ti.u8(0)
                weight = 0.0
                node = ti.u8(0)
                if allocated:
                    g = start + ti.Vector([0, 0, r])
                    label = m.label[g]
                    weight = m.label_weight[g]
                    if occupied(m, g):
                        node = ti.u8(1)
                labels[i, j, k + r] = label
                label_weight[i, j, k + r] = weight
                nodes[i, j, k + r] = node
            k += run


@ti.kernel
def write_back_labels(
    m: ti.template(),
    anchor: ti.math.ivec3,
    snapshot_labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    snapshot_weight: ti.types.ndarray(dtype=ti.f32, ndim=3),
    new_labels: ti.types.ndarray(dtype=ti.u8, ndim=3),
    new_weight: ti.types.ndarray(dtype=ti.f32, ndim=3),
    nodes: ti.types.ndarray(dtype=ti.u8, ndim=3),
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """At each node, the new label and weight if the map's label and weight still equal the
    snapshot's exactly (counted written), else nothing (counted skipped): fusion or mapping changed
    the voxel after the snapshot. A node whose block is gone is skipped too."""
    size = nodes.shape[0]
    for i, j in ti.ndrange(size, size):
        written = 0
        skipped = 0
        k = 0
        while k < size:
            start, run, allocated = box_run(m, anchor, i, j, k, size)
            for r in range(run):
                if nodes[i, j, k + r] != 0:
                    g = start + ti.Vector([0, 0, r])
                    unchanged = False
                    if allocated:
                        if m.label[g] == snapshot_labels[i, j, k + r]:
                            unchanged = m.label_weight[g] == snapshot_weight[i, j, k + r]
                    if unchanged:
                        m.label[g] = new_labels[i, j, k + r]
                        m.label_weight[g] = new_weight[i, j, k + r]
                        written += 1
                    else:
                        skipped += 1
            k += run
        ti.atomic_add(counts[WRITTEN], written)
        ti.atomic_add(counts[SKIPPED], skipped)
