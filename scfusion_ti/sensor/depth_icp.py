"""`--odometry depth-icp`: the camera's motion from its depth images alone, by projective
point-to-plane ICP against a keyframe (KinectFusion's tracker, Newcombe et al. 2011, with a keyframe
instead of a model raycast: the sensor layer never sees the map). numpy and OpenCV only.

Each frame's depth is smoothed (a bilateral filter: edges kept, Kinect noise on planes reduced) and
back-projected on a coarse and a finer pixel grid (`STRIDES`). Against the keyframe's vertex and
normal maps on the same grids, Gauss-Newton steps minimise the distance of the frame's points to the
keyframe's tangent planes; a point is associated with the keyframe pixel it projects into
(projective association, no nearest-neighbour search) and weighted by a Cauchy kernel. The first
guess is the previous motion repeated (constant velocity), and a weak prior holds the pose to it
along directions the view leaves unconstrained (`align`). The keyframe is renewed when the camera
has moved `KEYFRAME_DISTANCE` or turned `KEYFRAME_ANGLE_DEG` from it: short enough for a large
overlap, long enough that per-frame noise does not add up frame after frame.

Why not only KISS-ICP: its point-to-point registration to a sparse local map leaves a depth camera's
sideways slide along planar walls weakly constrained (docs/RESULTS.md, "Poses from depth"); the
dense image grid's planes pin it down.

It runs in the reading thread beside the front-end: products go through einsum and the geometry
module's closed forms, not BLAS, whose worker threads would otherwise spin on the front-end's core
(docs/DESIGN.md: no BLAS per frame; tests/test_no_blas_spin.py).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from scfusion_ti.config import OdometryConfig
from scfusion_ti.geometry import affine_inverse, compose, intrinsics_problem, rotation_angle_deg

STRIDES = (8, 4)  # pixel grids, coarse to fine: 80 x 60 and 160 x 120 points at 640 x 480
ITERATIONS = (6, 4)  # Gauss-Newton steps on each grid (chosen on validation rooms: docs/RESULTS.md)
MAX_PLANE_DISTANCE = 0.1  # m: a point farther than this from its keyframe plane is not associated
CAUCHY_SCALE = 0.01  # m: residuals beyond about this count less and less
NORMAL_JUMP = 0.05  # m per pixel of the grid: a larger step between neighbours is a depth edge, no normal
NORMAL_OFFSET = 2  # grid cells each way of a normal's differences: a wider base averages the depth noise
KEYFRAME_DISTANCE = 0.1  # m
KEYFRAME_ANGLE_DEG = 10.0
MOTION_PRIOR = 1e-3  # per correspondence, on the deviation from the guess (radians and metres): see align
MIN_CORRESPONDENCES = 50  # fewer: this grid level stops (the pose so far is kept)
CONVERGED_STEP = 1e-6  # the update's norm (radians and metres) below which a level stops
BILATERAL = (9, 0.03, 8.0)  # diameter (pixels), sigma of depth (m), sigma of space (pixels)
# A frame with fewer valid depth pixels (or unusable intrinsics) is not registered, by either method
# (KISS-ICP's keeps the previous pose, ours the constant-velocity guess).
MIN_POINTS = 100


def usable_depth(depth: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """float32 depth in metres with every value outside [min_depth, max_depth] (NaN, inf, holes) 0."""
    depth = np.asarray(depth, np.float32)
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depth) & (depth > 0) & (depth >= min_depth) & (depth <= max_depth)
    return np.where(usable, depth, np.float32(0.0))


def vertex_map(depth: np.ndarray, intrinsics: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) points in the camera's OpenCV axes of every `stride`-th pixel, and where depth is valid."""
    sampled = depth[::stride, ::stride].astype(np.float64)
    rows, columns = np.mgrid[0 : sampled.shape[0], 0 : sampled.shape[1]].astype(np.float64) * stride
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    points = np.stack([(columns - cx) / fx * sampled, (rows - cy) / fy * sampled, sampled], axis=-1)
    return points, sampled > 0


