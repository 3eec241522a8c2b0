"""Read and write the Argoverse 2 motion-forecasting on-disk format.

A scenario is a folder ``<scenario_id>/`` with ``scenario_<scenario_id>.parquet`` (one row
per track and observed timestep) and ``log_map_archive_<scenario_id>.json`` (the vector
map). Column names, order and Arrow types follow ``av2.datasets.motion_forecasting``, so
files written here load with the official ``load_argoverse_scenario_parquet`` and
``ArgoverseStaticMap.from_json``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from macformer.data.errors import ScenarioError
from macformer.data.scenario import OBJECT_TYPES, TIMESTEP_S, Crossing, LaneMap, LaneSegment, Polygon, Scenario, Tracks

# The AV2 scenario table, in column order, with the Arrow types AV2 writes.
AV2_SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
        ("map_id", pa.uint64()),
        ("slice_id", pa.string()),
    ]
)
OPTIONAL_COLUMNS = {"map_id", "slice_id"}


def scenario_files(path: str | Path) -> tuple[Path, Path]:
    """(parquet, map json) of a scenario folder, or of a parquet file inside one."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError(str(path), "does not exist")
    folder = path.parent if path.suffix == ".parquet" else path
    if not folder.is_dir():
        raise ScenarioError(str(path), "is not a scenario folder (expected <id>/scenario_<id>.parquet)")
    parquets = [path] if path.suffix == ".parquet" else sorted(folder.glob("scenario_*.parquet"))
    maps = sorted(folder.glob("log_map_archive_*.json"))
    where = str(folder.resolve()) if str(folder) == "." else str(folder)  # name the folder, never "."
    if not parquets and path.suffix != ".parquet":
        inside = sorted(p.name for p in folder.iterdir() if p.is_dir() and any(p.glob("scenario_*.parquet")))
        if inside:  # a dataset folder: name what it holds
            shown = ", ".join(inside[:3]) + (f" and {len(inside) - 3} more" if len(inside) > 3 else "")
            raise ScenarioError(where, f"is a dataset folder of {len(inside)} scenarios ({shown}); give one of them")
    if len(parquets) != 1:
        raise ScenarioError(where, f"expected one scenario_*.parquet, found {len(parquets)}")
    if len(maps) != 1:
        raise ScenarioError(where, f"expected one log_map_archive_*.json beside {parquets[0].name}, found {len(maps)}")
    return parquets[0], maps[0]


def iter_scenario_dirs(root: str | Path) -> Iterator[Path]:
    """Scenario folders under `root` (or `root` itself if it is one), in sorted order."""
    root = Path(root)
    if not root.is_dir():
        raise ScenarioError(str(root), "is not a directory")
    if any(root.glob("scenario_*.parquet")):
        yield root
        return
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        if any(folder.glob("scenario_*.parquet")):
            yield folder


def read_scenario(path: str | Path) -> Scenario:
    """Read one AV2 scenario folder (parquet tracks + map archive) and validate it."""
    parquet_path, map_path = scenario_files(path)
    scenario = _read_tracks(parquet_path)
    scenario.lane_map = read_map(map_path)
    return scenario.validate(str(parquet_path.parent))


# --- tracks -------------------------------------------------------------------------


def _column(table: pa.Table, name: str, kind: str, source: str) -> np.ndarray:
    """One column as numpy, after checking that its Arrow type is of the expected kind."""
    if name not in table.column_names:
        raise ScenarioError(source, f"missing column {name!r}")
    column = table.column(name)
    checks = {
        "bool": pa.types.is_boolean,
        "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
        "integer": pa.types.is_integer,
        "number": lambda t: pa.types.is_integer(t) or pa.types.is_floating(t),
    }
    if not checks[kind](column.type):
        raise ScenarioError(f"{source}: column {name!r}", f"has type {column.type}, expected {kind}")
    if column.null_count:
        raise ScenarioError(f"{source}: column {name!r}", f"has {column.null_count} null value(s)")
    values = column.to_numpy(zero_copy_only=False)
    return values.astype(np.float64) if kind == "number" else values


def _single_value(values: np.ndarray, name: str, source: str):
    unique = np.unique(values)
    if len(unique) != 1:
        raise ScenarioError(f"{source}: column {name!r}", f"must be constant within a scenario, found {len(unique)} values")
    return unique[0]


