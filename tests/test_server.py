"""The HTTP service in-process (TestClient): every endpoint, the map cache, auth, limits, errors, OIP v2."""

import json

import numpy as np
import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from macformer.data import AV1, cut_window, read_scenario, scenario_to_dict  # noqa: E402  # noqa: E402
from macformer.runtime.packing import pack_batches  # noqa: E402
from macformer.server.app import create_app  # noqa: E402
from macformer.server.settings import Settings  # noqa: E402

from conftest import AV2_FIXTURE  # noqa: E402


@pytest.fixture(scope="module")
def scenario_doc():
    return scenario_to_dict(read_scenario(AV2_FIXTURE))


def _client(tiny_predictor, **settings):
    return TestClient(create_app(Settings(**settings), predictor=tiny_predictor))


@pytest.fixture(scope="module")
def client(tiny_predictor):
    with _client(tiny_predictor) as c:
        yield c


def _assert_error(response, status, loc=None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "detail"} and body["error"]
    if loc is not None:
        assert loc in [d["loc"] for d in body["detail"]], body
    return body


def test_health_and_readiness(tiny_predictor):
    app = create_app(Settings(), predictor=tiny_predictor)
    outside = TestClient(app)  # lifespan not run: the model is not loaded
    assert outside.get("/v2/health/live").json() == {"live": True}
    _assert_error(outside.get("/v2/health/ready"), 503)
    with TestClient(app) as c:
        assert c.get("/v2/health/ready").json() == {"ready": True}


def test_predict_matches_the_runtime(client, tiny_predictor, scenario_doc):
    response = client.post("/v1/predict", json={"scenario": scenario_doc})
    assert response.status_code == 200, response.text
    body = response.json()
    expected = tiny_predictor.predict(read_scenario(AV2_FIXTURE))
    assert [p["track_id"] for p in body["predictions"]] == list(expected.predictions)
    for entry in body["predictions"]:
        reference = expected.predictions[entry["track_id"]]
        np.testing.assert_allclose(entry["trajectories"], reference.trajectories, atol=2e-3)
        np.testing.assert_allclose(entry["probabilities"], reference.probabilities, atol=2e-6)
        assert np.isclose(sum(entry["probabilities"]), 1.0, atol=1e-4)
    assert body["future_times_s"][0] == 0.1 and len(body["future_times_s"]) == 30
    assert body["model"] == {
        "name": "macformer-tiny",
        "version": tiny_predictor.metadata["macformer.model_version"],
        "protocol": "av1",
    }
    assert body["prediction_step"] == scenario_doc["num_observed"] - 1
    assert set(body["timings_ms"]) == {"preprocess", "queue", "inference", "postprocess", "total"}
    assert body["timings_ms"]["total"] >= body["timings_ms"]["inference"] > 0


def test_more_than_32_targets_and_an_earlier_prediction_time(client, ngsim_val_dirs):
    doc = scenario_to_dict(read_scenario(ngsim_val_dirs[0]))  # 42 agents
    step = doc["num_observed"] - 5
    observed = [t["id"] for t in doc["tracks"] if any(step - 19 <= s <= step for s in t["timesteps"])]
    assert len(observed) > 32
    response = client.post("/v1/predict", json={"scenario": doc, "targets": observed, "current_step": step})
    assert response.status_code == 200, response.text
    body = response.json()
    assert [p["track_id"] for p in body["predictions"]] == observed
    assert body["graph_calls"] == 2 and body["prediction_step"] == step


def test_poor_input_still_gets_a_prediction(client):
    one_frame = {
        "num_timesteps": 1,
        "num_observed": 1,
        "tracks": [{"id": "a", "timesteps": [0], "x": [5.0], "y": [1.0], "heading": [0.3], "vx": [4.0], "vy": [1.0]}],
    }
    response = client.post("/v1/predict", json={"scenario": one_frame})  # one frame of history, no map at all
    assert response.status_code == 200, response.text
    (prediction,) = response.json()["predictions"]
    assert np.isfinite(prediction["trajectories"]).all()


