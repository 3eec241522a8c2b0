"""The project's JSON scenario format (used by the HTTP API and `macformer convert`).

One document = one scenario: tracks in columns (`timesteps`, `x`, `y`, `heading`, `vx`,
`vy`, one entry per observed step), and the lane map as a list of lanes with point lists
``[x, y]`` or ``[x, y, z]``. The pydantic models below are the single definition: the JSON
Schema (`macformer schema`) is generated from them, and parsing goes through them, so
every error names the field (``tracks.3.x.7``) and the reason.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from macformer.data.errors import ScenarioError
from macformer.data.scenario import (
    LANE_MARK_TYPES,
    LANE_TYPES,
    OBJECT_TYPES,
    Crossing,
    LaneMap,
    LaneSegment,
    Polygon,
    Scenario,
    Tracks,
)

FORMAT = "macformer.scenario/1"

FiniteFloat = Annotated[
    float, Field(allow_inf_nan=False, strict=True)
]  # a JSON number: not NaN or Infinity, not true/false or "1"
Point = Annotated[list[FiniteFloat], Field(min_length=2, max_length=3, description="[x, y] or [x, y, z] in metres")]
ObjectType = Literal[OBJECT_TYPES]  # type: ignore[valid-type]
LaneType = Literal[LANE_TYPES]  # type: ignore[valid-type]
MarkType = Literal[LANE_MARK_TYPES]  # type: ignore[valid-type]
# Map element ids are AV2's 64-bit signed integers; larger ones are refused here, by name, not deep in numpy.
MapId = Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]


def _unicode(value: str) -> str:
    """A string that can be written back as UTF-8: JSON's \\udc80 escapes decode to lone surrogates, which cannot."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("must be valid Unicode text (it holds a lone surrogate)") from None
    return value


Text = Annotated[str, AfterValidator(_unicode)]  # every string a client sends, and may get back in an answer


class FieldError(ValueError):
    """A check across fields that names the field at fault: `loc` is its path below the model that raised it."""

    def __init__(self, loc: tuple, message: str):
        super().__init__(message)
        self.loc = loc


def error_loc(error: dict) -> tuple:
    """The full path of one pydantic error, a FieldError's own path below the model included."""
    return (*error["loc"], *getattr((error.get("ctx") or {}).get("error"), "loc", ()))


class _Strict(BaseModel):
    # strict: integers are JSON integers, not true/false or "5"; floats are JSON numbers
    model_config = ConfigDict(extra="forbid", strict=True)


class TrackJSON(_Strict):
    """One agent: its kinematic state at each step where it was observed (10 Hz grid)."""

    id: Text = Field(min_length=1, description="track id, unique in the scenario")
    object_type: ObjectType = "vehicle"
    category: int = Field(1, ge=0, le=3, description="AV2 object_category: 0 fragment, 1 unscored, 2 scored, 3 focal")
    timesteps: list[Annotated[int, Field(ge=0)]] = Field(
        min_length=1, description="steps (0-based, 10 Hz) where the track is present, strictly increasing"
    )
    x: list[FiniteFloat] = Field(description="metres, world frame, one per timestep")
    y: list[FiniteFloat]
    heading: list[FiniteFloat] = Field(description="radians, counter-clockwise from +x")
    vx: list[FiniteFloat] = Field(description="metres per second")
    vy: list[FiniteFloat]

    @model_validator(mode="after")
    def _columns_agree(self) -> TrackJSON:
        n = len(self.timesteps)
        for name in ("x", "y", "heading", "vx", "vy"):
            if len(getattr(self, name)) != n:
                raise FieldError((name,), f"{name} has {len(getattr(self, name))} values but timesteps has {n}")
        for k, (a, b) in enumerate(zip(self.timesteps, self.timesteps[1:])):
            if b <= a:
                raise FieldError(("timesteps", k + 1), f"timesteps must be strictly increasing ({b} after {a})")
        return self


class LaneJSON(_Strict):
    """One lane segment; boundaries are optional (a default lane width is assumed without them)."""

    id: MapId
    lane_type: LaneType = "VEHICLE"
    is_intersection: bool = False
    centerline: list[Point] = Field(min_length=2, description="points in driving direction")
    left_boundary: list[Point] = Field(default_factory=list)
    right_boundary: list[Point] = Field(default_factory=list)
    predecessors: list[MapId] = Field(default_factory=list)
    successors: list[MapId] = Field(default_factory=list)
    left_neighbor_id: MapId | None = None
    right_neighbor_id: MapId | None = None
    left_mark_type: MarkType = "UNKNOWN"
    right_mark_type: MarkType = "UNKNOWN"

    @model_validator(mode="after")
    def _boundaries_usable(self) -> LaneJSON:
        for name in ("left_boundary", "right_boundary"):
            if len(getattr(self, name)) == 1:
                raise FieldError((name,), f"{name} needs at least 2 points (or none)")
        return self


class PolygonJSON(_Strict):
    id: MapId
    points: list[Point]


