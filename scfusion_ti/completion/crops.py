"""Training samples: random crops of random sub-maps, with the horizontal symmetries of a room.

Crops make CPU training practical (a 32^3 crop costs an eighth of a 64^3 sub-map). Sub-maps stand
on the floor (their bottom is the floor height), so a crop keeps, by default, the full height:
cropping in y too would hide where floor and ceiling are in the unobserved parts, a cue the
network has at run time. The map frame is y up, so flipping x, flipping z and swapping x with z
keep a room a plausible room.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scfusion_ti.completion.shards import SubmapBatch


class CropSampler:
    def __init__(self, data: SubmapBatch, crop: int, seed: int, augment: bool = True,
                 crop_height: int | None = None) -> None:
        """crop: side in x and z; crop_height: in y (None: the sub-map's full height)."""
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
        self.rng = np.random.default_rng(seed)

    def sample(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(inputs float32 (B, 2, cx, cy, cz), target int64 (B, cx, cy, cz))."""
        inputs = np.empty((batch_size, 2) + self.shape, np.float32)
        targets = np.empty((batch_size,) + self.shape, np.int64)
        for slot in range(batch_size):
            inputs[slot], targets[slot] = self._one()
        return inputs, targets

    def _one(self) -> tuple[np.ndarray, np.ndarray]:
        index = int(self.rng.integers(len(self.data)))
        sides = self.data.target.shape[1:]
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
