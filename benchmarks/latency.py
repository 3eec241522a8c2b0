"""Latency of the 32-agent graph: onnxruntime (1 and 2 threads) vs PyTorch eager vs int8, in one run.

    python -m macformer.benchmarks.latency [--presets S L] [--protocols av1 av2] [--runs 5] [--ablation]

For each preset and protocol: the shipped checkpoint where there is one (S, AV1), else a
model with random weights (latency does not depend on the weights' values), exported to
ONNX. Every engine runs the same packed real scenes, one sparse (the AV2 fixture) and one
dense (an NGSIM val scene with 32 agents): the graph computes only occupied agent slots and
the segment slots its targets use, so the cost depends on the scene. Reports p50/p99, the
FLOPs the graph does on that scene (matmuls, convolutions and attention, torch's
FlopCounterMode), achieved GFLOP/s and
their share of the machine's GEMM peak, measured in the same run (a large numpy and
onnxruntime MatMul). --ablation adds the paper's context-fusion ablation: bilateral
query vs stack attention (parameters and latency ratio). Writes benchmarks/results/latency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import helper

from macformer import shared_data_dir
from macformer.benchmarks import SCENES, time_call
from macformer.benchmarks.reports import RESULTS_DIR, environment
from macformer.data import cut_window, get_protocol, read_scenario
from macformer.export.onnx_export import GraphModule, export
from macformer.export.variants import quantize_int8
from macformer.model.checkpoint import load_model, save_checkpoint
from macformer.model.config import preset
from macformer.model.macformer import MacFormer, count_parameters
from macformer.runtime.packing import PackedBatch, pack_batches
from macformer.runtime.predictor import Predictor

SHIPPED = Path(__file__).resolve().parents[1] / "model" / "checkpoints" / "macformer-s-av1.pt"
GEMM_SIZE = 2048


def gemm_peak(threads: int) -> dict:
    """GFLOP/s of a large fp32 MatMul in numpy (BLAS) and in onnxruntime, on `threads` threads."""
    n = GEMM_SIZE
    a, b = np.random.default_rng(0).standard_normal((2, n, n), dtype=np.float32)
    flops = 2 * n**3
    numpy_s = time_call(lambda: a @ b, 5)["p50_ms"] / 1e3
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "gemm",
        [helper.make_tensor_value_info(x, onnx.TensorProto.FLOAT, [n, n]) for x in "ab"],
        [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [n, n])],
    )
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(
        helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString(),
        options,
        providers=["CPUExecutionProvider"],
    )
    ort_s = time_call(lambda: session.run(None, {"a": a, "b": b}), 5)["p50_ms"] / 1e3
    return {
        "size": n,
        "numpy_gflops": flops / numpy_s / 1e9,
        "onnxruntime_gflops": flops / ort_s / 1e9,
        "peak_gflops": max(flops / numpy_s, flops / ort_s) / 1e9,
    }


def graph_flops(graph: torch.nn.Module, inputs: tuple) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        graph(*inputs)
    return counter.get_total_flops()


def scene_size(model: MacFormer, batch: PackedBatch) -> dict:
    """What the graph computes for this scene: occupied agent slots, targets, and segment slots used (M <= 128)."""
    tensors = [torch.from_numpy(x)[None] for x in batch.scene_inputs().values()]
    targets = torch.from_numpy(np.flatnonzero(batch.is_target))[None]
    with torch.no_grad():
        segments = model.coupled_inputs(*tensors, targets)["map_valid"].shape[2]
    return {
        "occupied_agent_slots": int(batch.agent_valid.any(-1).sum()),
        "targets": int(batch.is_target.sum()),
        "segment_slots_used": segments,
    }


def measure_model(checkpoint: Path, workdir: Path, batches: dict, runs: int, threads: int, label: str) -> dict:
    """Every engine on every scene in batches (name -> PackedBatch), one export."""
    model, _ = load_model(checkpoint)
    onnx_path = export(checkpoint, workdir / f"{label}.onnx").path
    int8_path = quantize_int8(onnx_path, workdir / f"{label}-int8.onnx")
    graph = GraphModule(model).eval()
    torch.set_num_threads(threads)
    best = f"onnxruntime_{threads}_threads"
    predictors = {
        "onnxruntime_1_thread": Predictor(onnx_path, threads=1, warmup=1),
        best: Predictor(onnx_path, threads=threads, warmup=1),
        f"int8_{threads}_threads": Predictor(int8_path, threads=threads, warmup=1),
    }
    scenes = {}
    for scene, batch in batches.items():
        inputs = batch.graph_inputs()
        tensors = tuple(torch.from_numpy(x) for x in inputs.values())

        def torch_run(tensors=tensors):
            with torch.no_grad():
                graph(*tensors)

        engines = {"torch_eager": time_call(torch_run, runs)}
        for name, predictor in predictors.items():
            engines[name] = time_call(lambda predictor=predictor, inputs=inputs: predictor.run_inputs(inputs), runs)
        flops = graph_flops(graph, tensors)
        scenes[scene] = {
            **scene_size(model, batch),
            "engines": engines,
            "graph_gflop": flops / 1e9,
            "onnxruntime_gflops": flops / (engines[best]["p50_ms"] / 1e3) / 1e9,
            "ratio_onnxruntime_over_torch_p50": engines[best]["p50_ms"] / engines["torch_eager"]["p50_ms"],
            "ratio_int8_over_fp32_p50": engines[f"int8_{threads}_threads"]["p50_ms"] / engines[best]["p50_ms"],
        }
    return {
        "parameters": count_parameters(model),
        "weights": "shipped" if checkpoint == SHIPPED else "random",
        "onnx_mb": onnx_path.stat().st_size / 1e6,
        "scenes": scenes,
    }


def benchmark_checkpoint(name: str, protocol: str, workdir: Path, **changes) -> Path:
    if name == "S" and protocol == "av1" and not changes and SHIPPED.is_file():
        return SHIPPED
    torch.manual_seed(0)
    path = workdir / f"{name}-{protocol}-{'-'.join(f'{k}={v}' for k, v in changes.items()) or 'base'}.pt"
    save_checkpoint(path, MacFormer(preset(name, "paper", protocol=protocol, **changes)))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", choices=("S", "L"), default=["S", "L"])
    parser.add_argument("--protocols", nargs="+", choices=("av1", "av2"), default=["av1", "av2"])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--ablation", action="store_true", help="also bilateral query vs stack attention (S, first protocol)")
    parser.add_argument("--json", default=str(RESULTS_DIR / "latency.json"))
    args = parser.parse_args()
    scenes = {name: read_scenario(path) for name, path in SCENES.items()}
    report = {
        "gemm": gemm_peak(args.threads),
        "models": {},
        "threads": args.threads,
        "runs": args.runs,
        "scenes": {name: str(path.relative_to(shared_data_dir())) for name, path in SCENES.items()},
        **environment("macformer.benchmarks.latency"),
    }
    print(f"GEMM peak: {report['gemm']['peak_gflops']:.1f} GFLOP/s")
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        jobs = [(name, protocol, {}) for name in args.presets for protocol in args.protocols]
        if args.ablation:
            jobs += [
                ("S", args.protocols[0], {"context_fusion": "stack"}),
                ("S", args.protocols[0], {"context_fusion": "bilateral"}),
            ]
        for name, protocol, changes in jobs:
            label = f"{name}-{protocol}" + "".join(f"-{v}" for v in changes.values())
            batches = {scene: pack_batches(cut_window(scenario, get_protocol(protocol)))[0] for scene, scenario in scenes.items()}
            result = measure_model(
                benchmark_checkpoint(name, protocol, workdir, **changes), workdir, batches, args.runs, args.threads, label
            )
            for scene, row in result["scenes"].items():
                row["share_of_gemm_peak"] = row["onnxruntime_gflops"] / report["gemm"]["peak_gflops"]
                print(
                    label,
                    scene,
                    json.dumps({k: v for k, v in row.items() if k != "engines"}),
                    {k: round(v["p50_ms"], 1) for k, v in row["engines"].items()},
                )
            report["models"][label] = result
    if args.ablation:
        protocol = args.protocols[0]
        stack, bilateral = report["models"][f"S-{protocol}-stack"], report["models"][f"S-{protocol}-bilateral"]
        best = f"onnxruntime_{args.threads}_threads"
        report["context_fusion_ablation"] = {"parameters_bilateral_over_stack": bilateral["parameters"] / stack["parameters"]}
        for scene in scenes:
            stack_ms = {k: v["p50_ms"] for k, v in stack["scenes"][scene]["engines"].items()}
            bilateral_ms = {k: v["p50_ms"] for k, v in bilateral["scenes"][scene]["engines"].items()}
            report["context_fusion_ablation"][scene] = {
                "onnxruntime_speedup_bilateral_vs_stack": stack_ms[best] / bilateral_ms[best],
                "torch_speedup_bilateral_vs_stack": stack_ms["torch_eager"] / bilateral_ms["torch_eager"],
            }
        print(json.dumps(report["context_fusion_ablation"]))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
