"""int8 against fp32: accuracy on real validation data and latency, in one run.

    python -m macformer.benchmarks.quantization [--model M.onnx] [--calibration DIR ...] [--runs 5] [--threads 2]

Builds the two int8 variants of an exported model (`export/variants.py`): dynamic (weights
int8, activations quantised per call) and static QDQ (weights per channel, activation ranges
calibrated min/max on `--calibration` scenes: by default the NGSIM US-101 training
recordings, never the validation set). For fp32 and each variant: minFDE6/minFDE1 on NGSIM
Lankershim val (focal and all scored agents; the bar for a variant is minFDE6 within 2 % of fp32),
how far each endpoint moves from fp32's on two real scenes, and the inference p50 of the
all-scored-agents call on those scenes (ratios to fp32 measured side by side).
Writes benchmarks/results/quantization.json.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from macformer import shared_data_dir
from macformer.benchmarks import SCENES, time_call
from macformer.benchmarks.reports import RESULTS_DIR, environment, write_report
from macformer.data import cut_window, read_scenario
from macformer.evaluation.runner import OnnxPredictor, evaluate, scenario_paths
from macformer.export.variants import calibration_inputs, quantize_int8, quantize_int8_static
from macformer.runtime.predictor import Predictor, bundled_model
from macformer.runtime.timing import bench_batch

METRICS = ("minADE6", "minFDE6", "MR6", "minFDE1")


def endpoint_shift_m(expected: dict, variant: Predictor, scenario) -> float:
    """Mean distance between fp32's endpoints (`expected` predictions) and the variant's, over every agent and mode."""
    found = variant.predict(scenario).predictions
    return float(
        np.mean(
            [np.linalg.norm(expected[k].trajectories[:, -1] - found[k].trajectories[:, -1], axis=-1).mean() for k in expected]
        )
    )


def latency(predictor: Predictor, runs: int) -> dict:
    """Inference times of each scene's all-scored-agents call."""
    found = {}
    for name, path in SCENES.items():
        inputs = bench_batch(cut_window(read_scenario(path), predictor.protocol), "scored").graph_inputs()
        found[name] = time_call(lambda: predictor.run_inputs(inputs), runs)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="an exported fp32 .onnx (default: the bundled model)")
    parser.add_argument(
        "--calibration",
        nargs="+",
        default=[str(shared_data_dir() / "ngsim" / "train")],
        help="scenario folders whose scenes calibrate the static variant",
    )
    parser.add_argument(
        "--calibration-scenes", type=int, default=16, help="onnxruntime keeps every scene's activations: memory grows with this"
    )
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", default=str(RESULTS_DIR / "quantization.json"))
    args = parser.parse_args()
    model = Path(args.model) if args.model else bundled_model()
    val = scenario_paths([shared_data_dir() / "ngsim" / "val"])
    report = {
        **environment("macformer.benchmarks.quantization"),
        "model": model.name,
        "threads": args.threads,
        "runs": args.runs,
        "calibration": args.calibration,
        "calibration_scenes": args.calibration_scenes,
        "validation": "ngsim/val (Lankershim)",
        "variants": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        paths = {
            "fp32": model,
            "int8-dynamic": quantize_int8(model, Path(tmp) / "dynamic.onnx"),
            "int8-static-qdq": quantize_int8_static(
                model, Path(tmp) / "static.onnx", calibration_inputs(args.calibration, args.calibration_scenes)
            ),
        }
        scenarios = {scene: read_scenario(path) for scene, path in SCENES.items()}
        expected = None  # fp32's predictions on the two scenes, the first variant's
        for name, path in paths.items():
            evaluated = OnnxPredictor(path, threads=args.threads)
            predictor = evaluated.runtime
            result = {"latency": latency(predictor, args.runs)}
            for agents in ("focal", "scored"):
                metrics = evaluate([evaluated], val, predictor.protocol, agents)["results"][evaluated.name]
                result[agents] = {k: metrics[k] for k in METRICS} | {"agents": metrics["agents"]}
            expected = expected or {scene: predictor.predict(s).predictions for scene, s in scenarios.items()}
            result["endpoint_shift_m"] = {
                scene: endpoint_shift_m(expected[scene], predictor, s) for scene, s in scenarios.items()
            }
            report["variants"][name] = result
            print(name, {a: result[a]["minFDE6"] for a in ("focal", "scored")}, result["endpoint_shift_m"], flush=True)
    fp32 = report["variants"]["fp32"]
    for result in report["variants"].values():
        result["minFDE6_over_fp32"] = {a: result[a]["minFDE6"] / fp32[a]["minFDE6"] for a in ("focal", "scored")}
        result["p50_over_fp32"] = {s: result["latency"][s]["p50_ms"] / fp32["latency"][s]["p50_ms"] for s in SCENES}
        result["within_2_percent"] = all(abs(r - 1) <= 0.02 for r in result["minFDE6_over_fp32"].values())
    write_report(report, args.json)


if __name__ == "__main__":
    main()
