"""ONNX export (validated like Optimum), the Triton layout, and the torch-free runtime."""

import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from test_packaging import BLOCK_TORCH

from macformer.data import AV1, cut_window, read_scenario
from macformer.runtime.array_io import read_arrays, write_arrays
from macformer.runtime.contract import input_specs, output_specs
from macformer.runtime.packing import pack_batches

from conftest import AV2_FIXTURE, NGSIM_VAL

torch = pytest.importorskip("torch")


def test_export_passes_validation(tiny_export):
    _, report = tiny_export
    assert report.passed, report.checks
    assert any("check_model(full_check=True)" in c for c in report.checks)
    assert report.max_difference["trajectories"] <= 1e-4 and report.max_difference["probabilities"] <= 1e-4
    assert len(report.sha256) == 64


def test_attention_is_exported_as_fused_kernels(tiny_export):
    """Every attention over projected keys is one com.microsoft.MultiHeadAttention: no [N, H, Lq, Lk]
    logits in the graph. The reference extractor's cross attention reads the raw segments
    (Attention.few_queries); its logits [N, K H, M] are small, and it has the one other Softmax."""
    import onnx

    _, report = tiny_export
    nodes = onnx.load(str(report.path)).graph.node
    fused = [node for node in nodes if node.op_type == "MultiHeadAttention"]
    assert {node.domain for node in fused} == {"com.microsoft"}
    # agent temporal + social, map social, bilateral (both ways), reference self, coupled motion
    assert len(fused) == 7
    assert sum(node.op_type == "Softmax" for node in nodes) == 2  # the reference cross attention and the mode probabilities


def test_convolutions_read_and_write_channels_last(tiny_export):
    """Both MSN convolutions take a channels-last view (Transpose [0, 3, 1, 2]) and give one back:
    onnxruntime's NCHWc kernels read and write that layout directly, with no transposes left."""
    import onnx

    _, report = tiny_export
    nodes = onnx.load(str(report.path)).graph.node
    producer = {out: node for node in nodes for out in node.output}
    consumers = {}
    for node in nodes:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    convolutions = [node for node in nodes if node.op_type == "Conv"]
    assert len(convolutions) == 2  # topology gate over points, motion gate over time
    for conv in convolutions:
        source = producer[conv.input[0]]
        assert source.op_type == "Transpose" and list(source.attribute[0].ints) == [0, 3, 1, 2]
        (relu,) = consumers[conv.output[0]]
        assert relu.op_type == "Relu"
        (sink,) = consumers[relu.output[0]]
        assert sink.op_type == "Transpose" and list(sink.attribute[0].ints) == [0, 2, 3, 1]


def test_metadata_is_embedded(tiny_export):
    import onnx

    _, report = tiny_export
    meta = {p.key: p.value for p in onnx.load(str(report.path)).metadata_props}
    assert meta["macformer.protocol"] == "av1" and meta["macformer.history"] == "20" and meta["macformer.future"] == "30"
    assert meta["macformer.num_modes"] == "6" and meta["macformer.dim"] == "16"
    assert '"dir_cos"' in meta["macformer.point_attributes"] and meta["macformer.weights_sha256"] == report.sha256


def test_triton_config_matches_the_graph(tiny_export):
    import onnxruntime as ort

    root, report = tiny_export
    config = (root / "repo" / "macformer" / "config.pbtxt").read_text()
    assert "max_batch_size: 0" in config and 'platform: "onnxruntime_onnx"' in config
    declared = {
        name: [int(d) for d in dims.split(",")]
        for name, dims in re.findall(r'name: "(\w+)"\s+data_type: \w+\s+dims: \[ ([\d, ]+) \]', config)
    }
    session = ort.InferenceSession(str(report.path))
    graph = {t.name: list(t.shape) for t in (*session.get_inputs(), *session.get_outputs())}
    assert declared == graph
    assert report.path == root / "repo" / "macformer" / "1" / "model.onnx"


