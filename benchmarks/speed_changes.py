"""Speed changes side by side: several exported ONNX files (and PyTorch eager) on the same scenes, in one run.

    python -m macformer.benchmarks.speed_changes --models before=old.onnx after=runtime/models/macformer-s-av1.onnx \
        [--every-rewrite before] [--checkpoint model/checkpoints/macformer-s-av1.pt [--torch-projected-references]] \
        [--threads 2] [--runs 5]

Each model runs the latency benchmark's scenes (a sparse AV2 scene and a dense NGSIM one).
Calls are interleaved round by round (every engine once, then again), so that a slow
patch of this shared machine hits every engine alike, in a new random order each round (with
a fixed order, the engine after a large one ran 25 % slower on the sparse scene). Reports
p50/p99 per engine and scene, each model's p50 over the first one's, and the largest difference
of its trajectories from the first one's (the changes are meant to be exact). Writes benchmarks/results/speed_changes.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from macformer.benchmarks import SCENES, environment
from macformer.data import cut_window, read_scenario
from macformer.runtime.batching import pack_batches
from macformer.runtime.latency import summarize
from macformer.runtime.predictor import CPU_DISABLED_OPTIMIZERS, Predictor

RESULTS = Path(__file__).resolve().parent / "results"


def torch_engine(checkpoint: str, threads: int, projected_references: bool = False):
    """PyTorch eager on the checkpoint: inputs dict -> outputs. projected_references: the reference
    extractor's cross attention projects every segment (as before it read them unprojected)."""
    import torch

    from macformer.export.onnx_export import GraphModule
    from macformer.model.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    model = load_checkpoint(checkpoint)[0]
    if projected_references:
        model.reference_cross.attention.few_queries = False
    graph = GraphModule(model).eval()

    def run(inputs: dict):
        with torch.no_grad():
            return [output.numpy() for output in graph(*(torch.from_numpy(x) for x in inputs.values()))]

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, metavar="LABEL=PATH", help="ONNX files, the baseline first")
    parser.add_argument("--every-rewrite", nargs="+", default=[], metavar="LABEL",
                        help="run these models with all of onnxruntime's graph rewrites (the predictor leaves some out on CPU)")
    parser.add_argument("--checkpoint", help="also time PyTorch eager on this checkpoint")
    parser.add_argument("--torch-projected-references", action="store_true",
                        help="also time PyTorch eager with the reference extractor projecting every segment")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--json", default=str(RESULTS / "speed_changes.json"))
    args = parser.parse_args()
    models = dict(spec.partition("=")[::2] for spec in args.models)  # label -> path
    predictors = {label: Predictor(path, threads=args.threads, warmup=1, disabled_optimizers=() if label in args.every_rewrite else None)
                  for label, path in models.items()}
    engines = {label: predictor.run_inputs for label, predictor in predictors.items()}
    if args.checkpoint:
        engines["torch_eager"] = torch_engine(args.checkpoint, args.threads)
        if args.torch_projected_references:
            engines["torch_eager_projected_references"] = torch_engine(args.checkpoint, args.threads, projected_references=True)
    protocol = next(iter(predictors.values())).protocol
    report = {"threads": args.threads, "runs": args.runs, "models": models, "every_rewrite": args.every_rewrite,
              "cpu_disabled_optimizers": list(CPU_DISABLED_OPTIMIZERS), "scenes": {}, **environment("speed_changes")}
    baseline = next(iter(engines))
    rng = np.random.default_rng(0)
    for scene, path in SCENES.items():
        inputs = pack_batches(cut_window(read_scenario(path), protocol))[0].graph_inputs()
        seconds = {name: [] for name in engines}
        trajectories = {name: run(inputs)[0] for name, run in engines.items()}  # also the warm-up
        for _ in range(args.runs):
            for name in rng.permutation(list(engines)):
                start = time.perf_counter()
                engines[name](inputs)
                seconds[name].append(time.perf_counter() - start)
        rows = {name: summarize(values) for name, values in seconds.items()}
        for name, row in rows.items():
            row["p50_over_first"] = row["p50_ms"] / rows[baseline]["p50_ms"]
            row["max_trajectory_difference_m"] = float(abs(trajectories[name] - trajectories[baseline]).max())
        report["scenes"][scene] = rows
        for name, row in rows.items():
            print(f"{scene:12s} {name:34s} p50 {row['p50_ms']:9.1f} ms  x{row['p50_over_first']:.3f}  "
                  f"max difference {row['max_trajectory_difference_m']:.2e} m")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
