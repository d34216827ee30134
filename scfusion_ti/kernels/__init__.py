"""Taichi kernels, grouped by pipeline stage (input processing, mapping, sub-maps, fusion, rendering)."""

import numpy as np
import taichi as ti


def as_mat3(matrix: np.ndarray) -> ti.Matrix:
    """A 3x3 numpy matrix as the f32 `ti.math.mat3` kernel argument."""
    return ti.Matrix(np.asarray(matrix, np.float64).tolist(), dt=ti.f32)


def as_vec3(vector: np.ndarray) -> ti.Vector:
    """A 3-vector as the f32 `ti.math.vec3` kernel argument."""
    return ti.Vector(np.asarray(vector, np.float64).tolist(), dt=ti.f32)