class CrossingJSON(_Strict):
    id: MapId
    edge1: list[Point]
    edge2: list[Point]


def _check_lane_references(lanes: list[LaneJSON]) -> None:
    seen = {}
    for i, lane in enumerate(lanes):
        if lane.id in seen:
            raise FieldError(("lanes", i, "id"), f"lane id {lane.id} is used twice (lanes {seen[lane.id]} and {i})")
        seen[lane.id] = i
    lane_ids = set(seen)
    for i, lane in enumerate(lanes):
        refs = {
            "predecessors": lane.predecessors,
            "successors": lane.successors,
            "left_neighbor_id": [] if lane.left_neighbor_id is None else [lane.left_neighbor_id],
            "right_neighbor_id": [] if lane.right_neighbor_id is None else [lane.right_neighbor_id],
        }
        for name, ids in refs.items():
            missing = [ref for ref in ids if ref not in lane_ids]
            if missing:
                raise FieldError(("lanes", i, name), f"lane id(s) {missing} are not in lanes")


class LaneMapJSON(_Strict):
    """A lane map on its own (the service's `PUT /v1/maps/{map_id}`): the map part of a scenario."""

    lanes: list[LaneJSON] = Field(default_factory=list)
    drivable_areas: list[PolygonJSON] = Field(default_factory=list)
    pedestrian_crossings: list[CrossingJSON] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> LaneMapJSON:
        _check_lane_references(self.lanes)
        return self


class ScenarioJSON(_Strict):
    """A scenario: tracks on a 10 Hz grid of `num_timesteps` steps and a lane map."""

    format: Literal["macformer.scenario/1"] = FORMAT
    scenario_id: Text = "scenario"
    num_timesteps: int = Field(ge=1, description="length of the step grid")
    num_observed: int = Field(ge=1, description="steps 0..num_observed-1 are history; the last one is the prediction time")
    focal_track_id: Text | None = None
    city: Text = ""
    map_id: int = Field(0, ge=0)
    slice_id: Text = ""
    start_timestamp_ns: FiniteFloat = 0.0
    tracks: list[TrackJSON] = Field(min_length=1)
    lanes: list[LaneJSON] = Field(default_factory=list)
    drivable_areas: list[PolygonJSON] = Field(default_factory=list)
    pedestrian_crossings: list[CrossingJSON] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> ScenarioJSON:
        if self.num_observed > self.num_timesteps:
            raise FieldError(
                ("num_observed",), f"num_observed ({self.num_observed}) exceeds num_timesteps ({self.num_timesteps})"
            )
        seen = {}
        for i, track in enumerate(self.tracks):
            if track.id in seen:
                raise FieldError(("tracks", i, "id"), f"track id {track.id!r} is used twice (tracks {seen[track.id]} and {i})")
            seen[track.id] = i
            if track.timesteps[-1] >= self.num_timesteps:
                raise FieldError(
                    ("tracks", i, "timesteps", len(track.timesteps) - 1),
                    f"track {track.id!r}: timestep {track.timesteps[-1]} >= num_timesteps ({self.num_timesteps})",
                )
        if self.focal_track_id is not None and self.focal_track_id not in seen:
            raise FieldError(("focal_track_id",), f"focal_track_id {self.focal_track_id!r} is not a track id")
        _check_lane_references(self.lanes)
        return self


def json_schema() -> dict:
    """The JSON Schema of the scenario format."""
    schema = ScenarioJSON.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = FORMAT
    return schema


def _points3(points: list[list[float]]) -> np.ndarray:
    """[[x, y(, z)], ...] -> [P, 3] float64 (z = 0 where absent)."""
    return np.array([p if len(p) == 3 else [p[0], p[1], 0.0] for p in points], dtype=np.float64).reshape(-1, 3)


def lane_map_from_model(doc: ScenarioJSON | LaneMapJSON) -> LaneMap:
    """The lane map of a scenario document or of a map document."""
    lanes = {
        lane.id: LaneSegment(
            id=lane.id,
            centerline=_points3(lane.centerline),
            left_boundary=_points3(lane.left_boundary),
            right_boundary=_points3(lane.right_boundary),
            lane_type=lane.lane_type,
            is_intersection=lane.is_intersection,
            predecessors=tuple(lane.predecessors),
            successors=tuple(lane.successors),
            left_neighbor_id=lane.left_neighbor_id,
            right_neighbor_id=lane.right_neighbor_id,
            left_mark_type=lane.left_mark_type,
            right_mark_type=lane.right_mark_type,
        )
        for lane in doc.lanes
    }
    return LaneMap(
        lanes,
        [Polygon(a.id, _points3(a.points)) for a in doc.drivable_areas],
        [Crossing(c.id, _points3(c.edge1), _points3(c.edge2)) for c in doc.pedestrian_crossings],
    )


