"""The voxel states of a map's `state` array (map.npz, docs/FORMATS.md): 0 unknown (never
observed), 1 empty, 2 occupied. Layer 0, beside `labels.py`: what reads a map.npz (the scene scores
of `evaluation/scene.py`) needs these codes without the map's code; `mapping/export.py` writes them."""

STATE_UNKNOWN, STATE_EMPTY, STATE_OCCUPIED = 0, 1, 2
