"""The front-end's global sparse occupancy map, its integration and its exports."""

from scfusion_ti.mapping.block_data import BlockData
from scfusion_ti.mapping.export import STATE_EMPTY, STATE_OCCUPIED, STATE_UNKNOWN
from scfusion_ti.mapping.occupancy_map import IntegrationStats, OccupancyMap, OutOfExtentWarning

__all__ = [
    "BlockData",
    "IntegrationStats",
    "OccupancyMap",
    "OutOfExtentWarning",
    "STATE_EMPTY",
    "STATE_OCCUPIED",
    "STATE_UNKNOWN",
]