def _read_tracks(parquet_path: Path) -> Scenario:
    """The scenario's tracks from its parquet file (the map comes from the archive beside it)."""
    source = str(parquet_path)
    try:
        table = pq.read_table(parquet_path)
    except (OSError, pa.ArrowException) as error:
        raise ScenarioError(source, f"cannot be read as parquet ({error})") from None
    if table.num_rows == 0:
        raise ScenarioError(source, "has no rows")
    track_ids = _column(table, "track_id", "string", source).astype(str)
    timestep = _column(table, "timestep", "integer", source).astype(np.int64)
    num_timestamps = int(_single_value(_column(table, "num_timestamps", "integer", source), "num_timestamps", source))
    if timestep.min() < 0 or timestep.max() >= num_timestamps:
        raise ScenarioError(f"{source}: column 'timestep'", f"values must lie in 0..{num_timestamps - 1} (num_timestamps)")
    rows = _TrackRows(track_ids)
    rows.check_increasing(timestep, f"{source}: column 'timestep'")
    num_observed = _num_observed(_column(table, "observed", "bool", source).astype(bool), timestep, source)
    tracks = _tracks(table, rows, timestep, num_timestamps, source)
    tracks.validate(source)  # NaN/Inf, unknown enum strings, with the file named
    return _scenario(table, tracks, num_observed, source)


class _TrackRows:
    """Which track each parquet row belongs to: tracks in order of first appearance, and the rows grouped by track
    (in file order within a track)."""

    def __init__(self, track_ids: np.ndarray):
        self.track_ids = track_ids
        unique_ids, self.first_row, track_of_row = np.unique(track_ids, return_index=True, return_inverse=True)
        self.order = np.argsort(self.first_row, kind="stable")  # unique index of the k-th track to appear
        rank = np.empty_like(self.order)
        rank[self.order] = np.arange(len(self.order))
        self.track_of_row = rank[track_of_row]
        self.ids = [str(unique_ids[i]) for i in self.order]
        self.by_track = np.lexsort((np.arange(len(self.track_of_row)), self.track_of_row))
        self.same_track = self.track_of_row[self.by_track][1:] == self.track_of_row[self.by_track][:-1]  # [rows - 1]

    def check_increasing(self, timestep: np.ndarray, where: str) -> None:
        bad = self.same_track & (np.diff(timestep[self.by_track]) <= 0)
        if bad.any():
            row = self.by_track[1:][np.argmax(bad)]
            raise ScenarioError(
                where, f"track {str(self.track_ids[row])!r} has non-increasing timesteps (repeated or out of order at row {row})"
            )

    def per_track(self, per_row: np.ndarray, where: str) -> np.ndarray:
        """A per-row column that must be constant within each track, as one value per track."""
        changes = self.same_track & (per_row[self.by_track][1:] != per_row[self.by_track][:-1])
        if changes.any():
            row = self.by_track[1:][np.argmax(changes)]
            raise ScenarioError(where, f"changes within track {str(self.track_ids[row])!r}")
        return per_row[self.first_row[self.order]]


def _num_observed(observed: np.ndarray, timestep: np.ndarray, source: str) -> int:
    """The number of observed steps: `observed` must be True exactly before the prediction time."""
    num_observed = int(timestep[observed].max()) + 1 if observed.any() else 0
    if num_observed == 0:
        raise ScenarioError(f"{source}: column 'observed'", "no row is observed")
    if (observed != (timestep < num_observed)).any():
        raise ScenarioError(
            f"{source}: column 'observed'", f"must be True exactly for timesteps before {num_observed} (the prediction time)"
        )
    return num_observed


def _tracks(table: pa.Table, rows: _TrackRows, timestep: np.ndarray, num_timestamps: int, source: str) -> Tracks:
    """Dense per-track states [N, T, ...] on the step grid, with their validity, types and categories."""
    n, track = len(rows.ids), rows.track_of_row
    position = np.zeros((n, num_timestamps, 2))
    velocity = np.zeros((n, num_timestamps, 2))
    heading = np.zeros((n, num_timestamps))
    valid = np.zeros((n, num_timestamps), dtype=bool)
    position[track, timestep, 0] = _column(table, "position_x", "number", source)
    position[track, timestep, 1] = _column(table, "position_y", "number", source)
    velocity[track, timestep, 0] = _column(table, "velocity_x", "number", source)
    velocity[track, timestep, 1] = _column(table, "velocity_y", "number", source)
    heading[track, timestep] = _column(table, "heading", "number", source)
    valid[track, timestep] = True

    object_type_of_row = _column(table, "object_type", "string", source).astype(str)
    unknown = ~np.isin(object_type_of_row, OBJECT_TYPES)
    if unknown.any():
        raise ScenarioError(
            f"{source}: column 'object_type'",
            f"unknown object type {str(object_type_of_row[np.argmax(unknown)])!r} (row {np.argmax(unknown)}); "
            f"expected one of {OBJECT_TYPES}",
        )
    object_types = rows.per_track(object_type_of_row, f"{source}: column 'object_type'")
    categories = rows.per_track(
        _column(table, "object_category", "integer", source).astype(np.int64), f"{source}: column 'object_category'"
    )
    return Tracks(rows.ids, [str(t) for t in object_types], categories, position, heading, velocity, valid)