def test_map_cache_put_get_predict_delete(client, scenario_doc):
    lanes = scenario_doc["lanes"]
    created = client.put("/v1/maps/fixture-map", json={"lanes": lanes})
    assert created.status_code == 201, created.text
    assert created.json()["lanes"] == len(lanes) and created.json()["segments"] >= len(lanes)
    assert client.put("/v1/maps/fixture-map", json={"lanes": lanes}).status_code == 200  # replaced
    assert client.get("/v1/maps/fixture-map").json()["map_id"] == "fixture-map"
    assert "fixture-map" in [m["map_id"] for m in client.get("/v1/maps").json()["maps"]]

    inline = client.post("/v1/predict", json={"scenario": scenario_doc}).json()
    agents_only = {**scenario_doc, "lanes": []}
    by_id = client.post("/v1/predict", json={"scenario": agents_only, "map_id": "fixture-map"})
    assert by_id.status_code == 200, by_id.text
    for a, b in zip(inline["predictions"], by_id.json()["predictions"]):
        np.testing.assert_allclose(a["trajectories"], b["trajectories"], atol=2e-3)

    _assert_error(client.post("/v1/predict", json={"scenario": scenario_doc, "map_id": "fixture-map"}), 422, "scenario.lanes")
    assert client.delete("/v1/maps/fixture-map").status_code == 204
    _assert_error(client.get("/v1/maps/fixture-map"), 404, "map_id")
    _assert_error(client.delete("/v1/maps/fixture-map"), 404)
    _assert_error(client.post("/v1/predict", json={"scenario": agents_only, "map_id": "fixture-map"}), 404, "map_id")
    _assert_error(client.put("/v1/maps/bad id!", json={"lanes": []}), 422)
    for lane_id in (2**63, -(2**63) - 1, 10**30):  # past int64 (AV2 ids are int64): a 422 naming the field, never a 500
        _assert_error(
            client.put("/v1/maps/m", json={"lanes": [{"id": lane_id, "centerline": [[0, 0], [5, 0]]}]}), 422, "lanes.0.id"
        )
        big = {**scenario_doc, "lanes": [{"id": lane_id, "centerline": [[0, 0], [5, 0]]}]}
        _assert_error(client.post("/v1/predict", json={"scenario": big}), 422, "scenario.lanes.0.id")


def test_map_cache_evicts_the_least_recently_used(tiny_predictor, scenario_doc):
    lanes = [
        dict(lane, predecessors=[], successors=[], left_neighbor_id=None, right_neighbor_id=None)
        for lane in scenario_doc["lanes"][:5]
    ]  # a few lanes, without references to the others
    with _client(tiny_predictor, max_maps=2) as c:
        for name in ("a", "b"):
            assert c.put(f"/v1/maps/{name}", json={"lanes": lanes}).status_code == 201
        assert c.get("/v1/maps/a").status_code == 200  # a is now the most recently used
        assert c.put("/v1/maps/c", json={"lanes": lanes}).status_code == 201
        assert [m["map_id"] for m in c.get("/v1/maps").json()["maps"]] == ["a", "c"]
    with _client(tiny_predictor, max_map_cache_bytes=1000) as c:
        _assert_error(c.put("/v1/maps/big", json={"lanes": scenario_doc["lanes"]}), 413)


