"""Property-based API testing: schemathesis generates requests from the app's own OpenAPI schema.

No generated request may get a 5xx (503 for a busy server aside), and every response must
match the schema it is documented with.
"""

import collections

import pytest

schemathesis = pytest.importorskip("schemathesis")
from fastapi.testclient import TestClient  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from macformer.data import AV1, cut_window, read_scenario  # noqa: E402
from macformer.runtime.packing import pack_batches  # noqa: E402
from macformer.server.app import create_app  # noqa: E402
from macformer.server.settings import Settings  # noqa: E402

from conftest import AV2_FIXTURE  # noqa: E402

EXAMPLES_PER_OPERATION = 40
VALID_SCENE = "generated-valid-scene"
# Cross-field rules (track columns of equal length, lane references) are not expressible in
# JSON Schema, so schema-valid requests may be rejected with 422: positive_data_acceptance
# does not apply. Everything about the responses does.
CHECKS = [
    schemathesis.checks.not_a_server_error,
    schemathesis.checks.status_code_conformance,
    schemathesis.checks.content_type_conformance,
    schemathesis.checks.response_schema_conformance,
    schemathesis.checks.response_headers_conformance,
]


@pytest.fixture(scope="module")
def app(tiny_predictor):
    # Small limits keep generated scenes cheap; the lifespan runs once, for the whole module.
    app = create_app(
        Settings(
            max_agents=8,
            max_lanes=8,
            max_lane_points=64,
            max_lane_km=20,
            max_timesteps=60,
            max_targets=8,
            max_body_bytes=8 * 1024 * 1024,  # a packed OIP call as JSON tensors is about 2 MB
        ),
        predictor=tiny_predictor,
    )
    with TestClient(app):
        yield app


@st.composite
def valid_scenarios(draw):
    """Scenes the API must answer with 200: 1-4 tracks (gaps, one frame), 0-3 lanes, anywhere in a UTM-sized frame."""
    steps = draw(st.integers(1, 40))
    anchor = draw(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)))
    near = st.floats(-300, 300, allow_nan=False)  # the scene's extent around its anchor
    observed = draw(st.integers(1, steps))
    tracks = []
    for i in range(draw(st.integers(1, 4))):
        timesteps = draw(st.sets(st.integers(0, steps - 1), min_size=1, max_size=steps))
        timesteps = sorted(timesteps | {observed - 1} if i == 0 else timesteps)  # someone is seen at the prediction time
        n = len(timesteps)
        column = lambda values: draw(st.lists(values, min_size=n, max_size=n))  # noqa: E731
        tracks.append(
            {
                "id": f"t{i}",
                "timesteps": timesteps,
                "x": [anchor[0] + v for v in column(near)],
                "y": [anchor[1] + v for v in column(near)],
                "heading": column(st.floats(-7, 7)),
                "vx": column(st.floats(-1e3, 1e3)),
                "vy": column(st.floats(-1e3, 1e3)),
            }
        )
    lanes = [
        {
            "id": j,
            "centerline": [
                [anchor[0] + dx, anchor[1] + dy] for dx, dy in draw(st.lists(st.tuples(near, near), min_size=2, max_size=10))
            ],
        }
        for j in range(draw(st.integers(0, 3)))
    ]
    return {
        "scenario": {
            "scenario_id": VALID_SCENE,
            "num_timesteps": steps,
            "num_observed": observed,
            "tracks": tracks,
            "lanes": lanes,
        }
    }


@st.composite
def valid_infer_bodies(draw, inputs: dict):
    """OIP infer bodies the server must answer with 200: a real scene's packed call (the AV2 fixture), one agent's
    observed position moved by up to 10 m and a random choice of the agents to predict."""
    agent_history = inputs["agent_history"].copy()
    agent_history[0, -1, :2] += draw(st.tuples(st.floats(-10, 10), st.floats(-10, 10)))
    occupied = inputs["agent_valid"].any(-1)
    target_mask = occupied & draw(st.lists(st.booleans(), min_size=len(occupied), max_size=len(occupied)))
    arrays = {**inputs, "agent_history": agent_history, "target_mask": target_mask}
    tensors = [
        {
            "name": name,
            "shape": list(value.shape),
            "datatype": "BOOL" if value.dtype == bool else "FP32",
            "data": value.ravel().tolist(),
        }
        for name, value in arrays.items()
    ]
    return {"id": VALID_SCENE, "inputs": tensors}


def _with_body(pair):
    case, body = pair
    case.body = body
    return case


def _with_model_name(pair, name):
    case, use_real_name = pair
    if use_real_name:
        case.path_parameters = {**(case.path_parameters or {}), "model_name": name}
    return case


def test_no_server_errors_and_responses_match_the_schema(app):
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
    model_name = app.state.service.model_name
    packed = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0].graph_inputs()
    calls = []
    for operation in operations:
        strategy = operation.as_strategy()
        if operation.path == "/v1/predict":  # half generated at random, half valid scenes
            strategy = st.one_of(strategy, st.tuples(strategy, valid_scenarios()).map(_with_body))
        if "{model_name}" in operation.path:  # random names give 404; the served name reaches the handlers
            strategy = st.tuples(strategy, st.booleans()).map(lambda pair: _with_model_name(pair, model_name))
        if operation.path.endswith("/infer"):  # and real packed calls, under the served name, reach the model
            valid = st.tuples(strategy, valid_infer_bodies(packed)).map(_with_body)
            strategy = st.one_of(strategy, valid.map(lambda case: _with_model_name((case, True), model_name)))

        @given(case=strategy)
        @settings(
            max_examples=EXAMPLES_PER_OPERATION * (3 if operation.path == "/v1/predict" else 1),
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def check(case):
            response = case.call_and_validate(checks=CHECKS)
            assert response.status_code < 500 or response.status_code == 503, (case.method, case.path, response.text)
            if (
                isinstance(case.body, dict)
                and isinstance(case.body.get("scenario"), dict)
                and case.body["scenario"].get("scenario_id") == VALID_SCENE
            ) or (isinstance(case.body, dict) and case.body.get("id") == VALID_SCENE):
                assert response.status_code == 200, response.text  # a valid scene or call always gets its answer
            calls.append((operation.path, response.status_code))

        check()
    print(f"{len(calls)} generated requests:", sorted(collections.Counter(calls).items()))
    assert len(calls) >= 250, len(calls)
    answered = {path for path, status in calls if status == 200}
    reached = {"/v1/predict", "/v2/models/{model_name}", "/v2/models/{model_name}/ready", "/v2/models/{model_name}/infer"}
    assert reached <= answered, sorted(set(calls))
