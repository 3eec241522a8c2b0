"""The GPU benchmark's machinery, on this CPU machine: engines that cannot run are recorded, not fatal."""

import numpy as np
import pytest

from conftest import AV2_FIXTURE, SHARED_DATA
from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.batching import pack_batches

pytest.importorskip("torch")
gpu = pytest.importorskip("macformer.benchmarks.gpu")


@pytest.fixture(scope="module")
def scene_inputs():
    return pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0].graph_inputs()


def test_an_onnxruntime_engine_is_timed_and_compared(tiny_onnx, scene_inputs):
    import onnxruntime as ort

    reference = ort.InferenceSession(str(tiny_onnx), providers=["CPUExecutionProvider"]).run(None, scene_inputs)[0]
    result = gpu.measure_onnxruntime(tiny_onnx, [("CPUExecutionProvider", {})], scene_inputs, reference + 0.25, runs=2)
    assert result["status"] == "ok" and result["providers"] == ["CPUExecutionProvider"]
    assert 0 < result["p50_ms"] <= result["p99_ms"]
    assert result["max_trajectory_difference_m"] == pytest.approx(0.25, abs=1e-5)


def test_a_missing_provider_is_recorded_with_its_reason(tiny_onnx, scene_inputs):
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    engines = gpu.onnxruntime_engines(tiny_onnx, tiny_onnx, tiny_onnx.parent)
    assert set(engines) == {f"onnxruntime_{p}_{d}" for p in ("cuda", "tensorrt") for d in ("fp32", "fp16")}
    result = gpu.measure_onnxruntime(*engines["onnxruntime_tensorrt_fp16"], scene_inputs, np.zeros(1), runs=1)
    assert result["status"].startswith("unavailable: TensorrtExecutionProvider is not in this onnxruntime build")


def test_failures_and_a_spent_budget_do_not_stop_the_run():
    import time

    def broken():
        raise RuntimeError("TensorRT could not build an engine")

    assert gpu._guarded(broken, time.monotonic() + 60) == {"status": "failed: RuntimeError: TensorRT could not build an engine"}
    assert gpu._guarded(lambda: {"status": "ok"}, time.monotonic() - 1)["status"] == "skipped: the time budget was spent"


def test_mtos_ablation_variants_share_one_budget_and_differ_only_in_their_losses():
    import argparse

    from macformer.benchmarks import mtos_ablation
    from macformer.model.train import build_parser

    args = argparse.Namespace(data=["train-a", "train-b"], runs_dir="runs/mtos", epochs=0.2129, precision="bf16", cache="cache")
    parsed = {variant: vars(build_parser().parse_args(mtos_ablation.train_command(variant, args)[4:])) for variant in mtos_ablation.VARIANTS}
    switches = ("out", "no_couple_loss", "no_capture_loss")
    recipe = {key: value for key, value in parsed["full"].items() if key not in switches}
    for variant, values in parsed.items():
        assert {key: value for key, value in values.items() if key not in switches} == recipe
        assert values["out"] == f"runs/mtos/{variant}"
    assert recipe["epochs"] == 0.2129 and recipe["seed"] == 0 and recipe["data"] == ["train-a", "train-b"]
    assert [(v["no_couple_loss"], v["no_capture_loss"]) for v in parsed.values()] == [(False, False), (True, False), (False, True), (True, True)]
    other_seed = vars(build_parser().parse_args(mtos_ablation.train_command("no-both", args, seed=1)[4:]))
    assert other_seed["seed"] == 1 and other_seed["out"] == "runs/mtos/no-both-seed1"
    assert {k: v for k, v in other_seed.items() if k not in switches + ("seed",)} == {k: v for k, v in recipe.items() if k != "seed"}