def test_bearer_token(tiny_predictor, scenario_doc):
    with _client(tiny_predictor, token="s3cret") as c:
        _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc}), 401, "header.authorization")
        assert c.get("/v1/model", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/metrics").status_code == 401
        assert c.get("/v2/models/macformer-tiny").status_code == 401
        assert c.get("/v2/health/ready").status_code == 200  # health stays open for probes
        assert c.get("/openapi.json").status_code == 401 and c.get("/docs").status_code == 401  # the docs too
        assert c.post("/v1/predict", content=b"{not json").status_code == 401  # the token comes before the body
        good = {"Authorization": "Bearer s3cret"}
        assert c.post("/v1/predict", json={"scenario": scenario_doc}, headers=good).status_code == 200
        assert c.get("/openapi.json", headers=good).json()["info"]["title"] and c.get("/docs", headers=good).status_code == 200
    with _client(tiny_predictor, token="s3cret", public_docs=True) as c:  # the API's description opened by a setting
        assert c.get("/openapi.json").status_code == 200 and c.get("/docs").status_code == 200
        assert c.get("/v1/model").status_code == 401 and c.post("/v1/predict", json={"scenario": scenario_doc}).status_code == 401


def test_limits_and_bad_input_name_the_field(tiny_predictor, scenario_doc):
    few = {
        **scenario_doc,
        "lanes": [
            dict(lane, predecessors=[], successors=[], left_neighbor_id=None, right_neighbor_id=None)
            for lane in scenario_doc["lanes"][:10]
        ],
    }
    body_limit = len(json.dumps({"scenario": few})) + 1000
    assert len(json.dumps({"scenario": scenario_doc})) > body_limit
    with _client(
        tiny_predictor,
        max_body_bytes=body_limit,
        max_agents=10,
        max_lanes=60,
        max_lane_points=50,
        max_targets=3,
        max_timesteps=150,
    ) as c:
        _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc}), 413, "body")
        chunked = iter([json.dumps({"scenario": scenario_doc}).encode()[i : i + 4096] for i in range(0, body_limit * 2, 4096)])
        _assert_error(c.post("/v1/predict", content=chunked, headers={"Content-Type": "application/json"}), 413, "body")
        _assert_error(c.post("/v1/predict", json={"scenario": few}), 422, "scenario.tracks")
        few["tracks"] = scenario_doc["tracks"][:5]
        _assert_error(
            c.post("/v1/predict", json={"scenario": few, "targets": [t["id"] for t in few["tracks"]][:4]}), 422, "targets"
        )
        now = [t for t in scenario_doc["tracks"] if few["num_observed"] - 1 in t["timesteps"]][:5]  # observed at the current step
        scored = {**few, "drivable_areas": [], "tracks": [dict(t, category=max(t["category"], 2)) for t in now]}  # 5 by default
        refused = _assert_error(c.post("/v1/predict", json={"scenario": scored}), 422, "targets")
        assert "predicts 5 agents" in refused["error"] and "MACFORMER_MAX_TARGETS=3" in refused["error"]
        assert c.post("/v1/predict", json={"scenario": scored, "targets": [now[0]["id"]]}).status_code == 200
        _assert_error(c.post("/v1/predict", json={"scenario": {**few, "num_timesteps": 151}}), 422, "scenario.num_timesteps")
        long_lane = {**few["lanes"][0], "centerline": [[float(i), 0.0] for i in range(60)]}
        _assert_error(c.post("/v1/predict", json={"scenario": {**few, "lanes": [long_lane]}}), 422, "scenario.lanes.0.centerline")
        huge = {
            **few,
            "lanes": [dict(few["lanes"][0], centerline=[[0.0, 0.0], [0.0, 6e5]])],
        }  # 600 km: a million resampled points
        _assert_error(c.post("/v1/predict", json={"scenario": huge}), 422, "scenario.lanes.0.centerline")
        many = [dict(few["lanes"][0], id=i) for i in range(61)]
        _assert_error(c.put("/v1/maps/m", json={"lanes": many}), 422, "lanes")
    with _client(tiny_predictor) as c:
        broken = json.loads(json.dumps(scenario_doc))
        broken["tracks"][3]["x"][2] = float("nan")
        response = c.post("/v1/predict", content=json.dumps({"scenario": broken}), headers={"Content-Type": "application/json"})
        _assert_error(response, 422, "scenario.tracks.3.x.2")
        broken["tracks"][3]["x"][2] = 1e300  # finite, but it would overflow float32 features
        _assert_error(c.post("/v1/predict", json={"scenario": broken}), 422, "scenario.tracks.3.x.2")
        broken["tracks"][3]["x"][2] = 0.0
        broken["tracks"][1]["vy"][0] = -5e4
        _assert_error(c.post("/v1/predict", json={"scenario": broken}), 422, "scenario.tracks.1.vy.0")
        unknown = _assert_error(
            c.post("/v1/predict", json={"scenario": scenario_doc, "targets": ["no-such-track"]}), 422, "targets"
        )
        assert "'no-such-track' is not a track" in unknown["error"]
        late = {
            "id": "late",
            "timesteps": [60, 61],
            "x": [0.0, 1.0],
            "y": [0.0, 0.0],
            "heading": [0.0, 0.0],
            "vx": [10.0, 10.0],
            "vy": [0.0, 0.0],
        }  # seen only after the prediction time
        with_late = {**scenario_doc, "tracks": scenario_doc["tracks"] + [late]}
        future_only = _assert_error(c.post("/v1/predict", json={"scenario": with_late, "targets": ["late"]}), 422, "targets")
        assert "'late' has no observed step" in future_only["error"]
        _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc, "current_step": 10_000}), 422, "current_step")
        _assert_error(c.post("/v1/predict", content=b"{not json", headers={"Content-Type": "application/json"}), 422, "body")
        truncated = _assert_error(
            c.post("/v1/predict", content=b'{"scenario": {"tracks": ', headers={"Content-Type": "application/json"}), 422, "body"
        )  # the location is the body, the offset is in the message
        assert truncated["error"] == "body: not valid JSON at character 24: Expecting value"
        _assert_error(c.post("/v2/models/macformer-tiny/infer", content=b'{"inputs": ['), 422, "body")
        undecodable = {
            b'{"scenario": "\xff\xfe"}': "not valid UTF-8",
            b"[" * 5000 + b"]" * 5000: "nested too deeply",
            b'{"scenario": ' + b"9" * 5000 + b"}": "digits",
        }
        for content, reason in undecodable.items():
            body = _assert_error(
                c.post("/v1/predict", content=content, headers={"Content-Type": "application/json"}), 422, "body"
            )
            assert reason in body["error"], body
        _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc, "surprise": 1}), 422, "surprise")
        far = {**scenario_doc, "drivable_areas": [{"id": 1, "points": [[0, 0], [1e308, 0], [0, 5]]}]}
        _assert_error(c.post("/v1/predict", json={"scenario": far}), 422, "scenario.drivable_areas.0.points.1")
        crossing = {**scenario_doc, "pedestrian_crossings": [{"id": 1, "edge1": [[0, 0], [5, 0]], "edge2": [[0, 3], [False, 3]]}]}
        _assert_error(c.post("/v1/predict", json={"scenario": crossing}), 422, "scenario.pedestrian_crossings.0.edge2.1.0")
        _assert_error(c.get("/v1/nothing-here"), 404)
        options = c.options("/v1/maps/m")  # every route's methods on the path, not only the first route's
        assert options.status_code == 204 and options.headers["allow"] == "DELETE, GET, OPTIONS, PUT"
        wrong = c.post("/v1/maps/m", json={})
        _assert_error(wrong, 405)
        assert wrong.headers["allow"] == "DELETE, GET, OPTIONS, PUT" and "POST is not allowed" in wrong.json()["error"]