def scenario_from_model(doc: ScenarioJSON) -> Scenario:
    n, t = len(doc.tracks), doc.num_timesteps
    position = np.zeros((n, t, 2))
    velocity = np.zeros((n, t, 2))
    heading = np.zeros((n, t))
    valid = np.zeros((n, t), dtype=bool)
    for i, track in enumerate(doc.tracks):
        steps = np.asarray(track.timesteps)
        position[i, steps] = np.stack([track.x, track.y], axis=1)
        velocity[i, steps] = np.stack([track.vx, track.vy], axis=1)
        heading[i, steps] = track.heading
        valid[i, steps] = True
    tracks = Tracks(
        ids=[track.id for track in doc.tracks],
        object_types=[track.object_type for track in doc.tracks],
        categories=np.array([track.category for track in doc.tracks], dtype=np.int64),
        position=position,
        heading=heading,
        velocity=velocity,
        valid=valid,
    )
    lane_map = lane_map_from_model(doc)
    return Scenario(
        scenario_id=doc.scenario_id,
        tracks=tracks,
        num_observed=doc.num_observed,
        lane_map=lane_map,
        focal_track_id=doc.focal_track_id,
        city=doc.city,
        map_id=doc.map_id,
        slice_id=doc.slice_id,
        start_timestamp_ns=doc.start_timestamp_ns,
    )


def _validation_error(error: ValidationError, source: str) -> ScenarioError:
    details = [{"loc": ".".join(str(part) for part in error_loc(e)), "msg": e["msg"]} for e in error.errors()]
    first = details[0]
    where = f"{source}: {first['loc']}" if first["loc"] else source
    more = f" (and {len(details) - 1} more)" if len(details) > 1 else ""
    return ScenarioError(where, first["msg"] + more, details)


def parse_scenario(document: str | bytes | dict, source: str = "scenario JSON") -> Scenario:
    """A JSON text or an already-parsed dict -> validated Scenario (ScenarioError if bad)."""
    try:
        if isinstance(document, dict):
            model = ScenarioJSON.model_validate(document)
        else:
            model = ScenarioJSON.model_validate_json(document)
    except ValidationError as error:
        raise _validation_error(error, source) from None
    return scenario_from_model(model).validate(source)


def read_json(path) -> Scenario:
    try:
        with open(path, "rb") as f:
            text = f.read()
    except OSError as error:
        raise ScenarioError(str(path), f"cannot be read ({error})") from None
    return parse_scenario(text, str(path))


def _point_lists(points: np.ndarray) -> list[list[float]]:
    return points.tolist()


def scenario_to_dict(scenario: Scenario) -> dict:
    tracks = scenario.tracks
    track_docs = []
    for i, track_id in enumerate(tracks.ids):
        steps = np.flatnonzero(tracks.valid[i])
        if len(steps) == 0:
            continue  # a track with no observed step carries no information
        track_docs.append(
            {
                "id": track_id,
                "object_type": tracks.object_types[i],
                "category": int(tracks.categories[i]),
                "timesteps": steps.tolist(),
                "x": tracks.position[i, steps, 0].tolist(),
                "y": tracks.position[i, steps, 1].tolist(),
                "heading": tracks.heading[i, steps].tolist(),
                "vx": tracks.velocity[i, steps, 0].tolist(),
                "vy": tracks.velocity[i, steps, 1].tolist(),
            }
        )
    lane_docs = [
        {
            "id": lane.id,
            "lane_type": lane.lane_type,
            "is_intersection": lane.is_intersection,
            "centerline": _point_lists(lane.centerline),
            "left_boundary": _point_lists(lane.left_boundary),
            "right_boundary": _point_lists(lane.right_boundary),
            "predecessors": list(lane.predecessors),
            "successors": list(lane.successors),
            "left_neighbor_id": lane.left_neighbor_id,
            "right_neighbor_id": lane.right_neighbor_id,
            "left_mark_type": lane.left_mark_type,
            "right_mark_type": lane.right_mark_type,
        }
        for lane in scenario.lane_map.lanes.values()
    ]
    return {
        "format": FORMAT,
        "scenario_id": scenario.scenario_id,
        "num_timesteps": scenario.num_timesteps,
        "num_observed": scenario.num_observed,
        "focal_track_id": scenario.focal_track_id,
        "city": scenario.city,
        "map_id": scenario.map_id,
        "slice_id": scenario.slice_id,
        "start_timestamp_ns": scenario.start_timestamp_ns,
        "tracks": track_docs,
        "lanes": lane_docs,
        "drivable_areas": [{"id": a.id, "points": _point_lists(a.points)} for a in scenario.lane_map.drivable_areas],
        "pedestrian_crossings": [
            {"id": c.id, "edge1": _point_lists(c.edge1), "edge2": _point_lists(c.edge2)}
            for c in scenario.lane_map.pedestrian_crossings
        ],
    }


def write_json(scenario: Scenario, path, indent: int | None = None) -> None:
    with open(path, "w") as f:
        f.write(json.dumps(scenario_to_dict(scenario), indent=indent))  # dumps uses the C encoder; dump(f) does not
