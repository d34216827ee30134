"""The front-end's global sparse occupancy map (storage), the depth integrator that feeds it, and
the map's exports."""

from scfusion_ti.mapping.block_data import BlockData
from scfusion_ti.mapping.depth_integrator import DepthIntegrator, IntegrationStats
from scfusion_ti.mapping.export import STATE_EMPTY, STATE_OCCUPIED, STATE_UNKNOWN
from scfusion_ti.mapping.occupancy_map import OccupancyMap, OutOfExtentWarning

__all__ = [
    "BlockData",
    "DepthIntegrator",
    "IntegrationStats",
    "OccupancyMap",
    "OutOfExtentWarning",
    "STATE_EMPTY",
    "STATE_OCCUPIED",
    "STATE_UNKNOWN",
]
