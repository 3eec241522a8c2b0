"""The shipped MacFormer-S (Argoverse-1 protocol): bundled files, export validation, default use."""

import json
import subprocess
import sys

import numpy as np
import pytest

from macformer.runtime.predictor import BUNDLED_MODEL, Predictor

from conftest import AV2_FIXTURE, NGSIM_VAL, REPO

CHECKPOINT = REPO / "model" / "checkpoints" / "macformer-s-av1.pt"


def test_bundled_files_are_there_and_small():
    assert BUNDLED_MODEL.is_file() and CHECKPOINT.is_file()
    assert BUNDLED_MODEL.stat().st_size < 20e6 and CHECKPOINT.stat().st_size < 10e6


def test_bundled_onnx_loads_and_predicts():
    predictor = Predictor()  # the default is the bundled file; its sha256 and contract are checked
    assert predictor.path == BUNDLED_MODEL and predictor.protocol.name == "av1" and predictor.num_modes == 6
    assert predictor.metadata["macformer.dim"] == "64"
    from macformer.data import read_scenario

    result = predictor.predict(read_scenario(AV2_FIXTURE), targets=["138951"])
    prediction = result.predictions["138951"]
    assert prediction.trajectories.shape == (6, 30, 2) and np.isfinite(prediction.trajectories).all()
    assert prediction.probabilities.sum() == pytest.approx(1.0, abs=1e-5)


def test_cpu_predictor_without_the_skip_layer_norm_fusion_gives_the_same_answers():
    """The CPU predictor leaves out one onnxruntime rewrite (slow at hidden size 64); a session with
    every rewrite must agree with it on a real scene."""
    import onnxruntime as ort

    from macformer.data import cut_window, read_scenario
    from macformer.runtime.packing import pack_batches
    from macformer.runtime.predictor import CPU_DISABLED_OPTIMIZERS

    predictor = Predictor(threads=2, warmup=0)
    assert CPU_DISABLED_OPTIMIZERS and predictor.providers[0] == "CPUExecutionProvider"
    inputs = pack_batches(cut_window(read_scenario(AV2_FIXTURE), predictor.protocol))[0].graph_inputs()
    every_rewrite = ort.InferenceSession(str(BUNDLED_MODEL), providers=["CPUExecutionProvider"])
    for ours, reference in zip(predictor.run_inputs(inputs), every_rewrite.run(None, inputs)):
        np.testing.assert_allclose(ours, reference, atol=1e-4)


def test_bundled_onnx_is_the_export_of_the_bundled_checkpoint():
    import onnx

    from macformer.model.checkpoint import load_model
    from macformer.runtime.predictor import weights_sha256

    model, _ = load_model(CHECKPOINT)  # a network or a mixture of them
    names = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(BUNDLED_MODEL)).graph.initializer}
    state = {f"model.{k}": v for k, v in model.state_dict().items()}  # the export wraps the model as `model`
    shared = [k for k in state if k in names]
    assert len(shared) > 10  # weights keep their parameter names in the dynamo export
    for key in shared:
        np.testing.assert_array_equal(names[key], state[key].numpy(), err_msg=key)
    assert weights_sha256(onnx.load(str(BUNDLED_MODEL))) == Predictor().metadata["macformer.weights_sha256"]


def test_the_bundled_onnx_gives_the_bundled_checkpoints_answers_on_real_scenes():
    """export()'s validation of the file users get, without exporting again (test_export_runtime exports
    this recipe): a change to the model code that the bundled file does not have fails here."""
    from macformer.export.onnx_export import validate

    report = validate(CHECKPOINT, BUNDLED_MODEL, validate_on=[AV2_FIXTURE, sorted(NGSIM_VAL.iterdir())[0]])
    assert report.passed, report.checks
    assert report.max_difference["trajectories"] <= 1e-4 and len(report.checks) == 6


def test_the_published_accuracy_is_the_shipped_models(tmp_path):
    """`macformer eval` without --model evaluates the shipped model; on Lankershim's focal agents it gives the
    figures of benchmarks/results/accuracy.json, from which the tables of the README and the model card are
    written (tests/test_docs_tables.py holds the tables to that file)."""
    out = tmp_path / "eval.json"
    result = subprocess.run(
        [sys.executable, "-m", "macformer", "eval", str(NGSIM_VAL), "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())["results"]
    assert "macformer-s-av1" in results and results["macformer-s-av1"]["agents"] == 36
    assert {"baseline:cv", "baseline:cv6", "baseline:lane"} <= set(results)
    published = json.loads((REPO / "benchmarks" / "results" / "accuracy.json").read_text())
    row = published["sets"]["NGSIM Lankershim val (real), focal agents"]["results"]
    for name in ("macformer-s-av1", "baseline:cv", "baseline:cv6", "baseline:lane"):
        for metric in ("minFDE6", "minFDE1", "MR6", "minADE6"):
            assert results[name][metric] == pytest.approx(row[name][metric], abs=1e-6), (name, metric)
