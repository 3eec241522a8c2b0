"""Input limits, checked on the parsed request before any work is done."""

from __future__ import annotations

import numpy as np

from macformer.data.json_format import LaneMapJSON, ScenarioJSON
from macformer.runtime.predictor import PreparedScene
from macformer.server.service import ApiError
from macformer.server.settings import Settings

MAX_COORDINATE_M = 1e7  # beyond any map frame in use (UTM northings are < 1e7)
MAX_SPEED_M_S = 1e3  # far beyond any road user; larger values only overflow float32 features
STATE_LIMITS = (  # a track's or a stream agent's state fields, the bound of each and what it is
    ("x", MAX_COORDINATE_M, "coordinates (m)"),
    ("y", MAX_COORDINATE_M, "coordinates (m)"),
    ("vx", MAX_SPEED_M_S, "velocities (m/s)"),
    ("vy", MAX_SPEED_M_S, "velocities (m/s)"),
    ("heading", MAX_COORDINATE_M, "headings (rad)"),
)


def _out_of_range(loc: str, limit: float, what: str) -> ApiError:
    return ApiError(422, f"{loc}: {what} must be within ±{limit:g}", [{"loc": loc, "msg": f"{what} must be within ±{limit:g}"}])


def _check_range(values: list[float], limit: float, loc: str, what: str) -> None:
    if values and max(abs(v) for v in values) > limit:
        index = next(i for i, v in enumerate(values) if abs(v) > limit)
        raise _out_of_range(f"{loc}.{index}", limit, what)


def _too_many(loc: str, count: int, limit: int, what: str) -> ApiError:
    return ApiError(
        422, f"{loc}: {count} {what}, more than the limit of {limit}", [{"loc": loc, "msg": f"at most {limit} {what}"}]
    )


def check_lanes(doc: LaneMapJSON | ScenarioJSON, settings: Settings, prefix: str) -> None:
    if len(doc.lanes) > settings.max_lanes:
        raise _too_many(f"{prefix}lanes", len(doc.lanes), settings.max_lanes, "lanes")
    for i, lane in enumerate(doc.lanes):
        for name in ("centerline", "left_boundary", "right_boundary"):
            points = getattr(lane, name)
            if len(points) > settings.max_lane_points:
                raise _too_many(f"{prefix}lanes.{i}.{name}", len(points), settings.max_lane_points, "points")
            largest = [max(map(abs, point)) for point in points]  # one value per point: the index names the point
            _check_range(largest, MAX_COORDINATE_M, f"{prefix}lanes.{i}.{name}", "coordinates (m)")
    total_m = 0.0
    for i, lane in enumerate(doc.lanes):
        xy = np.array([point[:2] for point in lane.centerline])  # [P, 2]
        total_m += float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
        if total_m > settings.max_lane_km * 1e3:
            raise ApiError(
                422,
                f"{prefix}lanes.{i}: the lanes up to this one are {total_m / 1e3:.1f} km long in all, "
                f"more than the limit of {settings.max_lane_km:g} km",
                [{"loc": f"{prefix}lanes.{i}.centerline", "msg": f"total lane length over {settings.max_lane_km:g} km"}],
            )
    for field in ("drivable_areas", "pedestrian_crossings"):
        shapes = getattr(doc, field)
        if len(shapes) > settings.max_lanes:
            raise _too_many(f"{prefix}{field}", len(shapes), settings.max_lanes, field.replace("_", " "))
        for i, shape in enumerate(shapes):
            for name in ("points",) if field == "drivable_areas" else ("edge1", "edge2"):
                points = getattr(shape, name)
                if len(points) > settings.max_lane_points:
                    raise _too_many(f"{prefix}{field}.{i}.{name}", len(points), settings.max_lane_points, "points")
                _check_range(
                    [max(map(abs, point)) for point in points], MAX_COORDINATE_M, f"{prefix}{field}.{i}.{name}", "coordinates (m)"
                )


def check_scenario(doc: ScenarioJSON, targets: list[str] | None, settings: Settings) -> None:
    if doc.num_timesteps > settings.max_timesteps:
        raise _too_many("scenario.num_timesteps", doc.num_timesteps, settings.max_timesteps, "steps")
    if len(doc.tracks) > settings.max_agents:
        raise _too_many("scenario.tracks", len(doc.tracks), settings.max_agents, "tracks")
    if targets is not None and len(targets) > settings.max_targets:
        raise _too_many("targets", len(targets), settings.max_targets, "targets")
    for i, track in enumerate(doc.tracks):
        for name, limit, what in STATE_LIMITS:
            _check_range(getattr(track, name), limit, f"scenario.tracks.{i}.{name}", what)
    check_lanes(doc, settings, "scenario.")


def check_agents(agents: list, settings: Settings) -> None:
    """A stream frame's agents (server.schemas.StreamAgent): their count, unique ids and the state bounds of a track."""
    if len(agents) > settings.max_agents:
        raise _too_many("agents", len(agents), settings.max_agents, "agents")
    seen = {}
    for i, agent in enumerate(agents):
        if agent.id in seen:
            raise ApiError(
                422,
                f"agents.{i}.id: agent {agent.id!r} is in the frame twice (agents {seen[agent.id]} and {i})",
                [{"loc": f"agents.{i}.id", "msg": "repeated agent id"}],
            )
        seen[agent.id] = i
        for name, limit, what in STATE_LIMITS:
            if abs(getattr(agent, name)) > limit:
                raise _out_of_range(f"agents.{i}.{name}", limit, what)


def check_cost(scene: PreparedScene, defaulted: bool, settings: Settings) -> None:
    """A request's cost is the agents it predicts: each is its own agent-centric pass through the
    graph (32-agent calls only group them). Without `targets`, every focal and scored agent (or
    every observed one) is predicted, so the limit is checked again once the scene is packed."""
    predicted = sum(int(batch.is_target.sum()) for batch in scene.batches)
    if predicted > settings.max_targets:
        why = (
            "no targets were given, so every focal and scored agent (or every observed agent) is predicted: " if defaulted else ""
        )
        raise ApiError(
            422,
            f"targets: this request predicts {predicted} agents, more than MACFORMER_MAX_TARGETS={settings.max_targets}; "
            f"{why}name the agents to predict in targets",
            [{"loc": "targets", "msg": f"at most {settings.max_targets} agents predicted per request"}],
        )
