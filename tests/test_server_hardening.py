"""Hostile input to the service: no 500 for bad input, a 500 still counted, strict integers, field paths on
errors that span fields, an empty token refused. In-process (TestClient); tests/test_server_process.py has the
connection-level cases (bodies before auth, stalled bodies, shutdown)."""

import json

import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402
from pydantic import ValidationError  # noqa: E402

from macformer.data import read_scenario, scenario_to_dict  # noqa: E402
from macformer.server.app import create_app  # noqa: E402
from macformer.server.settings import Settings  # noqa: E402

from conftest import AV2_FIXTURE  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return scenario_to_dict(read_scenario(AV2_FIXTURE))


@pytest.fixture(scope="module")
def client(tiny_predictor):
    with TestClient(create_app(Settings(), predictor=tiny_predictor), raise_server_exceptions=False) as c:
        yield c


def _loc(response, status: int) -> list[str]:
    assert response.status_code == status, response.text
    return [d["loc"] for d in response.json()["detail"]]


def _post(client, document) -> object:
    return client.post("/v1/predict", content=json.dumps(document), headers={"Content-Type": "application/json"})


def test_lone_surrogates_are_refused_where_they_are_given(client, scene):
    assert "scenario.scenario_id" in _loc(_post(client, {"scenario": {**scene, "scenario_id": "\udc80x"}}), 422)
    tracks = [dict(scene["tracks"][0], id="\ud800"), *scene["tracks"][1:]]
    assert "scenario.tracks.0.id" in _loc(_post(client, {"scenario": {**scene, "tracks": tracks}}), 422)
    assert "targets.0" in _loc(_post(client, {"scenario": scene, "targets": ["\udfff"]}), 422)


def test_integers_are_json_integers(client, scene):
    assert "current_step" in _loc(_post(client, {"scenario": scene, "current_step": "5"}), 422)
    lanes = [dict(scene["lanes"][0], id=True), *scene["lanes"][1:]]
    assert "scenario.lanes.0.id" in _loc(_post(client, {"scenario": {**scene, "lanes": lanes}}), 422)
    tracks = [dict(scene["tracks"][0], timesteps=[str(s) for s in scene["tracks"][0]["timesteps"]]), *scene["tracks"][1:]]
    assert "scenario.tracks.0.timesteps.0" in _loc(_post(client, {"scenario": {**scene, "tracks": tracks}}), 422)
    tracks = [dict(scene["tracks"][0], category=True), *scene["tracks"][1:]]
    assert "scenario.tracks.0.category" in _loc(_post(client, {"scenario": {**scene, "tracks": tracks}}), 422)


def test_errors_across_fields_name_the_field_and_the_id(client, scene):
    tracks = scene["tracks"]
    twice = {**scene, "tracks": [*tracks, dict(tracks[1])]}
    response = _post(client, {"scenario": twice})
    assert f"scenario.tracks.{len(tracks)}.id" in _loc(response, 422)
    assert repr(tracks[1]["id"]) in response.json()["error"]
    lanes = [dict(scene["lanes"][0], successors=[987654321]), *scene["lanes"][1:]]
    response = _post(client, {"scenario": {**scene, "lanes": lanes}})
    assert "scenario.lanes.0.successors" in _loc(response, 422) and "987654321" in response.json()["error"]
    late = dict(tracks[2], timesteps=[*tracks[2]["timesteps"][:-1], scene["num_timesteps"]])
    last = len(late["timesteps"]) - 1
    assert f"scenario.tracks.2.timesteps.{last}" in _loc(
        _post(client, {"scenario": {**scene, "tracks": [*tracks[:2], late, *tracks[3:]]}}), 422
    )
    assert "scenario.focal_track_id" in _loc(_post(client, {"scenario": {**scene, "focal_track_id": "nobody"}}), 422)
    too_long = {**scene, "num_observed": scene["num_timesteps"] + 1}
    assert "scenario.num_observed" in _loc(_post(client, {"scenario": too_long}), 422)
    lanes = [*scene["lanes"], dict(scene["lanes"][0])]
    assert f"scenario.lanes.{len(scene['lanes'])}.id" in _loc(_post(client, {"scenario": {**scene, "lanes": lanes}}), 422)


def _infer_body(tiny_predictor, first_value: str) -> bytes:
    """An OIP infer body whose first FP32 value is the literal JSON text `first_value`."""
    from macformer.runtime.contract import input_specs

    tensors = []
    for spec in input_specs(tiny_predictor.protocol):
        count = 1
        for n in spec.shape:
            count *= n
        data = "[" + ",".join(["false" if spec.dtype == "bool" else "0"] * count) + "]"
        tensors.append(
            f'{{"name": "{spec.name}", "shape": {list(spec.shape)}, '
            f'"datatype": "{"BOOL" if spec.dtype == "bool" else "FP32"}", "data": {data}}}'
        )
    body = '{"inputs": [' + ",".join(tensors) + "]}"
    return body.replace('"data": [0', f'"data": [{first_value}', 1).encode()


def test_oip_huge_integer_literals_and_unicode_digits_are_400s(client, tiny_predictor):
    path = "/v2/models/macformer-tiny/infer"
    response = client.post(path, content=_infer_body(tiny_predictor, "1" + "0" * 320))
    assert response.status_code == 400 and "inputs.0.data" in _loc(response, 400)
    assert "too large" in response.json()["error"]
    for digit in ("²", "¹", "³"):
        response = client.post(
            path, content=_infer_body(tiny_predictor, "0"), headers={"Inference-Header-Content-Length": digit.encode("latin-1")}
        )
        assert "header.inference-header-content-length" in _loc(response, 400)
    assert client.post(path, content=_infer_body(tiny_predictor, "0")).status_code == 200


def test_a_server_error_is_counted_in_metrics(client, scene, tiny_predictor, monkeypatch):
    def broken(inputs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(tiny_predictor, "run_inputs", broken)
    response = _post(client, {"scenario": scene})
    assert response.status_code == 500 and "internal error" in response.json()["error"]
    monkeypatch.undo()
    metrics = client.get("/metrics").text
    assert 'macformer_http_requests_total{method="POST",route="/v1/predict",status="500"} 1.0' in metrics


def test_an_empty_token_is_refused_and_an_empty_bearer_is_not_a_token(tiny_predictor, scene, monkeypatch):
    with pytest.raises(ValidationError, match="MACFORMER_TOKEN is set but empty"):
        Settings(token="")
    monkeypatch.setenv("MACFORMER_TOKEN", "  ")
    with pytest.raises(ValidationError, match="set but empty"):
        Settings()
    monkeypatch.delenv("MACFORMER_TOKEN")
    with TestClient(create_app(Settings(token="secret"), predictor=tiny_predictor)) as c:
        for header in ({}, {"Authorization": "Bearer"}, {"Authorization": "Bearer "}, {"Authorization": "Bearer wrong"}):
            assert c.post("/v1/predict", json={"scenario": scene}, headers=header).status_code == 401, header
        assert c.post("/v1/predict", json={"scenario": scene}, headers={"Authorization": "Bearer secret"}).status_code == 200