def test_mtos_ablation_means_each_variant_over_its_seeds():
    from macformer.benchmarks import mtos_ablation

    runs = [(variant, seed) for seed in (0, 1) for variant in mtos_ablation.VARIANTS]
    names = [f"{variant} seed {seed}" for variant, seed in runs]
    rows = {name: {"minADE6": 1.0, "minFDE6": 2.0 + k, "MR6": 0.5} for k, name in enumerate(names)}
    means = mtos_ablation.mean_over_seeds({"set": {"results": rows}}, names, runs)["set"]
    assert means["full"]["minFDE6"] == 4.0 and means["full"]["minFDE6_spread"] == 4.0  # runs 0 and 4
    assert means["no-both"]["minFDE6"] == 7.0 and means["no-both"]["MR6"] == 0.5


def test_speed_changes_times_every_model_on_every_scene(tiny_onnx, tmp_path, monkeypatch):
    import json
    import sys

    from macformer.benchmarks import speed_changes

    out = tmp_path / "speed.json"
    monkeypatch.setattr(sys, "argv", ["speed_changes", "--models", f"a={tiny_onnx}", f"b={tiny_onnx}", "--runs", "2", "--threads", "1",
                                      "--every-rewrite", "b", "--checkpoint", str(tiny_onnx.parent / "tiny.pt"),
                                      "--torch-projected-references", "--json", str(out)])
    monkeypatch.setenv("LD_PRELOAD", "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2")  # only read, to be recorded
    speed_changes.main()
    report = json.loads(out.read_text())
    assert report["every_rewrite"] == ["b"] and report["cpu_disabled_optimizers"] == ["SkipLayerNormFusion"]
    assert report["allocator"] == "jemalloc"
    assert set(report["scenes"]) == {"av2-fixture", "ngsim-dense"}
    for rows in report["scenes"].values():
        assert set(rows) == {"a", "b", "torch_eager", "torch_eager_projected_references"} and rows["a"]["p50_over_first"] == 1.0
        assert rows["b"]["p50_ms"] > 0 and rows["b"]["p50_over_first"] > 0
        # the same file with other graph rewrites, the export and both PyTorch computations of the
        # reference extractor: the same trajectories
        for name in ("b", "torch_eager", "torch_eager_projected_references"):
            assert rows[name]["max_trajectory_difference_m"] < 1e-3, name


def test_the_targets_benchmark_keeps_the_call_and_moves_only_the_mask():
    from macformer.benchmarks import targets

    batch = targets.scene_with_every_slot_a_target(AV2_FIXTURE)
    occupied = batch.track_index >= 0
    np.testing.assert_array_equal(batch.is_target, occupied)
    assert occupied.sum() > 8
    default = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))[0]
    np.testing.assert_array_equal(batch.track_index, default.track_index)  # the same slots as the default call
    inputs = targets.with_targets(batch, 3)
    assert inputs["target_mask"].sum() == 3 and inputs["target_mask"][:3].all()
    np.testing.assert_array_equal(inputs["agent_history"], batch.agent_history)
    assert targets.with_targets(batch, 32)["target_mask"].sum() == occupied.sum()


def test_profile_gives_kernel_time_by_operator_type(tiny_onnx, tmp_path):
    import json

    from macformer.benchmarks import profile

    out = tmp_path / "profile.json"
    profile.main(["--model", str(tiny_onnx), "--scene", "av2-fixture", "--runs", "2", "--threads", "1", "--json", str(out)])
    report = json.loads(out.read_text())
    by_op = report["ms_per_call_by_op_type"]
    assert {"MultiHeadAttention", "Gemm"} <= set(by_op) and all(ms > 0 for ms in by_op.values())
    assert list(by_op.values()) == sorted(by_op.values(), reverse=True)
    assert report["kernel_ms_per_call"] == pytest.approx(sum(by_op.values()))
    assert len(report["call_ms"]) == 2 and report["kernel_ms_per_call"] < 1.5 * max(report["call_ms"])


def test_distance_to_lane_centerlines_is_exact():
    from macformer.benchmarks.realism import distance_to_segments

    segments = np.array([[[0.0, 0.0], [10.0, 0.0]], [[10.0, 0.0], [10.0, 10.0]]])  # an L-shaped centerline
    points = np.array([[5.0, 0.3], [10.4, 5.0], [-3.0, 4.0], [12.0, 12.0]])
    np.testing.assert_allclose(distance_to_segments(points, segments), [0.3, 0.4, 5.0, np.hypot(2, 2)])
    assert np.isinf(distance_to_segments(points, np.zeros((0, 2, 2)))).all()


