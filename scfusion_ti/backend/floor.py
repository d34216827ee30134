"""The floor height for the bottom of sub-maps, as `resolve_floor_height` gives it: the config's,
else the reader's, else estimated from the map. An estimate costs a pass over every allocated voxel,
so it is cached: tried every RETRY_FRAMES frames until the map shows a floor, then renewed every
RENEW_FRAMES frames (the floor seen so far grows, and a first estimate may have been a table top
seen before the floor)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from scfusion_ti.submap import resolve_floor_height

if TYPE_CHECKING:
    from scfusion_ti.mapping import OccupancyMap

RETRY_FRAMES = 10
RENEW_FRAMES = 150


class FloorTracker:
    def __init__(self, reader_floor_height: float | None) -> None:
        self.reader_floor_height = reader_floor_height
        self._height: float | None = None
        self._tried_frame: int | None = None
        self.estimates = 0  # how many times the map was scanned for it

    def height(self, occupancy_map: OccupancyMap, camera_height: float) -> float | None:
        """The floor (map-frame y) for this frame, or None while it is not known yet."""
        if occupancy_map.config.map.floor_height is not None or self.reader_floor_height is not None:
            return resolve_floor_height(occupancy_map, self.reader_floor_height, camera_height)
        if self._due(occupancy_map.frame_count):
            self._tried_frame = occupancy_map.frame_count
            self.estimates += 1
            estimate = resolve_floor_height(occupancy_map, None, camera_height)
            if estimate is not None:
                self._height = estimate
        return self._height

    def _due(self, frame: int) -> bool:
        if self._tried_frame is None:
            return True
        wait = RETRY_FRAMES if self._height is None else RENEW_FRAMES
        return frame - self._tried_frame >= wait
