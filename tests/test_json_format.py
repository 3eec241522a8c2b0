"""The JSON scenario format: round trips, schema, and the example in docs/scenarios.md."""

import json
import re

import jsonschema
import numpy as np

from macformer.data import json_schema, parse_scenario, read_json, read_scenario, scenario_to_dict, write_json

from conftest import REPO
from scenario_equality import assert_scenarios_equal


def test_av2_to_json_to_scenario_is_equal(av2_scenario, tmp_path):
    path = tmp_path / "scenario.json"
    write_json(av2_scenario, path)
    assert_scenarios_equal(read_json(path), av2_scenario)


def test_ngsim_json_round_trip(ngsim_val_dirs):
    for folder in ngsim_val_dirs[:5]:
        scenario = read_scenario(folder)
        assert_scenarios_equal(parse_scenario(json.dumps(scenario_to_dict(scenario))), scenario)


def test_schema_accepts_what_the_writer_produces(av2_scenario):
    document = scenario_to_dict(av2_scenario)
    jsonschema.validate(document, json_schema())  # raises if the schema and the writer disagree


def test_schema_rejects_unknown_fields_and_enum_values():
    schema = json_schema()
    validator = jsonschema.Draft202012Validator(schema)
    base = {
        "num_timesteps": 2,
        "num_observed": 1,
        "tracks": [{"id": "a", "timesteps": [0], "x": [0.0], "y": [0.0], "heading": [0.0], "vx": [0.0], "vy": [0.0]}],
    }
    assert validator.is_valid(base)
    assert not validator.is_valid({**base, "unexpected": 1})
    bad_type = json.loads(json.dumps(base))
    bad_type["tracks"][0]["object_type"] = "spaceship"
    assert not validator.is_valid(bad_type)


def _readme_example() -> dict:
    readme = (REPO / "docs" / "scenarios.md").read_text()
    block = re.search(r"<!-- scenario-example -->\s*```json\n(.*?)```", readme, re.S)
    assert block, "docs/scenarios.md lost its scenario example block"
    return json.loads(block.group(1))


def test_readme_example_is_a_valid_scenario():
    document = _readme_example()
    jsonschema.validate(document, json_schema())
    scenario = parse_scenario(document)
    assert scenario.tracks.num_tracks == len(document["tracks"])
    # A track with a missing frame and one with a single frame are valid input.
    assert not scenario.tracks.valid.all()


def test_missing_frames_and_single_frame_tracks_are_valid():
    document = {
        "num_timesteps": 20,
        "num_observed": 10,
        "tracks": [
            {
                "id": "gappy",
                "timesteps": [0, 1, 5, 9],
                "x": [0, 1, 5, 9],
                "y": [0, 0, 0, 0],
                "heading": [0] * 4,
                "vx": [10] * 4,
                "vy": [0] * 4,
            },
            {"id": "new", "timesteps": [9], "x": [3.0], "y": [4.0], "heading": [1.0], "vx": [0.0], "vy": [0.0]},
        ],
    }
    scenario = parse_scenario(document)
    np.testing.assert_array_equal(np.flatnonzero(scenario.tracks.valid[0]), [0, 1, 5, 9])
    assert scenario.tracks.valid[1].sum() == 1
    assert len(scenario.lane_map.lanes) == 0  # an empty map is valid too
