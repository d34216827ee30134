"""Frames and transforms (DESIGN.md section 2).

Camera: OpenCV pinhole (x right, y down, z forward). Pose: 4x4 camera-to-world.
Map frame: gravity aligned, y up; ``world_to_map`` is a pure rotation taking the world's up axis to +y.
"""

from __future__ import annotations

import math

import numpy as np

UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
UP_CHOICES = UP_AXES + ("auto",)

# Rotations taking each signed world axis to +y (proper rotations, det = +1).
_TO_Y_UP = {
    "y": np.eye(3),
    "-y": np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64),
    "z": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64),  # (x, y, z) -> (x, z, -y)
    "-z": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64),
    "x": np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=np.float64),
    "-x": np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=np.float64),
}


def world_to_map_for_up(up: str) -> np.ndarray:
    """The 4x4 rotation taking world axis ``up`` (one of UP_AXES) to map +y."""
    if up not in _TO_Y_UP:
        raise ValueError(f"unknown up axis '{up}' (expected one of {', '.join(UP_AXES)})")
    transform = np.eye(4)
    transform[:3, :3] = _TO_Y_UP[up]
    return transform


def snap_to_axis(direction: np.ndarray) -> str:
    """The signed world axis nearest to a direction vector, e.g. (0.1, -0.9, 0.2) -> '-y'."""
    direction = np.asarray(direction, dtype=np.float64)
    axis = int(np.argmax(np.abs(direction)))
    sign = "-" if direction[axis] < 0 else ""
    return f"{sign}{'xyz'[axis]}"


def auto_up_axis(first_pose: np.ndarray) -> str:
    """Minus the first camera's y axis (OpenCV y points down), snapped to the nearest world axis."""
    return snap_to_axis(-np.asarray(first_pose)[:3, 1])


def is_rigid(pose: np.ndarray, tolerance: float = 1e-3) -> bool:
    """A finite 4x4 with an orthonormal, right-handed rotation and a last row of (0, 0, 0, 1)
    (within `tolerance`, as np.allclose with its rtol of 1e-5)."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4):
        return False
    # In plain Python floats: this runs for every frame, and sixteen numbers through numpy's calls
    # took about 0.2 ms on the 2-core VM, this about a tenth of it.
    rows = pose.tolist()
    if not all(math.isfinite(value) for row in rows for value in row):
        return False
    rotation = [row[:3] for row in rows[:3]]
    if max(abs(value) for row in rotation for value in row) > 1.0 + tolerance:  # no overflow below
        return False
    for i in range(3):
        for j in range(3):
            dot = sum(rotation[k][i] * rotation[k][j] for k in range(3))  # (R^T R)[i][j]
            identity = 1.0 if i == j else 0.0
            if not abs(dot - identity) <= tolerance + _RTOL * identity:
                return False
    if abs(_det3(rotation) - 1.0) > tolerance:
        return False
    return all(abs(value - wanted) <= tolerance + _RTOL * wanted for value, wanted in zip(rows[3], (0.0, 0.0, 0.0, 1.0)))


_RTOL = 1e-5  # np.allclose's


def _det3(m: list[list[float]]) -> float:
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def pose_problem(pose: np.ndarray) -> str | None:
    """Why a pose cannot be used, or None if it can."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4):
        return f"pose has shape {pose.shape}, expected (4, 4)"
    values = pose.ravel().tolist()
    if any(math.isinf(value) for value in values):
        return "pose is infinite (invalid tracking)"
    if any(math.isnan(value) for value in values):
        return "pose contains NaN"
    if not is_rigid(pose):
        return "pose is not a rigid transform"
    return None


# --- small matrices without BLAS ---------------------------------------------------------------
# numpy sends `@` of float64 matrices and np.linalg.inv to OpenBLAS, whose worker threads, once woken,
# spin (sched_yield) for a while before they sleep: one inverse per frame kept a core of the 2-core VM
# busy all run long (docs/RESULTS.md, "A core lost to OpenBLAS"). The per-frame path uses these.


def compose(*matrices: np.ndarray) -> np.ndarray:
    """The product of small matrices (or a last vector), left to right, as float64, without BLAS."""
    product = np.asarray(matrices[0], np.float64)
    for matrix in matrices[1:]:
        matrix = np.asarray(matrix, np.float64)
        product = np.einsum("ij,j->i" if matrix.ndim == 1 else "ij,jk->ik", product, matrix)
    return product


def inverse3(matrix: np.ndarray) -> np.ndarray:
    """The inverse of an invertible 3x3 matrix (the adjugate over the determinant), without LAPACK."""
    m = np.asarray(matrix, np.float64)
    adjugate = np.array([
        [m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1], m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2], m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]],
        [m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2], m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0], m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]],
        [m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0], m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1], m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]],
    ])
    return adjugate / (m[0, 0] * adjugate[0, 0] + m[0, 1] * adjugate[1, 0] + m[0, 2] * adjugate[2, 0])


def affine_inverse(transform: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 affine transform [A t; 0 1] (a pose, a map frame): [A^-1, -A^-1 t]."""
    transform = np.asarray(transform, np.float64)
    inverse = np.eye(4)
    inverse[:3, :3] = inverse3(transform[:3, :3])
    inverse[:3, 3] = -compose(inverse[:3, :3], transform[:3, 3])
    return inverse


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """4x4 pose of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`, with
    the frame's `up` pointing up in the image (the pose is in the frame of eye, target and up)."""
    forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    transform = np.asarray(transform, np.float64)
    return np.einsum("ij,kj->ki", transform[:3, :3], points) + transform[:3, 3]  # no BLAS (compose)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def intrinsics_problem(intrinsics: np.ndarray) -> str | None:
    """Why a 3x3 intrinsics matrix cannot be used, or None if it can."""
    intrinsics = np.asarray(intrinsics)
    if intrinsics.shape != (3, 3):
        return f"intrinsics have shape {intrinsics.shape}, expected (3, 3)"
    if not np.all(np.isfinite(intrinsics)):
        return "intrinsics are not finite"
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
        return "focal lengths must be positive"
    return None


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a 3x3 rotation, degrees (atan2: accurate for small angles, unlike arccos)."""
    sine = 0.5 * math.sqrt(float((rotation[2, 1] - rotation[1, 2]) ** 2 + (rotation[0, 2] - rotation[2, 0]) ** 2
                                 + (rotation[1, 0] - rotation[0, 1]) ** 2))
    cosine = 0.5 * (float(np.trace(rotation)) - 1.0)
    return math.degrees(math.atan2(sine, cosine))


def camera_rays(intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1 through pixel centres (u + 0, v + 0)."""
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def backproject(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a depth image (zeros where depth is 0)."""
    height, width = depth.shape
    return camera_rays(intrinsics, width, height) * depth[..., None]
