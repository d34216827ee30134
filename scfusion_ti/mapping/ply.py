"""A small binary PLY writer (MeshLab, trimesh and Open3D read it): vertices with colours and
optional extra uchar properties, and optional triangles."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_ply(
    path: Path | str,
    vertices: np.ndarray,
    colors: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    extra_uchar: dict[str, np.ndarray] | None = None,
    comments: tuple[str, ...] = (),
) -> None:
    """vertices (N, 3) float, colors (N, 3) uint8, faces (F, 3) int, extra_uchar name -> (N,) uint8."""
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name in extra_uchar or {}:
        fields.append((name, "u1"))
    table = np.empty(len(vertices), dtype=fields)
    table["x"], table["y"], table["z"] = vertices.T
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        assert len(colors) == len(vertices), "one colour per vertex"
        table["red"], table["green"], table["blue"] = colors.T
    for name, values in (extra_uchar or {}).items():
        assert len(values) == len(vertices), f"one {name} per vertex"
        table[name] = values
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {line}" for line in comments]
    header.append(f"element vertex {len(vertices)}")
    ply_types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {ply_types[kind]} {name}" for name, kind in fields]
    face_table = None
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        face_table = np.empty(len(faces), dtype=[("count", "u1"), ("indices", "<i4", (3,))])
        face_table["count"] = 3
        face_table["indices"] = faces
    header.append("end_header")
    with open(path, "wb") as stream:
        stream.write(("\n".join(header) + "\n").encode("ascii"))
        stream.write(table.tobytes())
        if face_table is not None:
            stream.write(face_table.tobytes())