def test_a_request_that_outlives_its_timeout_gets_504(tiny_predictor, scenario_doc, av2_scenario):
    tensors = [
        {"name": k, "shape": list(v.shape), "datatype": "BOOL" if v.dtype == bool else "FP32", "data": v.ravel().tolist()}
        for k, v in pack_batches(cut_window(av2_scenario, AV1))[0].graph_inputs().items()
    ]
    with _client(tiny_predictor, request_timeout_s=1e-4) as c:
        _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc}), 504)
        _assert_error(c.post("/v2/models/macformer-tiny/infer", json={"inputs": tensors}), 504)  # one admission path
        assert c.get("/v2/health/ready").status_code == 200  # and the server keeps going


def test_model_metadata(client, tiny_predictor):
    body = client.get("/v1/model").json()
    assert body["name"] == "macformer-tiny" and body["protocol"] == "av1" and body["num_modes"] == 6
    assert body["path"] == "macformer-tiny.onnx"  # no server folders in answers
    assert {i["name"]: i["shape"] for i in body["inputs"]}["lane_points"] == [512, 31, 15]
    assert body["metadata"]["macformer.weights_sha256"] == tiny_predictor.metadata["macformer.weights_sha256"]
    assert isinstance(body["metadata"]["macformer.training"], dict) and isinstance(body["metadata"]["macformer.config"], dict)


