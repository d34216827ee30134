"""Pose error of an estimated trajectory against a reference one, numpy only (layer 0).

`absolute_trajectory_error`: the estimated trajectory is first aligned by its first frame (every
estimated pose left-multiplied by reference_0 @ inverse(estimated_0), so both start at the same
pose); then the root mean square, mean and largest distance between the aligned and the reference
camera positions, and the mean and largest rotation angle between them, over the frames both have.
(No least-squares alignment of the whole trajectory: odometry starts where the recording starts, so
this is the error a map made from it sees.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from scfusion_ti.geometry import rotation_angle_deg


@dataclass(frozen=True)
class TrajectoryError:
    frames: int
    rmse_m: float
    mean_m: float
    max_m: float
    final_m: float
    mean_deg: float
    max_deg: float
    path_m: float  # the reference trajectory's length

    def as_dict(self) -> dict[str, float | int]:
        return {"frames": self.frames, "ate_rmse_m": self.rmse_m, "ate_mean_m": self.mean_m,
                "ate_max_m": self.max_m, "final_m": self.final_m, "rotation_mean_deg": self.mean_deg,
                "rotation_max_deg": self.max_deg, "path_m": self.path_m}


def absolute_trajectory_error(estimated: Mapping[int, np.ndarray],
                              reference: Mapping[int, np.ndarray]) -> TrajectoryError:
    """ATE of `estimated` (frame index -> 4x4 camera-to-world) against `reference`, over the frames
    both have, aligned at the first of them. ValueError if they share no frame."""
    common = sorted(set(estimated) & set(reference))
    if not common:
        raise ValueError("the estimated and reference trajectories share no frame")
    first = common[0]
    align = np.asarray(reference[first], np.float64) @ np.linalg.inv(np.asarray(estimated[first], np.float64))
    distances, angles = [], []
    for index in common:
        aligned = align @ np.asarray(estimated[index], np.float64)
        truth = np.asarray(reference[index], np.float64)
        distances.append(float(np.linalg.norm(aligned[:3, 3] - truth[:3, 3])))
        angles.append(rotation_angle_deg(aligned[:3, :3].T @ truth[:3, :3]))
    positions = np.array([np.asarray(reference[index], np.float64)[:3, 3] for index in common])
    path = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()) if len(common) > 1 else 0.0
    values = np.array(distances)
    return TrajectoryError(
        frames=len(common), rmse_m=float(np.sqrt(np.mean(values**2))), mean_m=float(values.mean()),
        max_m=float(values.max()), final_m=distances[-1], mean_deg=float(np.mean(angles)),
        max_deg=float(np.max(angles)), path_m=path,
    )
