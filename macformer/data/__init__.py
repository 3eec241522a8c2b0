"""Scenarios: the in-memory type, the AV2 and JSON formats, and prediction protocols."""

from pathlib import Path

from macformer.data.av2 import iter_scenario_dirs, read_map, read_scenario, write_map, write_scenario
from macformer.data.errors import ScenarioError
from macformer.data.json_format import json_schema, parse_scenario, read_json, scenario_to_dict, write_json
from macformer.data.protocol import AV1, AV2, PROTOCOLS, Protocol, cut_window, get_protocol
from macformer.data.scenario import LaneMap, LaneSegment, Scenario, Tracks

# A real NGSIM window shipped in the package (samples/PROVENANCE.md): what `macformer predict --sample` reads.
SAMPLE_SCENARIO = Path(__file__).resolve().parent / "samples" / "ngsim-lankershim-1432.json"


def load_scenario(path) -> Scenario:
    """A scenario from an AV2 folder (or its parquet file) or a JSON file, by what `path` is."""
    return read_json(path) if Path(path).suffix == ".json" else read_scenario(path)


__all__ = [
    "AV1",
    "AV2",
    "PROTOCOLS",
    "LaneMap",
    "LaneSegment",
    "Protocol",
    "Scenario",
    "SAMPLE_SCENARIO",
    "ScenarioError",
    "Tracks",
    "cut_window",
    "get_protocol",
    "iter_scenario_dirs",
    "json_schema",
    "load_scenario",
    "parse_scenario",
    "read_json",
    "read_map",
    "read_scenario",
    "scenario_to_dict",
    "write_json",
    "write_map",
    "write_scenario",
]
