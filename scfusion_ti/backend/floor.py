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
    """configured_floor_height: the config's map.floor_height; reader_floor_height: the reader's
    (None where it does not know the floor); observed_weight: sensor_model.observed_weight, for the
    estimate."""

    def __init__(self, configured_floor_height: float | None, reader_floor_height: float | None,
                 observed_weight: float) -> None:
        self.configured_floor_height = configured_floor_height
        self.reader_floor_height = reader_floor_height
        self.observed_weight = float(observed_weight)
        self._height: float | None = None
        self._tried_frame: int | None = None
        self.estimates = 0  # how many times the map was scanned for it

    def height(self, occupancy_map: OccupancyMap, camera_height: float) -> float | None:
        """The floor (map-frame y) for this frame, or None while it is not known yet."""
        if self.known:
            return resolve_floor_height(occupancy_map, self.configured_floor_height, self.reader_floor_height,
                                        camera_height, self.observed_weight)
        if self._due(occupancy_map.frame_count):
            self._tried_frame = occupancy_map.frame_count
            self.estimates += 1
            estimate = resolve_floor_height(occupancy_map, None, None, camera_height, self.observed_weight)
            if estimate is not None:
                self._height = estimate
        return self._height

    def state(self) -> dict[str, float | int | None]:
        """The estimate and when it was made, for resuming a run (`restore`)."""
        return {"height": self._height, "tried_frame": self._tried_frame, "estimates": self.estimates}

    def restore(self, state: dict[str, float | int | None]) -> None:
        """Continue from a `state()` of an earlier run on the same map."""
        height, tried = state.get("height"), state.get("tried_frame")
        self._height = None if height is None else float(height)
        self._tried_frame = None if tried is None else int(tried)
        self.estimates = int(state.get("estimates") or 0)

    @property
    def known(self) -> bool:
        """Whether the floor is given (by the config or the reader), so the map is never scanned for it."""
        return self.configured_floor_height is not None or self.reader_floor_height is not None

    def _due(self, frame: int) -> bool:
        if self._tried_frame is None:
            return True
        wait = RETRY_FRAMES if self._height is None else RENEW_FRAMES
        return frame - self._tried_frame >= wait