def _quarter_turn(radius: float, side: float, steps: int = 50, speed: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """A car at `speed` m/s: straight on along +x until x = 0 (step 19), then a quarter circle of `radius` about
    (0, side * 15), side +1 left, -1 right; positions [steps, 2] and headings [steps]."""
    travel = speed * 0.1 * (np.arange(steps) - 19)  # [steps] m past x = 0
    angle = np.clip(travel, 0, None) / radius  # [steps] rad turned
    x = np.where(travel < 0, travel, radius * np.sin(angle))
    y = side * np.where(travel < 0, 15 - radius, 15 - radius * np.cos(angle))
    return np.stack([x, y], -1), side * angle


def test_realism_measures_how_far_turning_cars_drive_inside_a_junction_lanes_arc():
    """A junction lane turns left on a quarter circle of 15 m, its mirror image right; one car on each turns on a
    circle of 14 m, 1 m inside the lane's arc (it cuts the corner), and a third drives straight on: both turning cars
    are 1 m from their junction lane and 1 m inward, on either side; the straight one is not a turning car."""
    from macformer.benchmarks.realism import centerline_pieces, junction_turn_offsets
    from macformer.data.scenario import LaneMap, LaneSegment

    arc = np.linspace(0, np.pi / 2, 46)
    none = np.zeros((0, 3))
    lanes = [LaneSegment(1, np.array([[-40.0, 0, 0], [0, 0, 0]]), none, none)]
    for lane_id, side in ((2, 1.0), (3, -1.0)):  # left and right turn lanes from the end of lane 1
        lanes.append(LaneSegment(lane_id, np.stack([15 * np.sin(arc), side * (15 - 15 * np.cos(arc)), 0 * arc], -1),
                                 none, none, is_intersection=True))
    pieces, in_junction = centerline_pieces(LaneMap({lane.id: lane for lane in lanes}))
    assert in_junction.sum() == 90 and len(pieces) == 91
    (left, left_heading), (right, right_heading) = _quarter_turn(14.0, 1.0), _quarter_turn(14.0, -1.0)
    straight = np.stack([np.linspace(-30, 0, 50), np.zeros(50)], -1)
    position = np.stack([left, right, straight])  # [3, 50, 2]
    heading = np.stack([left_heading, right_heading, np.zeros(50)])
    distance, inward = junction_turn_offsets(position, heading, np.full((3, 50), 5.0), 19, pieces, in_junction)
    np.testing.assert_allclose(distance[:2], 1.0, atol=0.01)  # the chords of the 2-degree polyline lie within 1 cm
    np.testing.assert_allclose(inward[:2], 1.0, atol=0.01)
    assert np.isnan(distance[2]) and np.isnan(inward[2])
    # Driving the lane's own arc: no offset either way.
    on_lane, on_heading = _quarter_turn(15.0, 1.0)
    distance, inward = junction_turn_offsets(on_lane[None], on_heading[None], np.full((1, 50), 5.0), 19, pieces, in_junction)
    assert distance[0] == pytest.approx(0.0, abs=0.01) and inward[0] == pytest.approx(0.0, abs=0.01)


def test_realism_counts_standing_vehicles_that_start():
    from synthetic import realism_statistics

    from macformer.benchmarks.realism import summarize

    # four vehicles: two stand and stay, one stands and starts (2 m), one drives
    stats = realism_statistics(4, speed_mps=[0.0, 0.3, 0.1, 12.0], travel_m=[0.05, 0.9, 2.0, 36.0], lateral_m=np.full(4, 0.2))
    summary = summarize(stats)
    assert summary["standing_share"] == 0.75
    assert summary["standing_that_start_share"] == pytest.approx(1 / 3)
    assert summarize(stats | {"speed_mps": np.full(4, 10.0)})["standing_that_start_share"] is None


def test_realism_keeps_the_sign_of_speed_changes(tmp_path):
    """One car speeds up, one brakes: the speed gain and constant velocity's along-track error keep their signs."""
    from synthetic import make_scenario

    from macformer.benchmarks.realism import agent_statistics, summarize
    from macformer.data.av2 import write_scenario

    t = np.arange(50) * 0.1  # AV1: 20 observed steps, 30 future ones
    accelerates = 10.0 * t + 0.5 * np.maximum(t - 1.9, 0) ** 2  # 10 m/s, then +1 m/s^2 from the prediction time
    brakes = 10.0 * t - 0.5 * np.maximum(t - 1.9, 0) ** 2
    positions = np.stack([np.stack([x, np.full(50, y)], -1) for x, y in ((accelerates, 0.0), (brakes, 20.0))])  # [2, 50, 2]
    write_scenario(make_scenario(positions, num_observed=20), tmp_path)
    stats = agent_statistics(tmp_path, history=20, future=30, limit=1)
    np.testing.assert_allclose(stats["speed_change_mps"], [3.0, -3.0], atol=0.1)  # 1 m/s^2 over 3 s
    # a t^2 / 2 = 4.5 m: constant velocity ends behind the faster car and ahead of the braking one
    np.testing.assert_allclose(stats["cv_along_m"], [-4.5, 4.5], atol=0.1)
    summary = summarize(stats)
    assert summary["mean_speed_gain_3s_by_speed_mps"]["8-11"] == pytest.approx(0.0, abs=0.05)
    assert summary["speed_change_3s_mps"]["p50"] == pytest.approx(3.0, abs=0.1)  # the magnitude, as before
    assert summarize({k: v[:1] for k, v in stats.items()})["cv_ahead_along_3s_moving_m"]["mean"] == pytest.approx(-4.5, abs=0.1)


def test_realism_compares_sets_side_by_side(tmp_path):
    import json

    from macformer.benchmarks import realism

    out = tmp_path / "realism.json"
    realism.main(["real=" + str(SHARED_DATA / "ngsim" / "val"), "fixture=" + str(AV2_FIXTURE.parent), "--limit", "2",
                  "--json", str(out)])
    sets = json.loads(out.read_text())["sets"]
    assert set(sets) == {"real", "fixture"}
    real = sets["real"]
    assert real["agents"] > 20 and 0 <= real["standing_share"] <= 1
    assert 0 < real["lateral_offset_moving_m"]["p50"] < 2 and real["jitter_m"]["p50"] < 0.05
    # Lankershim's first two windows hold cars turning through a junction, within a lane's width of its lanes
    assert real["junction_turning_vehicles"] > 0 and 0 < real["junction_lane_offset_turning_m"]["p50"] < 3.5
    assert sets["fixture"]["junction_turning_vehicles"] == 0 and sets["fixture"]["junction_inward_turning_m"] is None
    with pytest.raises(SystemExit):
        realism.main(["no-equals-sign", "--json", str(out)])


def test_the_least_risk_top_mode_is_the_one_least_far_from_the_mixture():
    """Two modes that end 0.2 m apart split 0.6 of the probability; a third, far off, holds 0.4 and is the head's top:
    the least-risk choice is one of the pair, and the wrapper only swaps which probability each mode carries."""
    from macformer.benchmarks.top_mode import LeastRiskTop, least_risk_mode
    from macformer.data.prediction import Prediction

    steps = np.linspace(0.1, 1.0, 30)[:, None]
    trajectories = np.stack([steps * [30.0, 0.0], steps * [30.0, 0.2], steps * [20.0, 10.0]])  # [3, 30, 2]
    probabilities = np.array([0.3, 0.3, 0.4])
    assert least_risk_mode(trajectories, probabilities) in (0, 1)
    assert least_risk_mode(trajectories, np.array([0.05, 0.05, 0.9])) == 2  # a mode that holds most of it stays first

    class Fixed:
        name, num_modes = "fixed", 3

        def predict(self, window, targets):
            return {t: Prediction(trajectories, probabilities) for t in targets}

    ranked = LeastRiskTop(Fixed()).predict(None, ["a"])["a"]
    assert ranked.trajectories is trajectories
    assert int(np.argmax(ranked.probabilities)) in (0, 1) and sorted(ranked.probabilities) == sorted(probabilities)
    assert probabilities.tolist() == [0.3, 0.3, 0.4]  # the model's own answer is not changed in place


def test_a_probability_ensemble_averages_the_heads_and_refuses_members_of_other_networks():
    """Two heads over the same modes: the ensemble keeps the trajectories and averages p; a member whose
    trajectories differ (another network, not another head) is refused with both names."""
    from macformer.benchmarks.ranking_ensemble import ProbabilityEnsemble
    from macformer.data.prediction import Prediction

    steps = np.linspace(0.1, 1.0, 30)[:, None]
    trajectories = np.stack([steps * [30.0, 0.0], steps * [30.0, 3.0], steps * [0.0, 0.0]])  # [3, 30, 2]

    class Head:
        num_modes = 3

        def __init__(self, name, probabilities, shift=0.0):
            self.name, self.probabilities, self.shift = name, np.array(probabilities), shift

        def predict(self, window, targets):
            return {t: Prediction(trajectories + self.shift, self.probabilities) for t in targets}

    window = type("Window", (), {"scenario_id": "s"})()
    ensemble = ProbabilityEnsemble([Head("a", [0.5, 0.1, 0.4]), Head("b", [0.1, 0.7, 0.2])], "ensemble:a+b")
    mean = ensemble.predict(window, ["t"])["t"]
    np.testing.assert_array_equal(mean.trajectories, trajectories)
    np.testing.assert_allclose(mean.probabilities, [0.3, 0.4, 0.3])  # neither member's top mode (0 and 1) by itself
    with pytest.raises(SystemExit, match="c predicts other trajectories than a"):
        ProbabilityEnsemble([Head("a", [0.5, 0.1, 0.4]), Head("c", [0.1, 0.7, 0.2], shift=0.5)], "ensemble:a+c").predict(window, ["t"])
    with pytest.raises(SystemExit, match="at least two members"):
        ProbabilityEnsemble([Head("a", [1.0, 0.0, 0.0])], "ensemble:a")


def test_a_mixture_of_predictors_pools_their_modes_with_weight_one_over_c():
    """Two predictors' modes pooled with p / 2 and reduced to K = 3 (model/mixture.reduce_modes): b's [31, 0.5] absorbs
    a's [30, 0], and the two lightest, beyond every kept mode, are dropped."""
    from macformer.benchmarks.ranking_ensemble import MixtureEnsemble
    from macformer.data.prediction import Prediction

    steps = np.linspace(0.1, 1.0, 30)[:, None]
    ends = lambda *xy: np.stack([steps * e for e in xy])  # [M, 30, 2] straight paths to the endpoints
    a = Prediction(ends([30.0, 0.0], [30.0, 6.0], [0.0, 0.0]), np.array([0.5, 0.32, 0.18]))
    b = Prediction(ends([31.0, 0.5], [20.0, 0.0], [30.0, -6.0]), np.array([0.6, 0.28, 0.12]))

    class Component:
        num_modes = 3

        def __init__(self, name, prediction):
            self.name, self.prediction = name, prediction

        def predict(self, window, targets):
            return {t: self.prediction for t in targets}

    window = type("Window", (), {"scenario_id": "s"})()
    mixture = MixtureEnsemble([Component("a", a), Component("b", b)], "mixture:a;b").predict(window, ["t"])["t"]
    np.testing.assert_allclose(mixture.trajectories[:, -1], [[31.0, 0.5], [30.0, 6.0], [20.0, 0.0]])
    np.testing.assert_allclose(mixture.probabilities, np.array([0.55, 0.16, 0.14]) / 0.85, rtol=1e-6)
    with pytest.raises(SystemExit, match="at least two components"):
        MixtureEnsemble([Component("a", a)], "mixture:a")