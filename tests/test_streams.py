"""Streaming: frames in, predictions out, the history kept by the server (/v1/streams, macformer.runtime.frames)."""

import json

import numpy as np
import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from macformer.data import read_scenario, scenario_to_dict  # noqa: E402
from macformer.runtime.frames import scenario_frames  # noqa: E402
from macformer.server.app import create_app  # noqa: E402
from macformer.server.settings import Settings  # noqa: E402

from conftest import AV2_FIXTURE, NGSIM_VAL  # noqa: E402

DENSE = NGSIM_VAL / "ngsim-lankershim-1_2_t-1-1432-000"


def frames_of(scenario, steps, jitter_s=0.0, seed=0):
    """The scenario's frames (runtime.frames.scenario_frames), their time stamps jittered by up to jitter_s."""
    rng = np.random.default_rng(seed)
    for frame in scenario_frames(scenario, steps):
        yield {**frame, "timestamp_s": round(frame["timestamp_s"] + rng.uniform(-jitter_s, jitter_s), 6)}


@pytest.fixture(scope="module")
def client(tiny_predictor):
    with TestClient(create_app(Settings(max_streams=3), predictor=tiny_predictor)) as c:
        yield c


def _open(client, scenario, **settings) -> str:
    doc = scenario_to_dict(scenario)
    lane_map = {k: doc[k] for k in ("lanes", "drivable_areas", "pedestrian_crossings")}
    response = client.post("/v1/streams", json={"map": lane_map, **settings})
    assert response.status_code == 201, response.text
    assert response.json()["expires_in_s"] > 0
    return response.json()["stream_id"]


def _replay(client, stream_id, frames, targets):
    answer = None
    for k, frame in enumerate(frames):
        last = k == len(frames) - 1
        response = client.post(f"/v1/streams/{stream_id}/frames", json={**frame, "targets": targets, "predict": last})
        assert response.status_code == 200, response.text
        answer = response.json()
    return answer


@pytest.mark.parametrize("source", ["av2", "ngsim-dense"])
def test_a_replayed_scenario_predicts_what_predict_does(client, source):
    """Every observed step as a frame: the prediction at the last one equals /v1/predict on the scenario, to 1e-4 m
    (the NGSIM scene has agents that enter and leave the window)."""
    scenario = read_scenario(AV2_FIXTURE if source == "av2" else DENSE)
    h = scenario.num_observed
    targets = [t for t, c in zip(scenario.tracks.ids, scenario.tracks.categories) if c >= 2]
    targets = [t for t in targets if scenario.tracks.valid[scenario.tracks.index(t), h - 1]][:8]
    stream_id = _open(client, scenario)
    streamed = _replay(client, stream_id, list(frames_of(scenario, range(h))), targets)
    direct = client.post("/v1/predict", json={"scenario": scenario_to_dict(scenario), "targets": targets}).json()
    assert [p["track_id"] for p in streamed["predictions"]] == [p["track_id"] for p in direct["predictions"]] == targets
    for ours, theirs in zip(streamed["predictions"], direct["predictions"]):
        np.testing.assert_allclose(ours["trajectories"], theirs["trajectories"], atol=1e-4)
        np.testing.assert_allclose(ours["probabilities"], theirs["probabilities"], atol=1e-5)
    info = client.get(f"/v1/streams/{stream_id}").json()
    assert info["frames"] == h and info["history_steps"] == 20 and info["last_timestamp_s"] == pytest.approx(0.1 * (h - 1))
    assert client.delete(f"/v1/streams/{stream_id}").status_code == 204
    assert client.get(f"/v1/streams/{stream_id}").status_code == 404


def test_jittered_time_stamps_stay_close_to_the_clean_prediction(client):
    """Frames ±20 ms off the 10 Hz grid are resampled onto it: the endpoints move by less than 0.5 m."""
    scenario = read_scenario(DENSE)
    h, focal = scenario.num_observed, scenario.focal_track_id
    clean = _replay(client, _open(client, scenario), list(frames_of(scenario, range(h))), [focal])
    frames = list(frames_of(scenario, range(h), jitter_s=0.02, seed=3))
    frames[-1]["timestamp_s"] = round(0.1 * (h - 1), 6)  # predicted at the same time
    jittered = _replay(client, _open(client, scenario), frames, [focal])
    ends = [np.array(a["predictions"][0]["trajectories"])[:, -1] for a in (clean, jittered)]
    assert np.abs(ends[0] - ends[1]).max() < 0.5