def _scenario(table: pa.Table, tracks: Tracks, num_observed: int, source: str) -> Scenario:
    """The scenario's fields, each column holding one value for the whole file."""

    def single(name: str, kind: str):
        return _single_value(_column(table, name, kind, source), name, source)

    has = set(table.column_names)
    return Scenario(
        scenario_id=str(single("scenario_id", "string")),
        tracks=tracks,
        num_observed=num_observed,
        lane_map=LaneMap(),
        focal_track_id=str(single("focal_track_id", "string")),
        city=str(single("city", "string")),
        map_id=int(single("map_id", "integer")) if "map_id" in has else 0,
        slice_id=str(single("slice_id", "string")) if "slice_id" in has else "",
        start_timestamp_ns=float(single("start_timestamp", "number")),
    )


def write_scenario(scenario: Scenario, root: str | Path) -> Path:
    """Write `scenario` as ``root/<id>/scenario_<id>.parquet`` + map archive; returns the folder."""
    folder = Path(root) / scenario.scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    tracks = scenario.tracks
    track_index, timestep = np.nonzero(tracks.valid)  # row-major: by track, then timestep
    rows = len(track_index)
    t = scenario.num_timesteps

    def repeat(value, arrow_type):
        return pa.array([value] * rows, type=arrow_type)

    columns = {
        "observed": pa.array(timestep < scenario.num_observed),
        "track_id": pa.array([tracks.ids[i] for i in track_index], type=pa.string()),
        "object_type": pa.array([tracks.object_types[i] for i in track_index], type=pa.string()),
        "object_category": pa.array(tracks.categories[track_index], type=pa.int64()),
        "timestep": pa.array(timestep, type=pa.int64()),
        "position_x": pa.array(tracks.position[track_index, timestep, 0]),
        "position_y": pa.array(tracks.position[track_index, timestep, 1]),
        "heading": pa.array(tracks.heading[track_index, timestep]),
        "velocity_x": pa.array(tracks.velocity[track_index, timestep, 0]),
        "velocity_y": pa.array(tracks.velocity[track_index, timestep, 1]),
        "scenario_id": repeat(scenario.scenario_id, pa.string()),
        "start_timestamp": repeat(float(scenario.start_timestamp_ns), pa.float64()),
        "end_timestamp": repeat(float(scenario.start_timestamp_ns) + (t - 1) * TIMESTEP_S * 1e9, pa.float64()),
        "num_timestamps": repeat(t, pa.int64()),
        "focal_track_id": repeat(scenario.focal_track_id or "", pa.string()),
        "city": repeat(scenario.city, pa.string()),
        "map_id": repeat(scenario.map_id, pa.uint64()),
        "slice_id": repeat(scenario.slice_id, pa.string()),
    }
    table = pa.table(columns, schema=AV2_SCHEMA)
    pq.write_table(table, folder / f"scenario_{scenario.scenario_id}.parquet", compression="snappy")
    write_map(scenario.lane_map, folder / f"log_map_archive_{scenario.scenario_id}.json")
    return folder


# --- map ------------------------------------------------------------------------------


def _points(value, where: str) -> np.ndarray:
    """AV2 point list [{"x":..,"y":..,"z":..}, ...] -> [P, 3] float64."""
    if not isinstance(value, list):
        raise ScenarioError(where, "must be a list of {x, y, z} points")
    try:
        points = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in value], dtype=np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError):
        raise ScenarioError(where, "every point needs numeric 'x' and 'y' (and optional 'z')") from None
    if not np.isfinite(points).all():
        raise ScenarioError(where, "contains NaN or infinite coordinates")
    return points


def _centerline_from_boundaries(left: np.ndarray, right: np.ndarray, num_points: int = 10) -> np.ndarray:
    """Mean of both boundaries resampled to equal arc-length steps (what av2 does)."""

    def resample(polyline: np.ndarray) -> np.ndarray:
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
        query = np.linspace(0.0, arc[-1], num_points)
        return np.stack([np.interp(query, arc, polyline[:, d]) for d in range(3)], axis=1)

    return (resample(left) + resample(right)) / 2