def test_predictor_predicts_without_torch(tiny_export, tmp_path):
    _, report = tiny_export
    code = BLOCK_TORCH + (
        "from macformer.runtime.predictor import Predictor\n"
        "from macformer.data import read_scenario\n"
        f"p = Predictor({str(report.path)!r}, threads=1)\n"
        f"r = p.predict(read_scenario({str(AV2_FIXTURE)!r}))\n"
        "assert 'torch' not in sys.modules\n"
        "pred = r.predictions['138951']\n"
        "assert pred.trajectories.shape == (6, 30, 2) and abs(pred.probabilities.sum() - 1) < 1e-5\n"
        "print(sorted(r.timings_ms))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "inference" in result.stdout


def test_predictor_matches_pytorch_in_world_frame(tiny_export):
    from macformer.export.onnx_export import GraphModule
    from macformer.model.checkpoint import load_checkpoint
    from macformer.runtime.predictor import Predictor

    root, report = tiny_export
    predictor = Predictor(report.path)
    scenario = read_scenario(AV2_FIXTURE)
    result = predictor.predict(scenario, targets=["138951"])
    (batch,) = pack_batches(cut_window(scenario, AV1), targets=["138951"])
    graph = GraphModule(load_checkpoint(root / "tiny.pt")[0])
    with torch.no_grad():
        trajectories, _ = graph(*(torch.from_numpy(x) for x in batch.graph_inputs().values()))
    np.testing.assert_allclose(
        result.predictions["138951"].trajectories, trajectories[0].double().numpy() + batch.origin, atol=1e-3
    )


@pytest.mark.parametrize("scene", ["av2-fixture", "ngsim-dense"])
def test_targets_alone_get_their_answers_of_the_full_call(tiny_export, scene):
    """target_mask: each target's outputs are those of the all-targets call; other rows are zeros."""
    import onnxruntime as ort

    _, report = tiny_export
    path = AV2_FIXTURE if scene == "av2-fixture" else NGSIM_VAL / "ngsim-lankershim-1_2_t-1-1432-000"
    window = cut_window(read_scenario(path), AV1)
    occupied = [window.tracks.ids[i] for i in pack_batches(window)[0].track_index if i >= 0]
    (batch,) = pack_batches(window, targets=occupied)  # every occupied slot a target
    assert batch.is_target.sum() == len(occupied) >= 2
    session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    full = session.run(None, batch.graph_inputs())
    assert np.abs(full[0][: len(occupied)]).sum(axis=(1, 2, 3)).min() > 0  # every target answered
    for chosen in ([0], [1], [0, len(occupied) - 1], list(range(0, len(occupied), 3))):
        mask = np.zeros(32, bool)
        mask[chosen] = True
        subset = session.run(None, {**batch.graph_inputs(), "target_mask": mask})
        for got, expected in zip(subset, full):
            np.testing.assert_allclose(got[mask], expected[mask], atol=1e-5)
            assert not got[~mask].any()
    nothing = session.run(None, {**batch.graph_inputs(), "target_mask": np.zeros(32, bool)})
    assert not any(out.any() for out in nothing)


def test_predictor_computes_only_the_targets_asked_for(tiny_export):
    """A focal-only request gets the focal row of the call that predicts its whole packed scene."""
    from macformer.runtime.predictor import Predictor

    _, report = tiny_export
    predictor = Predictor(report.path)
    scenario = read_scenario(NGSIM_VAL / "ngsim-lankershim-1_2_t-1-1432-000")
    focal = scenario.focal_track_id
    alone = predictor.predict(scenario, targets=[focal])
    assert set(alone.predictions) == {focal}
    (batch,) = pack_batches(cut_window(scenario, AV1), targets=[focal])
    assert batch.is_target.sum() == 1 and (batch.track_index >= 0).sum() > 20  # context agents, not predicted
    trajectories, probabilities = predictor.run_inputs({**batch.graph_inputs(), "target_mask": batch.track_index >= 0})
    np.testing.assert_allclose(alone.predictions[focal].trajectories, trajectories[0] + batch.origin, atol=1e-4)
    np.testing.assert_allclose(alone.predictions[focal].probabilities, probabilities[0], atol=1e-5)


def test_more_than_32_targets(tiny_export):
    from macformer.runtime.predictor import Predictor

    _, report = tiny_export
    scenario = read_scenario(sorted(NGSIM_VAL.iterdir())[0])
    window = cut_window(scenario, AV1)
    observed = [t for i, t in enumerate(window.tracks.ids) if window.tracks.valid[i, :20].any()]
    assert len(observed) > 32
    result = Predictor(report.path).predict(scenario, targets=observed)
    assert result.batches == -(-len(observed) // 32)
    assert set(result.predictions) == set(observed)


def test_bad_model_files_are_refused(tiny_export, tmp_path):
    import onnx

    from macformer.runtime.predictor import ModelError, Predictor

    _, report = tiny_export
    (tmp_path / "junk.onnx").write_bytes(b"\x00not onnx")
    with pytest.raises(ModelError, match="cannot load"):
        Predictor(tmp_path / "junk.onnx")
    model = onnx.load(str(report.path))
    weights = max(model.graph.initializer, key=lambda t: len(t.raw_data))
    raw = bytearray(weights.raw_data)
    raw[0] ^= 0xFF
    weights.raw_data = bytes(raw)
    onnx.save(model, str(tmp_path / "tampered.onnx"))
    with pytest.raises(ModelError, match="sha256"):
        Predictor(tmp_path / "tampered.onnx")
    older = onnx.load(str(report.path))
    next(p for p in older.metadata_props if p.key == "macformer.format").value = "macformer-onnx/1"
    onnx.save(older, str(tmp_path / "older.onnx"))
    with pytest.raises(ModelError, match="contract macformer-onnx/1.*target_mask.*re-export.*macformer export --checkpoint"):
        Predictor(tmp_path / "older.onnx")
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "plain.onnx"))
    with pytest.raises(ModelError, match="not a MacFormer export"):
        Predictor(tmp_path / "plain.onnx")


