"""Training samples: random crops of random sub-maps, with the horizontal symmetries of a room.

Crops make CPU training practical (a 32^3 crop costs an eighth of a 64^3 sub-map). Sub-maps stand
on the floor (their bottom is the floor height), so a crop keeps, by default, the full height:
cropping in y too would hide where floor and ceiling are in the unobserved parts, a cue the
network has at run time. The map frame is y up, so flipping x, flipping z and swapping x with z
keep a room a plausible room.

Rare classes (window, chair, table, tv, objects: each under 0.2 % of the training voxels) are
learned only if crops show them often enough. With `balance` b, a crop is, with probability b,
centred on a rare-class voxel: a rare class uniformly among those present, a sub-map uniformly
among those holding at least MIN_RARE_VOXELS of it, a voxel of that class uniformly, and a window
that contains it at a uniform offset. The other crops are uniform as before.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scfusion_ti.completion.shards import SubmapBatch
from scfusion_ti.labels import CHAIR, NUM_CLASSES, OBJECTS, TABLE, TV, WINDOW

RARE_CLASSES: tuple[int, ...] = (WINDOW, CHAIR, TABLE, TV, OBJECTS)
MIN_RARE_VOXELS = 8  # a sub-map counts as holding a class from this many voxels on


class CropSampler:
    def __init__(self, data: SubmapBatch, crop: int, seed: int, augment: bool = True,
                 crop_height: int | None = None, balance: float = 0.0) -> None:
        """crop: side in x and z; crop_height: in y (None: the sub-map's full height); balance: the
        share of crops centred on a rare-class voxel (0: all uniform)."""
        if not 0.0 <= balance <= 1.0:
            raise ValueError(f"balance must be in [0, 1] (got {balance})")
        if len(data) == 0:
            raise ValueError("no sub-maps to sample from")
        side_x, side_y, side_z = data.target.shape[1:]
        if side_x != side_z:
            raise ValueError(f"sub-maps must be square in x and z (got {side_x} x {side_z})")
        height = side_y if crop_height is None else crop_height
        for name, size, side in (("crop", crop, side_x), ("crop height", height, side_y)):
            if size <= 0 or size % 2 or size > side:
                raise ValueError(f"{name} must be even and at most the sub-map side {side} (got {size})")
        self.data = data
        self.shape = (crop, height, crop)
        self.augment = augment
        self.balance = float(balance)
        self.rng = np.random.default_rng(seed)
        self.holders = _rare_class_holders(data.target) if balance > 0 else {}

    def sample(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(inputs float32 (B, 2, cx, cy, cz), target int64 (B, cx, cy, cz))."""
        inputs = np.empty((batch_size, 2) + self.shape, np.float32)
        targets = np.empty((batch_size,) + self.shape, np.int64)
        for slot in range(batch_size):
            inputs[slot], targets[slot] = self._one()
        return inputs, targets

    def _one(self) -> tuple[np.ndarray, np.ndarray]:
        sides = self.data.target.shape[1:]
        if self.holders and self.rng.random() < self.balance:
            index, start = self._rare_window(sides)
        else:
            index = int(self.rng.integers(len(self.data)))
            start = [int(self.rng.integers(side - size + 1)) for side, size in zip(sides, self.shape)]
        window = (index,) + tuple(slice(s, s + size) for s, size in zip(start, self.shape))
        volumes = np.stack((
            self.data.occupancy[window].astype(np.float32),
            self.data.unknown[window].astype(np.float32),
            self.data.target[window].astype(np.float32),
        ))
        if self.augment:
            volumes = self._symmetry(volumes)
        return volumes[:2], volumes[2].astype(np.int64)

    def _rare_window(self, sides: tuple[int, ...]) -> tuple[int, list[int]]:
        classes = sorted(self.holders)
        label = classes[int(self.rng.integers(len(classes)))]
        holders = self.holders[label]
        index = int(holders[int(self.rng.integers(len(holders)))])
        voxels = np.flatnonzero(self.data.target[index] == label)
        voxel = np.unravel_index(int(voxels[int(self.rng.integers(len(voxels)))]), sides)
        # Starts whose window holds the voxel: voxel - size + 1 .. voxel, within the sub-map.
        start = []
        for v, side, size in zip(voxel, sides, self.shape):
            low, high = max(0, int(v) - size + 1), min(int(v), side - size)
            start.append(int(self.rng.integers(low, high + 1)))
        return index, start

    def _symmetry(self, volumes: np.ndarray) -> np.ndarray:
        # volumes: (3, x, y, z); the up axis y is never touched.
        flip_x, flip_z, swap = self.rng.integers(2, size=3)
        if flip_x:
            volumes = volumes[:, ::-1]
        if flip_z:
            volumes = volumes[:, :, :, ::-1]
        if swap:
            volumes = volumes.transpose(0, 3, 2, 1)
        return np.ascontiguousarray(volumes)

    def state(self) -> dict[str, Any]:
        return self.rng.bit_generator.state

    def restore(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state


def _rare_class_holders(target: np.ndarray) -> dict[int, np.ndarray]:
    """Per rare class present: the indices of the sub-maps holding >= MIN_RARE_VOXELS of it."""
    counts = np.stack([np.bincount(t.ravel(), minlength=NUM_CLASSES) for t in target])
    holders = {label: np.flatnonzero(counts[:, label] >= MIN_RARE_VOXELS) for label in RARE_CLASSES}
    return {label: index for label, index in holders.items() if len(index)}