def test_open_inference_protocol_v2(client, tiny_predictor, av2_scenario):
    assert client.get("/v2").json()["name"] == "macformer"
    meta = client.get("/v2/models/macformer-tiny").json()
    assert meta["platform"] == "onnxruntime_onnx"
    assert {t["name"]: (t["datatype"], t["shape"]) for t in meta["inputs"]} == {
        "agent_history": ("FP32", [32, 20, 5]),
        "agent_valid": ("BOOL", [32, 20]),
        "lane_points": ("FP32", [512, 31, 15]),
        "lane_valid": ("BOOL", [512, 31]),
        "target_mask": ("BOOL", [32]),
    }
    assert {t["name"]: t["shape"] for t in meta["outputs"]} == {"trajectories": [32, 6, 30, 2], "probabilities": [32, 6]}
    assert client.get("/v2/models/macformer-tiny/ready").json()["ready"] is True
    _assert_error(client.get("/v2/models/other"), 404, "model_name")

    batch = pack_batches(cut_window(av2_scenario, AV1))[0]
    tensors = [
        {"name": k, "shape": list(v.shape), "datatype": "BOOL" if v.dtype == bool else "FP32", "data": v.ravel().tolist()}
        for k, v in batch.graph_inputs().items()
    ]
    response = client.post("/v2/models/macformer-tiny/infer", json={"id": "r1", "inputs": tensors})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["id"] == "r1" and body["model_name"] == "macformer-tiny"
    expected = dict(zip(["trajectories", "probabilities"], tiny_predictor.run_inputs(batch.graph_inputs())))
    for output in body["outputs"]:
        np.testing.assert_allclose(np.reshape(output["data"], output["shape"]), expected[output["name"]], atol=1e-5)
    only = client.post("/v2/models/macformer-tiny/infer", json={"inputs": tensors, "outputs": [{"name": "probabilities"}]}).json()
    assert [o["name"] for o in only["outputs"]] == ["probabilities"]

    wrong_shape = [dict(t, shape=[16, 40, 5]) if t["name"] == "agent_history" else t for t in tensors]
    _assert_error(client.post("/v2/models/macformer-tiny/infer", json={"inputs": wrong_shape}), 400, "inputs.0.shape")
    _assert_error(client.post("/v2/models/macformer-tiny/infer", json={"inputs": tensors[:3]}), 400, "inputs")
    wrong_type = [dict(t, datatype="FP32") if t["name"] == "agent_valid" else t for t in tensors]
    _assert_error(client.post("/v2/models/macformer-tiny/infer", json={"inputs": wrong_type}), 400, "inputs.1.datatype")
    _assert_error(client.post("/v2/models/macformer-tiny/infer", json={"inputs": tensors, "outputs": [{"name": "x"}]}), 400)
    named = client.post("/v2/models/macformer-tiny/infer", json={"model_name": "macformer-tiny", "inputs": tensors})
    assert named.status_code == 200, named.text  # the KServe SDK names the model in the body too
    _assert_error(
        client.post("/v2/models/macformer-tiny/infer", json={"model_name": "other", "inputs": tensors}), 400, "model_name"
    )


def test_metrics_count_requests_and_batches(client, scenario_doc):
    client.post("/v1/predict", json={"scenario": scenario_doc})
    text = client.get("/metrics").text
    assert 'macformer_http_requests_total{method="POST",route="/v1/predict",status="200"}' in text
    assert "macformer_graph_calls_total" in text and "macformer_batch_fill_ratio_bucket" in text
    assert 'macformer_stage_seconds_count{stage="inference"}' in text and "macformer_queue_depth" in text


def test_a_failing_graph_call_fails_only_its_request(tiny_predictor, scenario_doc, monkeypatch):
    calls = {"n": 0}
    original = tiny_predictor.run_inputs

    def flaky(inputs):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("simulated onnxruntime failure")
        return original(inputs)

    app = create_app(Settings(), predictor=tiny_predictor)
    with TestClient(app, raise_server_exceptions=False) as c:
        monkeypatch.setattr(tiny_predictor, "run_inputs", flaky)
        failed = _assert_error(c.post("/v1/predict", json={"scenario": scenario_doc}), 500)
        assert "RuntimeError" in failed["error"]
        assert c.post("/v1/predict", json={"scenario": scenario_doc}).status_code == 200  # the worker lives on


def test_admission_counts_work_and_retry_after_follows_the_backlog(av2_scenario):
    """With 0.1 s per target measured and a 2 s timeout, calls of 10 targets queue until the work in
    front of the next one would outlast the timeout; it is refused at once, told to retry when the backlog is done."""
    import asyncio
    import threading

    from macformer.server.batcher import Batcher, QueueFull
    from macformer.server.metrics import Metrics

    release = threading.Event()

    class BlockedPredictor:  # the first call holds the inference thread, so the others stay queued
        def run_inputs(self, inputs):
            release.wait(30)
            return [np.zeros((32, 6, 30, 2), np.float32), np.zeros((32, 6), np.float32)]

    batch = pack_batches(cut_window(av2_scenario, AV1))[0]
    mask = np.zeros(32, bool)
    mask[:10] = batch.agent_valid.any(-1)[:10]
    assert mask.sum() == 10
    raw = {**batch.graph_inputs(), "target_mask": mask}

    async def run():
        batcher = Batcher(BlockedPredictor(), Metrics(), batching=False, max_wait_ms=0, max_queue=64, timeout_s=2.0)
        await batcher.start()
        try:
            batcher.seconds_per_target = 0.1  # as if measured
            first = batcher.submit(raw=raw)
            await asyncio.sleep(0.2)  # the worker takes it and blocks
            queued = [batcher.submit(raw=raw), batcher.submit(raw=raw)]  # 1 s waiting + 1 s own = the timeout: admitted
            with pytest.raises(QueueFull, match="would outlast the 2 s timeout") as refused:
                batcher.submit(raw=raw)
            assert refused.value.retry_after_s == pytest.approx(2.0)
            release.set()
            await asyncio.wait_for(asyncio.gather(first.future, *(job.future for job in queued)), 30)
        finally:
            release.set()
            await batcher.stop()

    asyncio.run(run())


