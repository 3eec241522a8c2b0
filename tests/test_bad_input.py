"""Every kind of bad input gives a ScenarioError that names the file or field and the reason."""

import json
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from macformer.data import ScenarioError, parse_scenario, read_map, read_scenario
from macformer.data.av2 import scenario_files

from conftest import AV2_FIXTURE

PARQUET, MAP_JSON = scenario_files(AV2_FIXTURE)


def _copy_with_table(tmp_path, edit):
    folder = tmp_path / AV2_FIXTURE.name
    shutil.copytree(AV2_FIXTURE, folder)
    table = pq.read_table(PARQUET)
    pq.write_table(edit(table), folder / PARQUET.name)
    return folder


def _replace(table, name, values):
    return table.set_column(table.column_names.index(name), name, values)


def _with_value(table, name, row, value):
    values = table.column(name).to_pylist()
    values[row] = value
    return _replace(table, name, pa.array(values, type=table.column(name).type))


@pytest.mark.parametrize(
    "edit, field, reason",
    [
        (lambda t: t.drop(["heading"]), "heading", "missing column"),
        (
            lambda t: _replace(t, "position_x", pa.array([str(v) for v in t.column("position_x").to_pylist()])),
            "position_x",
            "expected number",
        ),
        (lambda t: _replace(t, "track_id", pa.array(range(t.num_rows))), "track_id", "expected string"),
        (lambda t: _with_value(t, "position_x", 7, float("nan")), "position", "NaN or infinite"),
        (lambda t: _with_value(t, "velocity_y", 7, float("inf")), "velocity", "NaN or infinite"),
        (lambda t: _with_value(t, "timestep", 5, 2), "timestep", "non-increasing"),
        (lambda t: _with_value(t, "timestep", 5, 500), "timestep", "must lie in"),
        (lambda t: _with_value(t, "object_type", 0, "spaceship"), "object_type", "unknown object type"),
        (lambda t: _with_value(t, "object_category", 0, 7), "object_category", ""),
        (lambda t: _with_value(t, "observed", 3, False), "observed", "exactly for timesteps"),
    ],
    ids=[
        "missing-column",
        "wrong-dtype-number",
        "wrong-dtype-string",
        "nan",
        "inf",
        "non-monotonic",
        "step-range",
        "unknown-object-type",
        "bad-category",
        "observed-flags",
    ],
)
def test_bad_parquet(tmp_path, edit, field, reason):
    folder = _copy_with_table(tmp_path, edit)
    with pytest.raises(ScenarioError) as caught:
        read_scenario(folder)
    message = str(caught.value)
    assert PARQUET.name in message, message  # the file is named
    assert field in message and reason in message, message


def _edited_map(tmp_path, edit):
    archive = json.loads(MAP_JSON.read_text())
    edit(archive)
    path = tmp_path / MAP_JSON.name
    path.write_text(json.dumps(archive))
    return path


def _first_lane(archive):
    return next(iter(archive["lane_segments"].values()))


@pytest.mark.parametrize(
    "edit, reason",
    [
        (lambda a: _first_lane(a).update(centerline=_first_lane(a)["centerline"][:1]), "at least 2 points"),
        (lambda a: _first_lane(a).update(lane_type="HOVERCRAFT"), "unknown lane type"),
        (lambda a: _first_lane(a).update(left_lane_mark_type="PAINTED_STARS"), "unknown lane mark type"),
        (lambda a: _first_lane(a).pop("successors"), "missing key 'successors'"),
        (lambda a: _first_lane(a)["centerline"][0].update(x=float("nan")), "NaN or infinite"),
        (lambda a: _first_lane(a)["centerline"][0].update(x="east"), "numeric 'x'"),
    ],
    ids=["one-point-lane", "unknown-lane-type", "unknown-mark", "missing-key", "nan-point", "string-coordinate"],
)
def test_bad_map(tmp_path, edit, reason):
    path = _edited_map(tmp_path, edit)
    with pytest.raises(ScenarioError) as caught:
        read_map(path)
    assert MAP_JSON.name in str(caught.value) and reason in str(caught.value), str(caught.value)


