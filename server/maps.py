"""The map cache: a lane map is uploaded once and then named by requests (10 Hz clients).

Each entry keeps the parsed `LaneMap` and its `LaneSegments` (the runtime's per-map
preprocessing), so a predict request that names a map pays for neither. Memory is bounded:
beyond `max_maps` entries or `max_bytes` in all, the least recently used maps are evicted.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

from macformer.data.scenario import LaneMap
from macformer.runtime.lanes import LaneSegments, segment_lanes


@dataclass
class CachedMap:
    lane_map: LaneMap
    segments: LaneSegments
    bytes: int


def _footprint(lane_map: LaneMap, segments: LaneSegments) -> int:
    lanes = sum(
        lane.centerline.nbytes + lane.left_boundary.nbytes + lane.right_boundary.nbytes for lane in lane_map.lanes.values()
    )
    arrays = (segments.points, segments.valid, segments.lane_ids, segments.center, segments.radius)
    return lanes + sum(array.nbytes for array in arrays)


class MapTooLarge(ValueError):
    pass


class MapCache:
    def __init__(self, max_maps: int, max_bytes: int):
        self.max_maps, self.max_bytes = max_maps, max_bytes
        self._maps: OrderedDict[str, CachedMap] = OrderedDict()
        self._lock = threading.Lock()  # puts run in worker threads

    @property
    def bytes(self) -> int:
        return sum(entry.bytes for entry in self._maps.values())

    def put(self, map_id: str, lane_map: LaneMap) -> tuple[CachedMap, bool]:
        """Store (or replace) a map; returns the entry and whether it replaced one."""
        segments = segment_lanes(lane_map)
        entry = CachedMap(lane_map, segments, _footprint(lane_map, segments))
        if entry.bytes > self.max_bytes:
            raise MapTooLarge(f"the map needs {entry.bytes} bytes, more than the cache's limit of {self.max_bytes}")
        with self._lock:
            replaced = self._maps.pop(map_id, None) is not None
            self._maps[map_id] = entry
            while len(self._maps) > self.max_maps or self.bytes > self.max_bytes:
                self._maps.popitem(last=False)
        return entry, replaced

    def get(self, map_id: str) -> CachedMap | None:
        with self._lock:
            entry = self._maps.get(map_id)
            if entry is not None:
                self._maps.move_to_end(map_id)
            return entry

    def delete(self, map_id: str) -> bool:
        with self._lock:
            return self._maps.pop(map_id, None) is not None

    def items(self) -> list[tuple[str, CachedMap]]:
        with self._lock:
            return list(self._maps.items())