def test_a_request_whose_client_is_gone_is_dropped_before_its_graph_call(av2_scenario):
    """While one call holds the inference thread, a queued request's client disconnects: it is
    answered 499 (logged, counted) and its graph call never runs; a request still wanted does."""
    import asyncio
    import threading

    from macformer.server.batcher import Batcher
    from macformer.server.maps import MapCache
    from macformer.server.metrics import Metrics
    from macformer.server.service import ApiError, Service
    from macformer.server.streams import StreamStore

    release, calls = threading.Event(), []

    class BlockedPredictor:
        def run_inputs(self, inputs):
            calls.append(int(inputs["target_mask"].sum()))
            release.wait(30)
            return [np.zeros((32, 6, 30, 2), np.float32), np.zeros((32, 6), np.float32)]

    batch = pack_batches(cut_window(av2_scenario, AV1))[0]
    one_target = {**batch.graph_inputs(), "target_mask": np.eye(32, dtype=bool)[0]}
    two_targets = {**batch.graph_inputs(), "target_mask": np.eye(32, dtype=bool)[0] | np.eye(32, dtype=bool)[1]}

    async def run():
        metrics = Metrics()
        batcher = Batcher(BlockedPredictor(), metrics, batching=False, max_wait_ms=0, max_queue=64, timeout_s=30.0)
        service = Service(Settings(), BlockedPredictor(), batcher, MapCache(4, 1 << 20), metrics, StreamStore(4))
        await batcher.start()
        gone, never = asyncio.Event(), asyncio.Event()
        try:
            first = asyncio.create_task(service.infer(raw=one_target))
            await asyncio.sleep(0.2)  # the worker takes it and blocks
            dropped = asyncio.create_task(service.infer(raw=two_targets, client_gone=gone.wait()))
            wanted = asyncio.create_task(service.infer(raw=one_target, client_gone=never.wait()))
            await asyncio.sleep(0.2)
            gone.set()  # the second request's client hangs up while it waits
            with pytest.raises(ApiError) as error:
                await asyncio.wait_for(dropped, 5)
            assert error.value.status == 499
        finally:
            release.set()
        await asyncio.wait_for(asyncio.gather(first, wanted), 30)
        await batcher.stop()
        return metrics

    metrics = asyncio.run(run())
    assert calls == [1, 1]  # the first and the third request's calls; the dropped two-target call never ran
    assert metrics.rejected.labels("disconnected")._value.get() == 1


def test_an_internal_error_is_a_json_500_that_closes_the_connection(tiny_predictor):
    from fastapi.testclient import TestClient

    app = create_app(Settings(), predictor=tiny_predictor)

    @app.get("/v1/broken")
    async def broken():
        raise RuntimeError("a bug")

    with TestClient(app, raise_server_exceptions=False) as c:
        response = c.get("/v1/broken")
    body = _assert_error(response, 500)
    assert "RuntimeError" in body["error"] and response.headers["connection"] == "close"


def test_a_json_body_is_read_as_json_whatever_its_content_type(client, scenario_doc):
    """curl --data sends application/x-www-form-urlencoded, other clients send no Content-Type: the body is JSON."""
    body = json.dumps({"scenario": scenario_doc}).encode()
    labelled = client.post("/v1/predict", content=body, headers={"Content-Type": "application/json"})
    assert labelled.status_code == 200, labelled.text
    for headers in ({}, {"Content-Type": "application/x-www-form-urlencoded"}, {"Content-Type": "text/plain"}):
        response = client.post("/v1/predict", content=body, headers=headers)
        assert response.status_code == 200, (headers, response.text)
        assert response.json()["predictions"] == labelled.json()["predictions"]
    _assert_error(client.post("/v1/predict", content=b"scenario=1", headers={"Content-Type": "text/plain"}), 422, "body")