def test_unavailable_provider_falls_back_with_a_message(tiny_export):
    from macformer.runtime.predictor import Predictor

    _, report = tiny_export
    with pytest.warns(RuntimeWarning, match="CUDAExecutionProvider is not available"):
        predictor = Predictor(report.path, provider="cuda")
    assert predictor.providers[0] == "CPUExecutionProvider" and "running on CPUExecutionProvider" in predictor.fallback


def test_predict_and_bench_commands(tiny_export, tmp_path):
    _, report = tiny_export
    out, plot = tmp_path / "p.json", tmp_path / "p.png"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "macformer",
            "predict",
            str(AV2_FIXTURE),
            "--model",
            str(report.path),
            "--out",
            str(out),
            "--plot",
            str(plot),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    import json

    document = json.loads(out.read_text())
    assert document["future_times_s"][-1] == 3.0 and len(document["predictions"]) == 2
    assert np.array(document["predictions"][0]["trajectories"]).shape == (6, 30, 2) and plot.stat().st_size > 10_000
    bench = subprocess.run(
        [
            sys.executable,
            "-m",
            "macformer",
            "bench",
            "--model",
            str(report.path),
            "--runs",
            "3",
            "--threads",
            "1",
            "--json",
            str(tmp_path / "b.json"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bench.returncode == 0, bench.stderr
    measured = json.loads((tmp_path / "b.json").read_text())["onnxruntime"]
    assert measured["inference"]["runs"] == 3 and measured["inference"]["p50_ms"] > 0


def test_array_files_round_trip(tmp_path):
    (batch,) = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))
    write_arrays(tmp_path, batch.graph_inputs())
    back = read_arrays(tmp_path)
    for spec in input_specs(AV1):
        spec.check(back[spec.name])
        np.testing.assert_array_equal(back[spec.name], batch.graph_inputs()[spec.name])


def test_node_example_runs_as_written_and_matches_python(tmp_path):
    """The bash block of examples/README.md, as written, from the root of a copy of the repository that links
    to this one (so node_modules and the arrays land in tmp_path, not in the checkout): Node's outputs of the
    bundled model equal onnxruntime-python's."""
    import onnxruntime as ort

    from macformer.runtime.predictor import BUNDLED_MODEL

    from conftest import REPO

    if not shutil.which("node") or not shutil.which("npm"):
        pytest.skip("Node.js or npm is not installed: the Node example cannot run here")
    if not (REPO / ".venv" / "bin" / "python").is_file():
        pytest.skip("the example calls the README set-up's .venv/bin/python, which this checkout does not have")
    readme = (REPO / "examples" / "README.md").read_text()
    (block,) = re.findall(r"## Node.js.*?```bash\n(.*?)```", readme, re.S)
    root = tmp_path / "repository"  # the block's relative paths: .venv, runtime/ and ../shared from the root
    shutil.copytree(
        REPO / "examples" / "node", root / "examples" / "node", ignore=shutil.ignore_patterns("node_modules", "in", "out")
    )
    for name in (".venv", "runtime"):
        (root / name).symlink_to(REPO / name)
    (tmp_path / "shared").symlink_to(REPO.parent / "shared")
    out = root / "examples" / "node" / "out"
    run = subprocess.run(["bash", "-e", "-c", block], cwd=root, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "wrote trajectories [32, 6, 30, 2], probabilities [32, 6]" in run.stdout
    from_node = read_arrays(out)
    inputs = read_arrays(root / "examples" / "node" / "in")
    (batch,) = pack_batches(cut_window(read_scenario(AV2_FIXTURE), AV1))
    for name, value in batch.graph_inputs().items():
        np.testing.assert_array_equal(inputs[name], value, err_msg=name)
    from_python = ort.InferenceSession(str(BUNDLED_MODEL)).run(None, batch.graph_inputs())
    for spec, python_values in zip(output_specs(AV1, 6), from_python):
        assert from_node[spec.name].shape == spec.shape
        np.testing.assert_allclose(from_node[spec.name], python_values, atol=1e-4)


def test_int8_and_fp16_variants_keep_the_contract(tiny_export, tmp_path):
    import onnx

    from macformer.export.variants import calibration_inputs, convert_fp16, quantize_int8, quantize_int8_static
    from macformer.runtime.predictor import Predictor

    _, report = tiny_export
    scenario = read_scenario(AV2_FIXTURE)
    reference = Predictor(report.path).predict(scenario).predictions["138951"].trajectories
    static = lambda source, target: quantize_int8_static(source, target, calibration_inputs([AV2_FIXTURE.parent, NGSIM_VAL], 3))  # noqa: E731
    for make, variant in ((quantize_int8, "int8-dynamic"), (static, "int8-static-qdq"), (convert_fp16, "fp16")):
        path = make(report.path, tmp_path / f"{variant}.onnx")
        predictor = Predictor(path)  # checks the contract and the recomputed sha256
        assert predictor.metadata["macformer.variant"] == variant
        trajectories = predictor.predict(scenario).predictions["138951"].trajectories
        assert trajectories.shape == reference.shape and np.isfinite(trajectories).all()
        if variant == "int8-static-qdq":  # weights and activations quantised, in QDQ form; its accuracy is
            # measured on the trained model (benchmarks/quantization.py): this random one is no guide
            ops = {node.op_type for node in onnx.load(str(path)).graph.node}
            assert {"QuantizeLinear", "DequantizeLinear"} <= ops
        else:  # bounds for a broken graph, not rounding, on outputs of up to 1.5 km (random weights): fp16 moved
            # them 0.012 m; int8's rounding depends on the CPU's kernels (0.65 m on an AVX2-only CPU without VNNI)
            bound = 1.0 if variant == "int8-dynamic" else 0.1
            assert np.abs(trajectories - reference).max() < bound, variant