def test_missing_lane_reference_is_an_error_when_not_dropping(tmp_path):
    path = _edited_map(tmp_path, lambda a: _first_lane(a).update(successors=[999]))
    with pytest.raises(ScenarioError, match="successors.*999.*not in the map"):
        read_map(path, drop_dangling=False)


def _document(**changes):
    document = {
        "num_timesteps": 3,
        "num_observed": 2,
        "focal_track_id": "a",
        "tracks": [
            {
                "id": "a",
                "timesteps": [0, 1],
                "x": [0.0, 1.0],
                "y": [0.0, 0.0],
                "heading": [0.0, 0.0],
                "vx": [10.0, 10.0],
                "vy": [0.0, 0.0],
            }
        ],
        "lanes": [
            {"id": 1, "centerline": [[0, 0], [10, 0]], "successors": [2]},
            {"id": 2, "centerline": [[10, 0], [20, 0]], "predecessors": [1]},
        ],
    }
    for path, value in changes.items():
        target = document
        keys = path.split(".")
        for key in keys[:-1]:
            target = target[int(key)] if key.isdigit() else target[key]
        target[keys[-1]] = value
    return document


@pytest.mark.parametrize(
    "changes, where, reason",
    [
        ({"tracks.0.x": [0.0, float("nan")]}, "tracks.0.x.1", "finite"),
        ({"tracks.0.y": [0.0, float("inf")]}, "tracks.0.y.1", "finite"),
        ({"tracks.0.timesteps": [1, 0]}, "tracks.0", "strictly increasing"),
        ({"tracks.0.heading": [0.0]}, "tracks.0", "heading has 1 values"),
        ({"tracks.0.object_type": "spaceship"}, "tracks.0.object_type", "Input should be"),
        ({"tracks.0.x": ["east", 1.0]}, "tracks.0.x.0", "valid number"),
        ({"tracks.0.x": [False, 1.0]}, "tracks.0.x.0", "valid number"),  # JSON false is not a number
        ({"start_timestamp_ns": float("nan")}, "start_timestamp_ns", "finite"),
        ({"lanes.0.centerline": [[0, 0]]}, "lanes.0.centerline", "at least 2"),
        ({"lanes.0.lane_type": "HOVERCRAFT"}, "lanes.0.lane_type", "Input should be"),
        ({"lanes.0.successors": [3]}, "lanes.0.successors", "not in lanes"),
        ({"lanes.0.id": 2**63}, "lanes.0.id", "less than or equal to 9223372036854775807"),  # past int64: AV2 ids are int64
        ({"lanes.0.id": -(2**63) - 1}, "lanes.0.id", "greater than or equal to -9223372036854775808"),
        ({"lanes.1.predecessors": [10**30]}, "lanes.1.predecessors.0", "less than or equal to"),
        ({"tracks.0.timesteps": [0, 7]}, "tracks.0.timesteps.1", ">= num_timesteps"),
        ({"focal_track_id": "zz"}, "focal_track_id", "not a track id"),
        ({"num_observed": 5}, "num_observed", "exceeds num_timesteps"),
    ],
)
def test_bad_json(changes, where, reason):
    text = json.dumps(_document(**changes))  # NaN/Infinity are written as JSON extensions
    with pytest.raises(ScenarioError) as caught:
        parse_scenario(text, "request.json")
    message = str(caught.value)
    assert "request.json" in message and where in message and reason in message, message


def test_json_syntax_error_is_reported():
    with pytest.raises(ScenarioError, match="request.json.*Invalid JSON"):
        parse_scenario('{"num_timesteps": 3,', "request.json")


def test_bad_input_loses_nothing(tmp_path):
    """A rejected file is left as it was (readers never write)."""
    folder = _copy_with_table(tmp_path, lambda t: _with_value(t, "position_x", 7, float("nan")))
    before = (folder / PARQUET.name).read_bytes()
    with pytest.raises(ScenarioError):
        read_scenario(folder)
    assert (folder / PARQUET.name).read_bytes() == before