def read_map(path: str | Path, drop_dangling: bool = True) -> LaneMap:
    """Read an AV2 ``log_map_archive_*.json``.

    AV2 archives are cropped around the log, so references to lanes outside the file are
    normal there; they are dropped unless ``drop_dangling`` is False.
    """
    source = str(path)
    try:
        with open(path) as f:
            archive = json.load(f)
    except (OSError, json.JSONDecodeError) as error:
        raise ScenarioError(source, f"cannot be read as JSON ({error})") from None
    if not isinstance(archive, dict) or "lane_segments" not in archive:
        raise ScenarioError(source, "missing key 'lane_segments'")
    lanes: dict[int, LaneSegment] = {}
    for key, raw in archive["lane_segments"].items():
        where = f"{source}: lane_segments[{key}]"
        try:
            left = _points(raw["left_lane_boundary"], f"{where}.left_lane_boundary")
            right = _points(raw["right_lane_boundary"], f"{where}.right_lane_boundary")
            if "centerline" in raw:
                centerline = _points(raw["centerline"], f"{where}.centerline")
            elif len(left) >= 2 and len(right) >= 2:
                centerline = _centerline_from_boundaries(left, right)
            else:
                centerline = np.zeros((0, 3))
            lane = LaneSegment(
                id=int(raw["id"]),
                centerline=centerline,
                left_boundary=left,
                right_boundary=right,
                lane_type=str(raw["lane_type"]),
                is_intersection=bool(raw["is_intersection"]),
                predecessors=tuple(int(i) for i in raw["predecessors"]),
                successors=tuple(int(i) for i in raw["successors"]),
                left_neighbor_id=None if raw.get("left_neighbor_id") is None else int(raw["left_neighbor_id"]),
                right_neighbor_id=None if raw.get("right_neighbor_id") is None else int(raw["right_neighbor_id"]),
                left_mark_type=str(raw.get("left_lane_mark_type", "UNKNOWN")),
                right_mark_type=str(raw.get("right_lane_mark_type", "UNKNOWN")),
            )
        except KeyError as error:
            raise ScenarioError(where, f"missing key {error}") from None
        except (TypeError, ValueError) as error:
            raise ScenarioError(where, f"has a value of the wrong type ({error})") from None
        lanes[lane.id] = lane
    areas = [
        Polygon(int(raw["id"]), _points(raw["area_boundary"], f"{source}: drivable_areas[{key}]"))
        for key, raw in archive.get("drivable_areas", {}).items()
    ]
    crossings = [
        Crossing(
            int(raw["id"]),
            _points(raw["edge1"], f"{source}: pedestrian_crossings[{key}].edge1"),
            _points(raw["edge2"], f"{source}: pedestrian_crossings[{key}].edge2"),
        )
        for key, raw in archive.get("pedestrian_crossings", {}).items()
    ]
    lane_map = LaneMap(lanes, areas, crossings)
    if drop_dangling:
        lane_map.drop_dangling_references()
    lane_map.validate(source)
    return lane_map


def _point_list(points: np.ndarray) -> list[dict[str, float]]:
    return [{"x": x, "y": y, "z": z} for x, y, z in points.tolist()]


def write_map(lane_map: LaneMap, path: str | Path) -> None:
    """Write an AV2 ``log_map_archive_*.json`` (sorted keys, as AV2 does)."""
    lanes = {
        str(lane.id): {
            "centerline": _point_list(lane.centerline),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": lane.lane_type,
            "left_lane_boundary": _point_list(lane.left_boundary),
            "left_lane_mark_type": lane.left_mark_type,
            "left_neighbor_id": lane.left_neighbor_id,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _point_list(lane.right_boundary),
            "right_lane_mark_type": lane.right_mark_type,
            "right_neighbor_id": lane.right_neighbor_id,
            "successors": list(lane.successors),
        }
        for lane in lane_map.lanes.values()
    }
    areas = {str(a.id): {"area_boundary": _point_list(a.points), "id": a.id} for a in lane_map.drivable_areas}
    crossings = {
        str(c.id): {"edge1": _point_list(c.edge1), "edge2": _point_list(c.edge2), "id": c.id}
        for c in lane_map.pedestrian_crossings
    }
    document = {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}
    with open(path, "w") as f:
        f.write(json.dumps(document, sort_keys=True))  # dumps uses the C encoder; dump(f) does not