def test_bad_frames_are_refused_and_change_nothing(client):
    scenario = read_scenario(AV2_FIXTURE)
    frames = list(frames_of(scenario, range(scenario.num_observed)))
    stream_id = _open(client, scenario, targets="named")
    for frame in frames[:10]:
        assert client.post(f"/v1/streams/{stream_id}/frames", json=frame).json()["predictions"] == []  # named: none
    before = client.get(f"/v1/streams/{stream_id}").json()
    stale = client.post(f"/v1/streams/{stream_id}/frames", json=frames[9])
    assert stale.status_code == 409 and "0.9" in stale.json()["error"]
    assert [d["loc"] for d in stale.json()["detail"]] == ["timestamp_s"]
    twice = {**frames[10], "agents": frames[10]["agents"] + frames[10]["agents"][:1]}
    assert client.post(f"/v1/streams/{stream_id}/frames", json=twice).status_code == 422
    malformed = {**frames[10], "agents": [{**frames[10]["agents"][0], "x": "east"}]}
    response = client.post(f"/v1/streams/{stream_id}/frames", json=malformed)
    assert response.status_code == 422 and "agents.0.x" in [d["loc"] for d in response.json()["detail"]]
    unknown = client.post(f"/v1/streams/{stream_id}/frames", json={**frames[10], "targets": ["nobody"]})
    assert unknown.status_code == 422 and unknown.json()["detail"][0]["loc"] == "targets.0"
    assert client.get(f"/v1/streams/{stream_id}").json() == {
        **before,
        "expires_in_s": pytest.approx(before["expires_in_s"], abs=5),
    }
    assert client.post(f"/v1/streams/{stream_id}/frames", json=frames[10]).status_code == 200  # and it goes on


def test_streams_are_bounded_and_unknown_ones_are_404(client):
    scenario = read_scenario(AV2_FIXTURE)
    opened = [_open(client, scenario) for _ in range(3 - len(client.app.state.service.streams))]
    full = client.post("/v1/streams", json={"map": {"lanes": []}})
    assert full.status_code == 503 and int(full.headers["retry-after"]) >= 1
    for stream_id in opened:
        client.delete(f"/v1/streams/{stream_id}")
    assert client.post("/v1/streams/nope/frames", json={"timestamp_s": 0.0, "agents": []}).status_code == 404
    assert client.post("/v1/streams", json={}).status_code == 422
    metrics = client.get("/metrics").text
    assert "macformer_streams " in metrics and 'macformer_stream_frames_total{outcome="refused"}' in metrics


def test_the_websocket_answers_each_frame_in_order_and_errors_keep_it_open(tiny_predictor):
    scenario = read_scenario(AV2_FIXTURE)
    frames = list(frames_of(scenario, range(scenario.num_observed)))
    with TestClient(create_app(Settings(token="secret"), predictor=tiny_predictor)) as c:
        headers = {"Authorization": "Bearer secret"}
        doc = scenario_to_dict(scenario)
        stream_id = c.post("/v1/streams", json={"map": {"lanes": doc["lanes"]}}, headers=headers).json()["stream_id"]
        with c.websocket_connect(f"/v1/streams/{stream_id}/ws") as socket:
            socket.send_text(json.dumps({"token": "secret"}))  # the token as the first message
            socket.send_text(json.dumps(frames[0]))
            first = socket.receive_json()
            assert first["scenario_id"] == stream_id and len(first["predictions"]) == len(frames[0]["agents"])
            socket.send_text(json.dumps(frames[0]))
            assert socket.receive_json()["status"] == 409
            socket.send_text("{not json")
            assert socket.receive_json()["status"] == 422
            socket.send_text(json.dumps({**frames[1], "predict": False}))
            assert socket.receive_json()["predictions"] == []
        with c.websocket_connect(f"/v1/streams/{stream_id}/ws", headers=headers) as socket:
            socket.send_text(json.dumps(frames[2]))
            assert len(socket.receive_json()["predictions"]) == len(frames[2]["agents"])
        with c.websocket_connect(f"/v1/streams/{stream_id}/ws") as socket:
            socket.send_text(json.dumps({"token": "wrong"}))
            with pytest.raises(WebSocketDisconnect) as closed:
                socket.receive_json()
            assert closed.value.code == 1008
