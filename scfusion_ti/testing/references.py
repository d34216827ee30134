"""The back-end's map operations redone in numpy on dense copies of the map's export: extraction,
gated and naive fusion, the CRF's snapshot, the floor estimate's surface count and staleness. The
back-end benchmark times them as the references of the Taichi kernels and checks that both agree.
Importing this module imports Taichi (through the map)."""

from __future__ import annotations

import math

import numpy as np

from scfusion_ti.config import FusionConfig
from scfusion_ti.mapping import OccupancyMap
from scfusion_ti.mapping.block_data import UNALLOCATED_VALUES
from scfusion_ti.testing.dense_map import allocated_blocks, box_slices, voxel_mask


class DenseRegion:
    """Dense numpy copies of every map field over the boxes of size^3 voxels (submap.size) at some
    anchors (from the map's export, so with its dtypes; unallocated voxels as UNALLOCATED_VALUES,
    plus a voxel mask of the allocated blocks), and the back-end operations on them in numpy."""

    def __init__(self, occupancy_map: OccupancyMap, anchors: np.ndarray, size: int) -> None:
        anchors = np.asarray(anchors, np.int64).reshape(-1, 3)
        self.size = int(size)
        self.low = anchors.min(axis=0)
        shape = tuple(int(n) for n in anchors.max(axis=0) + self.size - self.low)
        exported = occupancy_map.export()
        crop_low = np.round((exported["origin"] - occupancy_map.origin) / occupancy_map.voxel_size).astype(np.int64)
        in_region, in_crop = box_slices(crop_low - self.low, exported["state"].shape, shape)
        self.fields: dict[str, np.ndarray] = {}
        for name, fill in UNALLOCATED_VALUES.items():
            array = np.full(shape, fill, exported[name].dtype)
            array[in_region] = exported[name][in_crop]
            self.fields[name] = array
        in_region, in_extent = box_slices(-self.low, occupancy_map.shape, shape)
        self.allocated = np.zeros(shape, bool)
        self.allocated[in_region] = voxel_mask(allocated_blocks(occupancy_map), occupancy_map.block_size)[in_extent]

    def box(self, anchor: np.ndarray) -> tuple[tuple[slice, ...], dict[str, np.ndarray]]:
        """(slices of the box, field views of it)."""
        slices = tuple(slice(int(a - low), int(a - low) + self.size) for a, low in zip(anchor, self.low))
        return slices, {name: array[slices] for name, array in self.fields.items()}

    def extraction(self, anchor: np.ndarray, observed_weight: float) -> np.ndarray:
        """The network's two channels of the box: occupancy 2p - 1 where observed, and the unknown mask."""
        _, box = self.box(anchor)
        observed = box["depth_weight"] >= observed_weight
        out = np.empty((2,) + observed.shape, np.float32)
        # 2p - 1 with p = 1 / (1 + 2^-L) is tanh(L ln 2 / 2).
        out[0] = np.where(observed, np.clip(np.tanh(box["log_odds"] * (math.log(2) / 2)), -1, 1), 0)
        out[1] = ~observed
        return out

    def fuse_gated(self, anchor: np.ndarray, labels: np.ndarray, confidence: np.ndarray, frame: int,
                   settings: FusionConfig) -> int:
        """The state-gated rules in place on the allocated voxels (blocks already allocated); settings:
        the fusion section."""
        slices, box = self.box(anchor)
        allocated = self.allocated[slices]
        box["completion_stamp"][allocated] = frame
        w, log_odds, label, weight = box["depth_weight"], box["log_odds"], box["label"], box["label_weight"]
        fuse = allocated & (labels != 0) & ~((w > 0) & (log_odds <= 0))
        unknown = fuse & (w == 0)
        same = fuse & (label == labels)
        switch = fuse & ~same & (weight < confidence)
        keep = fuse & ~same & ~switch
        p = settings.completion_probability
        log_odds[unknown] += np.float32(math.log2(p / (1 - p)))
        w[unknown] = settings.completion_weight
        weight[same] += confidence[same]
        weight[keep] -= confidence[keep]
        weight[switch] = confidence[switch] - weight[switch]
        label[switch] = labels[switch]
        np.minimum(weight, np.float32(settings.label_weight_max), out=weight, where=fuse)
        return int(fuse.sum())

    def fuse_naive(self, anchor: np.ndarray, labels: np.ndarray, frame: int) -> int:
        """Naive fusion in place: the prediction replaces naive_label on the allocated voxels."""
        slices, box = self.box(anchor)
        allocated = self.allocated[slices]
        box["naive_label"][allocated] = labels[allocated]
        box["completion_stamp"][allocated] = frame
        return int((allocated & (labels != 0)).sum())

    def crf_snapshot(self, anchor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(labels, label weights, node mask) of the box: the CRF's nodes are the observed occupied voxels."""
        slices, box = self.box(anchor)
        nodes = self.allocated[slices] & (box["depth_weight"] > 0) & (box["log_odds"] > 0)  # labelled or not
        return box["label"].copy(), box["label_weight"].copy(), nodes

    def upward_surfaces(self, observed_weight: float) -> np.ndarray:
        """Per map-y layer of the region: observed occupied voxels with observed free space above."""
        w, log_odds = self.fields["depth_weight"], self.fields["log_odds"]
        surface = (w[:, :-1] >= observed_weight) & (log_odds[:, :-1] > 0) & (w[:, 1:] > 0) & (log_odds[:, 1:] <= 0)
        return surface.sum(axis=(0, 2))

    def staleness(self, anchors: np.ndarray, frame_count: int, tau_t: int) -> np.ndarray:
        """(N, 2) allocated and stale voxel counts per box."""
        counts = []
        for anchor in anchors:
            slices, box = self.box(anchor)
            allocated = self.allocated[slices]
            stamp = box["completion_stamp"]
            stale = allocated & ((stamp == -1) | (frame_count - stamp > tau_t))
            counts.append((int(allocated.sum()), int(stale.sum())))
        return np.array(counts, np.int64).reshape(-1, 2)
