"""scfusion-ti: real-time incremental 3D reconstruction with semantic scene completion.

The pipeline's stages live in sub-packages named after the data flow:
sensor -> frame -> mapping -> submap -> completion -> fusion -> crf -> mapping.

The Python API (README "Python API", scfusion_ti/api.py) is importable from here:
`Config`, `load_config`, `open_sequence`, `reconstruction`, `write_mesh` (a reader's frames in),
`DepthReconstruction`, `OccupiedVoxels`, `LabelledMesh` (numpy in and out), `SCFusion`, `Frame`,
`UserError`, `SystemClosedError`. They load on first use, so `import scfusion_ti` starts neither
Taichi nor torch.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "Config": "scfusion_ti.config",
    "load_config": "scfusion_ti.config",
    "open_sequence": "scfusion_ti.api",
    "reconstruction": "scfusion_ti.api",
    "write_mesh": "scfusion_ti.api",
    "DepthReconstruction": "scfusion_ti.api",
    "OccupiedVoxels": "scfusion_ti.api",
    "LabelledMesh": "scfusion_ti.api",
    "SCFusion": "scfusion_ti.pipeline",
    "Frame": "scfusion_ti.sensor.frame",
    "UserError": "scfusion_ti.errors",
    "SystemClosedError": "scfusion_ti.errors",
}
__all__ = [*_PUBLIC, "__version__"]  # noqa: PLE0604 - the keys of _PUBLIC are strings


def __getattr__(name: str) -> object:  # no `typing` import: this runs before the command's signals are held
    if name not in _PUBLIC:
        raise AttributeError(f"module 'scfusion_ti' has no attribute {name!r}")
    return getattr(importlib.import_module(_PUBLIC[name]), name)
