"""The one in-memory scenario type used by every part of the project.

A `Scenario` holds agent tracks on a fixed 10 Hz grid of timesteps and a `LaneMap`.
Tracks are stored as dense arrays `[N, T]` with a validity mask, so a missing frame is a
`False` in `valid`, never a missing row. Positions are metres in the scenario's own
world frame (an AV2 city frame, a CommonRoad local frame, a SUMO network frame ...).

Readers (AV2 parquet, JSON) build these objects; everything downstream (features,
baselines, training, runtime, server) reads only these objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from macformer.data.errors import ScenarioError

TIMESTEP_S = 0.1  # 10 Hz, as in Argoverse 1 and 2

# Argoverse 2 enumerations (av2.datasets.motion_forecasting.data_schema / av2.map.lane_segment).
OBJECT_TYPES = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)
# object_category: 0 track fragment, 1 unscored track, 2 scored track, 3 focal track.
TRACK_CATEGORIES = (0, 1, 2, 3)
FOCAL_CATEGORY = 3
SCORED_CATEGORY = 2
LANE_TYPES = ("VEHICLE", "BIKE", "BUS")
LANE_MARK_TYPES = (
    "DASH_SOLID_YELLOW",
    "DASH_SOLID_WHITE",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_SOLID_YELLOW",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DOUBLE_DASH_WHITE",
    "SOLID_YELLOW",
    "SOLID_WHITE",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
    "SOLID_BLUE",
    "NONE",
    "UNKNOWN",
)


@dataclass
class LaneSegment:
    """One lane segment of an HD map, as in Argoverse 2 (`LaneSegment`)."""

    id: int
    centerline: np.ndarray  # [P, 3] float64, x y z in metres, in driving direction
    left_boundary: np.ndarray  # [P_l, 3] float64; [0, 3] if unknown
    right_boundary: np.ndarray  # [P_r, 3] float64; [0, 3] if unknown
    lane_type: str = "VEHICLE"
    is_intersection: bool = False
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()
    left_neighbor_id: int | None = None
    right_neighbor_id: int | None = None
    left_mark_type: str = "UNKNOWN"
    right_mark_type: str = "UNKNOWN"


@dataclass
class Polygon:
    """A drivable area, kept so conversions lose nothing (features do not use it)."""

    id: int
    points: np.ndarray  # [P, 3] float64


@dataclass
class Crossing:
    """A pedestrian crossing: two edges, kept so conversions lose nothing."""

    id: int
    edge1: np.ndarray  # [P, 3] float64
    edge2: np.ndarray  # [P, 3] float64


@dataclass
class LaneMap:
    """A vector map: lane segments by id, plus drivable areas and pedestrian crossings."""

    lanes: dict[int, LaneSegment] = field(default_factory=dict)
    drivable_areas: list[Polygon] = field(default_factory=list)
    pedestrian_crossings: list[Crossing] = field(default_factory=list)

    def validate(self, source: str = "map") -> None:
        """Raise ScenarioError for geometry or references that no consumer can use."""
        for lane_id, lane in self.lanes.items():
            where = f"{source}: lane {lane_id}"
            if lane.id != lane_id:
                raise ScenarioError(where, f"is stored under id {lane_id} but says id {lane.id}")
            for name in ("centerline", "left_boundary", "right_boundary"):
                points = getattr(lane, name)
                # Boundaries may be absent (empty); a centerline never.
                least = 2 if name == "centerline" else 0
                if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < least or points.shape[0] == 1:
                    raise ScenarioError(f"{where}.{name}", f"needs at least 2 points of (x, y, z), got shape {points.shape}")
                if not np.isfinite(points).all():
                    raise ScenarioError(f"{where}.{name}", "contains NaN or infinite coordinates")
            if lane.lane_type not in LANE_TYPES:
                raise ScenarioError(f"{where}.lane_type", f"unknown lane type {lane.lane_type!r}; expected one of {LANE_TYPES}")
            for name in ("left_mark_type", "right_mark_type"):
                value = getattr(lane, name)
                if value not in LANE_MARK_TYPES:
                    raise ScenarioError(f"{where}.{name}", f"unknown lane mark type {value!r}")
            references = {
                "predecessors": lane.predecessors,
                "successors": lane.successors,
                "left_neighbor_id": () if lane.left_neighbor_id is None else (lane.left_neighbor_id,),
                "right_neighbor_id": () if lane.right_neighbor_id is None else (lane.right_neighbor_id,),
            }
            for name, ids in references.items():
                missing = [ref for ref in ids if ref not in self.lanes]
                if missing:
                    raise ScenarioError(f"{where}.{name}", f"refers to lane id(s) {missing} that are not in the map")

    def drop_dangling_references(self) -> int:
        """Remove references to lanes outside this map; returns how many were removed.

        Argoverse 2 log map archives are cropped around the log, so their lanes may name
        neighbours that are not in the file (the shared AV2 fixture has 17).
        """
        removed = 0
        for lane in self.lanes.values():
            kept_pred = tuple(ref for ref in lane.predecessors if ref in self.lanes)
            kept_succ = tuple(ref for ref in lane.successors if ref in self.lanes)
            removed += len(lane.predecessors) - len(kept_pred) + len(lane.successors) - len(kept_succ)
            lane.predecessors, lane.successors = kept_pred, kept_succ
            if lane.left_neighbor_id is not None and lane.left_neighbor_id not in self.lanes:
                lane.left_neighbor_id = None
                removed += 1
            if lane.right_neighbor_id is not None and lane.right_neighbor_id not in self.lanes:
                lane.right_neighbor_id = None
                removed += 1
        return removed


@dataclass
class Tracks:
    """All agent tracks of a scenario on the common timestep grid 0..T-1 (10 Hz)."""

    ids: list[str]  # [N]
    object_types: list[str]  # [N], values from OBJECT_TYPES
    categories: np.ndarray  # [N] int64, values from TRACK_CATEGORIES
    position: np.ndarray  # [N, T, 2] float64, metres
    heading: np.ndarray  # [N, T] float64, radians, counter-clockwise from +x
    velocity: np.ndarray  # [N, T, 2] float64, metres per second
    valid: np.ndarray  # [N, T] bool; False = not observed at that step (values are 0)

    @property
    def num_tracks(self) -> int:
        return len(self.ids)

    @property
    def num_timesteps(self) -> int:
        return self.valid.shape[1]

    def index(self, track_id: str) -> int:
        try:
            return self.ids.index(track_id)
        except ValueError:
            raise ScenarioError("tracks", f"no track with id {track_id!r}") from None

    def validate(self, source: str = "tracks") -> None:
        n, t = self.valid.shape
        expected = {
            "categories": (n,),
            "position": (n, t, 2),
            "heading": (n, t),
            "velocity": (n, t, 2),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ScenarioError(f"{source}.{name}", f"has shape {getattr(self, name).shape}, expected {shape}")
        if len(self.ids) != n or len(self.object_types) != n:
            raise ScenarioError(source, "ids, object_types and arrays disagree on the number of tracks")
        if len(set(self.ids)) != n:
            raise ScenarioError(f"{source}.ids", "track ids are not unique")
        for track_id, object_type in zip(self.ids, self.object_types):
            if object_type not in OBJECT_TYPES:
                raise ScenarioError(
                    f"{source}[{track_id}].object_type", f"unknown object type {object_type!r}; expected one of {OBJECT_TYPES}"
                )
        bad_category = ~np.isin(self.categories, TRACK_CATEGORIES)
        if bad_category.any():
            track_id = self.ids[int(np.argmax(bad_category))]
            raise ScenarioError(f"{source}[{track_id}].object_category", "must be 0, 1, 2 or 3")
        for name in ("position", "heading", "velocity"):
            values = getattr(self, name)
            finite = np.isfinite(values) if values.ndim == 2 else np.isfinite(values).all(-1)
            bad = self.valid & ~finite
            if bad.any():
                track, step = np.argwhere(bad)[0]
                raise ScenarioError(f"{source}[{self.ids[track]}].{name}", f"is NaN or infinite at timestep {step}")


@dataclass
class Scenario:
    """A driving scenario: tracks on a 10 Hz grid, which steps are observed, and a map."""

    scenario_id: str
    tracks: Tracks
    num_observed: int  # steps 0..num_observed-1 are history, the rest is future ground truth
    lane_map: LaneMap
    focal_track_id: str | None = None
    city: str = ""
    map_id: int = 0
    slice_id: str = ""
    start_timestamp_ns: float = 0.0  # AV2 stores nanoseconds as a double

    @property
    def num_timesteps(self) -> int:
        return self.tracks.num_timesteps

    @property
    def timestamps_s(self) -> np.ndarray:
        """[T] float64 seconds since the first step."""
        return np.arange(self.num_timesteps) * TIMESTEP_S

    def validate(self, source: str | None = None) -> Scenario:
        source = source or f"scenario {self.scenario_id}"
        self.tracks.validate(source)
        if not 0 < self.num_observed <= self.num_timesteps:
            raise ScenarioError(
                f"{source}.num_observed", f"{self.num_observed} must lie in 1..{self.num_timesteps} (num_timesteps)"
            )
        if self.focal_track_id is not None and self.focal_track_id not in self.tracks.ids:
            raise ScenarioError(f"{source}.focal_track_id", f"{self.focal_track_id!r} is not a track of the scenario")
        self.lane_map.validate(f"{source}: map")
        return self