def normal_map(points: np.ndarray, valid: np.ndarray, jump: float, offset: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (facing the camera) from central differences of the vertex map over `offset` grid
    cells each way, and where they exist: the pixel and its four neighbours at that offset valid, no
    difference longer than `jump` x offset (a depth edge). The outermost `offset` rows and columns have
    none."""
    o = offset
    normals = np.zeros_like(points)
    usable = np.zeros(valid.shape, bool)
    across = points[o:-o, 2 * o :] - points[o:-o, : -2 * o]
    down = points[2 * o :, o:-o] - points[: -2 * o, o:-o]
    cross = np.cross(across, down)
    length = np.linalg.norm(cross, axis=-1)
    inner = (valid[o:-o, o:-o] & valid[o:-o, 2 * o :] & valid[o:-o, : -2 * o] & valid[2 * o :, o:-o]
             & valid[: -2 * o, o:-o] & (length > 0) & (np.linalg.norm(across, axis=-1) < jump * o)
             & (np.linalg.norm(down, axis=-1) < jump * o))
    normals[o:-o, o:-o] = cross / np.maximum(length, 1e-12)[..., None]
    away = np.einsum("ijk,ijk->ij", normals, points) > 0
    normals[away] *= -1.0
    usable[o:-o, o:-o] = inner
    return normals, usable


def se3_exp(update: np.ndarray) -> np.ndarray:
    """The 4x4 transform of a small motion (rotation vector, translation), rotation by Rodrigues."""
    rotation, _ = cv2.Rodrigues(np.asarray(update[:3], np.float64).reshape(3, 1))
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = update[3:]
    return transform


def solve_symmetric(matrix: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """x with matrix x = vector, for a small symmetric positive-definite matrix, through its
    eigen-decomposition: np.linalg.solve's LAPACK call wakes OpenBLAS's threads, eigh's does not."""
    values, vectors = np.linalg.eigh(matrix)
    if values[0] <= 0.0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return compose(vectors, compose(vectors.T, vector) / values)


Grids = dict[int, tuple[np.ndarray, np.ndarray]]  # stride -> vertex_map's (points, valid)


def vertex_maps(depth: np.ndarray, intrinsics: np.ndarray) -> Grids:
    """The frame's vertex maps on each grid of STRIDES: computed once per frame, for its alignment
    and, when it becomes the keyframe, for its normals."""
    return {stride: vertex_map(depth, intrinsics, stride) for stride in STRIDES}


class _Keyframe:
    """A keyframe's vertex and normal maps on each grid of STRIDES, flat (row after row), with
    each grid's (height, width)."""

    def __init__(self, grids: Grids) -> None:
        self.levels = {}
        for stride, (points, valid) in grids.items():
            normals, usable = normal_map(points, valid, NORMAL_JUMP * stride, NORMAL_OFFSET)
            self.levels[stride] = (points.reshape(-1, 3), normals.reshape(-1, 3), usable.reshape(-1), usable.shape)


def _associate(keyframe: _Keyframe, stride: int, moved: np.ndarray, intrinsics: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's points (in the keyframe camera's axes) that project into a keyframe pixel with a
    normal and lie within MAX_PLANE_DISTANCE of its plane: (points, the planes' normals, distances)."""
    key_points, key_normals, key_usable, (height, width) = keyframe.levels[stride]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    z = moved[:, 2]
    ahead = z > 1e-6
    inverse_z = 1.0 / np.where(ahead, z, 1.0)
    column = np.rint((fx * moved[:, 0] * inverse_z + cx) / stride).astype(np.int64)
    row = np.rint((fy * moved[:, 1] * inverse_z + cy) / stride).astype(np.int64)
    pixel = row * width + column
    associated = ahead & (column >= 0) & (column < width) & (row >= 0) & (row < height)
    associated[associated] = key_usable[pixel[associated]]
    chosen = np.flatnonzero(associated)
    moved, pixel = moved[chosen], pixel[chosen]
    normals = key_normals[pixel]
    residual = np.einsum("ij,ij->i", normals, moved - key_points[pixel])
    close = np.flatnonzero(np.abs(residual) < MAX_PLANE_DISTANCE)
    return moved[close], normals[close], residual[close]


def align(keyframe: _Keyframe, grids: Grids, intrinsics: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """The frame's camera-to-keyframe-camera transform, refined from `guess`.

    The motion prior: each step minimises the plane distances plus MOTION_PRIOR x (correspondences)
    x |deviation from the guess|^2 (the deviation summed over the steps, to first order). Where the
    view pins the motion down the prior is negligible; where it does not (a wall and the floor: no
    constraint along their line), the pose stays with the constant-velocity guess there instead of
    sliding wherever noise pushes it."""
    transform = guess.copy()
    deviation = np.zeros(6)
    for stride, iterations in zip(STRIDES, ITERATIONS):
        points, valid = grids[stride]
        points = points[valid]
        for _ in range(iterations):
            moved = np.einsum("ij,nj->ni", transform[:3, :3], points) + transform[:3, 3]
            moved, normals, residual = _associate(keyframe, stride, moved, intrinsics)
            if len(residual) < MIN_CORRESPONDENCES:
                break
            jacobian = np.concatenate([np.cross(moved, normals), normals], axis=1)
            weighted = jacobian * (1.0 / (1.0 + (residual / CAUCHY_SCALE) ** 2))[:, None]
            prior = MOTION_PRIOR * len(residual)
            hessian = np.einsum("ni,nj->ij", weighted, jacobian) + prior * np.eye(6)
            try:
                update = -solve_symmetric(hessian, np.einsum("ni,n->i", weighted, residual) + prior * deviation)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(update)):  # whatever the input, the pose stays finite: keep it so far
                break
            deviation += update
            transform = compose(se3_exp(update), transform)
            if np.linalg.norm(update) < CONVERGED_STEP:
                break
    return transform


class DepthIcpOdometry:
    """One pass over a sequence: `register(depth, intrinsics)` returns the frame's camera-to-first-
    camera pose (the identity for the first frame registered); the same interface as KissIcpOdometry."""

    def __init__(self, settings: OdometryConfig) -> None:
        self.settings = settings
        self.registered = 0
        self.seconds = 0.0  # spent registering
        self.coasted = 0  # frames with too few valid depth pixels or unusable intrinsics: the guess kept
        self._keyframe: _Keyframe | None = None
        self._keyframe_pose = np.eye(4)
        self._pose = np.eye(4)
        self._motion = np.eye(4)  # the last frame-to-frame motion, the next guess

    def register(self, depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        settings = self.settings
        intrinsics = np.asarray(intrinsics, np.float64)
        depth = usable_depth(depth, settings.min_depth, settings.max_depth)
        if intrinsics_problem(intrinsics) is not None or np.count_nonzero(depth) < MIN_POINTS:
            self.coasted += 1
            self._pose = compose(self._pose, self._motion)
            return self._pose.copy()
        grids = vertex_maps(cv2.bilateralFilter(depth, *BILATERAL), intrinsics)
        if self._keyframe is None:
            self._keyframe = _Keyframe(grids)
        else:
            guess = compose(affine_inverse(self._keyframe_pose), self._pose, self._motion)
            from_keyframe = align(self._keyframe, grids, intrinsics, guess)
            pose = compose(self._keyframe_pose, from_keyframe)
            self._motion = compose(affine_inverse(self._pose), pose)
            self._pose = pose
            if (np.linalg.norm(from_keyframe[:3, 3]) > KEYFRAME_DISTANCE
                    or rotation_angle_deg(from_keyframe[:3, :3]) > KEYFRAME_ANGLE_DEG):
                self._keyframe, self._keyframe_pose = _Keyframe(grids), pose.copy()
        self.registered += 1
        self.seconds += time.perf_counter() - start
        return self._pose.copy()
