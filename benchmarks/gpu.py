"""GPU latency: onnxruntime's CUDA and TensorRT execution providers, S and L, batch 32, fp32 and fp16.

    python -m macformer.benchmarks.gpu [--presets S L] [--protocol av1] [--runs 20] [--budget-s 420]

One prepared run for a CUDA machine, inside 8 minutes: each preset is exported to ONNX
(the shipped checkpoint for S-AV1, random weights otherwise: latency does not depend on
their values), then timed on
- onnxruntime CUDA, fp32 and fp16 (export/variants.py's fp16 graph: inputs and outputs
  stay fp32, the nearest-segment choice too);
- onnxruntime TensorRT, fp32 and fp16 (`trt_fp16_enable`; nodes TensorRT cannot take,
  such as com.microsoft.MultiHeadAttention, run on the CUDA provider);
- PyTorch CUDA eager, fp32 and fp16 autocast, as the reference beside them.
Every engine runs the same packed real scene (the AV2 fixture). Each result holds p50/p99
(session.run with numpy arrays in and out, so host-device copies are included) and the
largest trajectory difference from PyTorch fp32, in metres. An engine that cannot run here
(provider missing, TensorRT build failed, budget spent) is recorded with its reason instead
of stopping the others. Writes benchmarks/results/gpu.json with the card's name.

Needs onnxruntime-gpu (with TensorRT libraries for that provider) and PyTorch with CUDA.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from macformer import shared_data_dir
from macformer.benchmarks import time_call
from macformer.benchmarks.latency import SHIPPED, benchmark_checkpoint
from macformer.benchmarks.reports import RESULTS_DIR
from macformer.data import cut_window, get_protocol, read_scenario
from macformer.export.onnx_export import GraphModule, export
from macformer.export.variants import convert_fp16
from macformer.model.checkpoint import load_checkpoint
from macformer.runtime.packing import pack_batches


def onnxruntime_engines(onnx_path: Path, fp16_path: Path, cache: Path) -> dict:
    """name -> (model file, providers with options) for each onnxruntime engine."""
    cuda = ("CUDAExecutionProvider", {})
    tensorrt = ("TensorrtExecutionProvider", {"trt_engine_cache_enable": True, "trt_engine_cache_path": str(cache)})
    return {
        "onnxruntime_cuda_fp32": (onnx_path, [cuda]),
        "onnxruntime_cuda_fp16": (fp16_path, [cuda]),
        "onnxruntime_tensorrt_fp32": (onnx_path, [tensorrt, cuda]),
        "onnxruntime_tensorrt_fp16": (onnx_path, [(tensorrt[0], {**tensorrt[1], "trt_fp16_enable": True}), cuda]),
    }


def measure_onnxruntime(path: Path, providers: list, inputs: dict, reference: np.ndarray, runs: int) -> dict:
    wanted = providers[0][0]
    if wanted not in ort.get_available_providers():
        return {"status": f"unavailable: {wanted} is not in this onnxruntime build ({', '.join(ort.get_available_providers())})"}
    started = time.perf_counter()
    session = ort.InferenceSession(str(path), providers=providers)  # TensorRT builds its engine on the first run
    trajectories = session.run(None, inputs)[0]
    result = {"status": "ok", "providers": session.get_providers(), "first_run_s": time.perf_counter() - started}
    result.update(time_call(lambda: session.run(None, inputs), runs))
    result["max_trajectory_difference_m"] = float(np.abs(trajectories - reference).max())
    return result


def measure_torch(graph: GraphModule, inputs: dict, reference: np.ndarray, runs: int, fp16: bool) -> dict:
    if not torch.cuda.is_available():
        return {"status": "unavailable: PyTorch sees no CUDA device"}
    tensors = tuple(torch.from_numpy(x).cuda() for x in inputs.values())
    graph = graph.cuda()

    def run() -> np.ndarray:
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16, enabled=fp16):
            return graph(*tensors)[0].float().cpu().numpy()  # .cpu() waits for the GPU

    result = {"status": "ok", **time_call(run, runs)}
    result["max_trajectory_difference_m"] = float(np.abs(run() - reference).max())
    return result


def measure_preset(name: str, protocol: str, batch, workdir: Path, runs: int, deadline: float) -> dict:
    checkpoint = benchmark_checkpoint(name, protocol, workdir)
    model, _ = load_checkpoint(checkpoint)
    graph = GraphModule(model).eval()
    inputs = batch.graph_inputs()
    with torch.no_grad():
        reference = graph(*(torch.from_numpy(x) for x in inputs.values()))[0].numpy()  # PyTorch fp32 on the CPU
    onnx_path = export(checkpoint, workdir / f"{name}-{protocol}.onnx").path
    fp16_path = convert_fp16(onnx_path, workdir / f"{name}-{protocol}-fp16.onnx")
    engines = {}
    for engine, fp16 in (("torch_cuda_fp32", False), ("torch_cuda_fp16", True)):
        engines[engine] = _guarded(lambda fp16=fp16: measure_torch(graph, inputs, reference, runs, fp16), deadline)
    for engine, (path, providers) in onnxruntime_engines(onnx_path, fp16_path, workdir / "trt-cache").items():
        engines[engine] = _guarded(
            lambda path=path, providers=providers: measure_onnxruntime(path, providers, inputs, reference, runs), deadline
        )
    return {"weights": "shipped" if checkpoint == SHIPPED else "random", "engines": engines}


def _guarded(measure, deadline: float) -> dict:
    """One engine's result, or why it has none; never stops the run."""
    if time.monotonic() > deadline:
        return {"status": "skipped: the time budget was spent"}
    try:
        return measure()
    except Exception as error:  # noqa: BLE001 - a provider that fails to build or run is a result, not a crash
        return {"status": f"failed: {type(error).__name__}: {str(error)[:500]}"}


def device_name() -> str:
    return (
        torch.cuda.get_device_name(0)
        if torch.cuda.is_available()
        else f"no CUDA device ({platform.processor() or platform.machine()})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", choices=("S", "L"), default=["S", "L"])
    parser.add_argument("--protocol", choices=("av1", "av2"), default="av1")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--budget-s", type=float, default=420.0, help="start no new engine after this many seconds")
    parser.add_argument("--json", default=str(RESULTS_DIR / "gpu.json"))
    args = parser.parse_args()
    deadline = time.monotonic() + args.budget_s
    scene = read_scenario(shared_data_dir() / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151")
    batch = pack_batches(cut_window(scene, get_protocol(args.protocol)))[0]
    report = {
        "device": device_name(),
        "onnxruntime": ort.__version__,
        "onnxruntime_providers": ort.get_available_providers(),
        "torch": torch.__version__,
        "runs": args.runs,
        "batch_agents": 32,
        "protocol": args.protocol,
        "models": {},
        "command": "python -m macformer.benchmarks.gpu " + " ".join(sys.argv[1:]),
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            report["models"][f"{name}-{args.protocol}"] = result = measure_preset(
                name, args.protocol, batch, Path(tmp), args.runs, deadline
            )
            for engine, value in result["engines"].items():
                print(
                    f"{name}-{args.protocol} {engine:28s} "
                    + (f"p50 {value['p50_ms']:8.2f} ms" if value["status"] == "ok" else value["status"])
                )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
