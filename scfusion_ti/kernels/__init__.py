"""Taichi kernels, grouped by pipeline stage (input processing, mapping, sub-maps, fusion, rendering)."""
