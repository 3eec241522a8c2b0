"""Input limits, checked on the parsed request before any work is done."""

from __future__ import annotations

from macformer.data.json_format import LaneMapJSON, ScenarioJSON
from macformer.server.service import ApiError
from macformer.server.settings import Settings


def _too_many(loc: str, count: int, limit: int, what: str) -> ApiError:
    return ApiError(422, f"{loc}: {count} {what}, more than the limit of {limit}", [{"loc": loc, "msg": f"at most {limit} {what}"}])


def check_lanes(doc: LaneMapJSON | ScenarioJSON, settings: Settings, prefix: str) -> None:
    if len(doc.lanes) > settings.max_lanes:
        raise _too_many(f"{prefix}lanes", len(doc.lanes), settings.max_lanes, "lanes")
    for i, lane in enumerate(doc.lanes):
        for name in ("centerline", "left_boundary", "right_boundary"):
            points = getattr(lane, name)
            if len(points) > settings.max_lane_points:
                raise _too_many(f"{prefix}lanes.{i}.{name}", len(points), settings.max_lane_points, "points")
    for field in ("drivable_areas", "pedestrian_crossings"):
        shapes = getattr(doc, field)
        if len(shapes) > settings.max_lanes:
            raise _too_many(f"{prefix}{field}", len(shapes), settings.max_lanes, field.replace("_", " "))
        for i, shape in enumerate(shapes):
            for name in ("points",) if field == "drivable_areas" else ("edge1", "edge2"):
                if len(getattr(shape, name)) > settings.max_lane_points:
                    raise _too_many(f"{prefix}{field}.{i}.{name}", len(getattr(shape, name)), settings.max_lane_points, "points")


def check_scenario(doc: ScenarioJSON, targets: list[str] | None, settings: Settings) -> None:
    if doc.num_timesteps > settings.max_timesteps:
        raise _too_many("scenario.num_timesteps", doc.num_timesteps, settings.max_timesteps, "steps")
    if len(doc.tracks) > settings.max_agents:
        raise _too_many("scenario.tracks", len(doc.tracks), settings.max_agents, "tracks")
    if targets is not None and len(targets) > settings.max_targets:
        raise _too_many("targets", len(targets), settings.max_targets, "targets")
    check_lanes(doc, settings, "scenario.")
