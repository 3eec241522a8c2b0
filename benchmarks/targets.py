"""Latency against the number of targets: the graph computes only the slots in target_mask.

    python -m macformer.benchmarks.targets [--presets S L] [--targets 1 2 4 8 16 32] [--runs 3]

For each preset (AV1 protocol; the shipped checkpoint for S, random weights for L, as in
benchmarks/latency.py) and each real scene (the sparse AV2 fixture, the dense NGSIM val
scene), the same packed 32-agent call runs with the first n occupied slots as targets and
the rest as context, on onnxruntime fp32, onnxruntime int8 (dynamic) and PyTorch eager, all
in one run. Reports p50 per engine and n, and each p50 as a share of the all-targets call.
Writes benchmarks/results/targets.json and targets.png.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from macformer.benchmarks import SCENES, time_call
from macformer.benchmarks.latency import benchmark_checkpoint
from macformer.benchmarks.reports import RESULTS_DIR, environment, write_report
from macformer.data import AV1, cut_window, read_scenario
from macformer.export.onnx_export import GraphModule, export
from macformer.export.variants import quantize_int8
from macformer.model.checkpoint import load_model
from macformer.runtime.packing import PackedBatch
from macformer.runtime.predictor import Predictor
from macformer.runtime.timing import bench_batch


def scene_with_every_slot_a_target(path: Path) -> PackedBatch:
    """The scene's default 32-agent call (the same slots) with every occupied slot a target."""
    return bench_batch(cut_window(read_scenario(path), AV1), "all")


def with_targets(batch: PackedBatch, n: int) -> dict[str, np.ndarray]:
    """Graph inputs predicting the first n occupied slots; the others stay as context."""
    mask = np.zeros_like(batch.is_target)
    mask[:n] = True
    return {**batch.graph_inputs(), "target_mask": mask & batch.is_target}


def measure_preset(name: str, workdir: Path, batches: dict[str, PackedBatch], counts: list[int], runs: int, threads: int) -> dict:
    checkpoint = benchmark_checkpoint(name, "av1", workdir)
    onnx_path = export(checkpoint, workdir / f"{name}.onnx").path
    engines = {
        "onnxruntime_fp32": Predictor(onnx_path, threads=threads),
        "onnxruntime_int8": Predictor(quantize_int8(onnx_path, workdir / f"{name}-int8.onnx"), threads=threads),
    }
    graph = GraphModule(load_model(checkpoint)[0]).eval()
    torch.set_num_threads(threads)

    def torch_eager(inputs: dict) -> None:
        with torch.no_grad():
            graph(*(torch.from_numpy(x) for x in inputs.values()))

    runners = {"torch_eager": torch_eager, **{k: p.run_inputs for k, p in engines.items()}}
    scenes = {}
    for scene, batch in batches.items():
        occupied = int(batch.is_target.sum())
        sizes = sorted({min(n, occupied) for n in counts})
        rows = {engine: {} for engine in runners}
        for n in sizes:
            inputs = with_targets(batch, n)
            for engine, run in runners.items():
                rows[engine][n] = time_call(lambda run=run, inputs=inputs: run(inputs), runs)["p50_ms"]
        share = {engine: {n: ms / row[occupied] for n, ms in row.items()} for engine, row in rows.items()}
        scenes[scene] = {"occupied_agent_slots": occupied, "p50_ms": rows, "share_of_all_targets": share}
        print(name, scene, {engine: {n: round(ms) for n, ms in row.items()} for engine, row in rows.items()})
    return {"weights": "shipped" if name == "S" else "random", "scenes": scenes}


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(SCENES)
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.5 * len(scenes), 4), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        for preset, model in report["models"].items():
            for engine, row in model["scenes"][scene]["p50_ms"].items():
                counts = [int(n) for n in row]
                ax.plot(
                    counts, list(row.values()), marker="o", label=f"{preset} {engine}", linestyle="-" if preset == "S" else "--"
                )
        occupied = report["models"][next(iter(report["models"]))]["scenes"][scene]["occupied_agent_slots"]
        ax.set(
            title=f"{scene} ({occupied} occupied agent slots)",
            xlabel="targets in the call",
            ylabel="p50 latency (ms)",
            xscale="log",
            yscale="log",
        )
        ax.set_xticks(counts, [str(n) for n in counts])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"one 32-agent graph call, {report['threads']} threads, {report['machine']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", choices=("S", "L"), default=["S", "L"])
    parser.add_argument("--targets", nargs="+", type=int, default=[1, 2, 4, 8, 16, 32])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", default=str(RESULTS_DIR / "targets.json"))
    args = parser.parse_args()
    batches = {scene: scene_with_every_slot_a_target(path) for scene, path in SCENES.items()}
    report = {**environment("macformer.benchmarks.targets"), "threads": args.threads, "runs": args.runs, "models": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            report["models"][name] = measure_preset(name, Path(tmp), batches, args.targets, args.runs, args.threads)
    write_report(report, args.json, plot)


if __name__ == "__main__":
    main()
