"""Speed changes side by side: several exported ONNX files (and PyTorch eager) on the same scenes, in one run.

    python -m macformer.benchmarks.speed_changes --models before=old.onnx after=runtime/models/macformer-s-av1.onnx \
        [--every-rewrite before] [--checkpoint model/checkpoints/macformer-s-av1.pt] [--threads 2] [--runs 5]

Each model runs the latency benchmark's scenes (a sparse AV2 scene and a dense NGSIM one).
Calls are interleaved round by round (every engine once, then again), so that a slow
patch of this shared machine hits every engine alike; p50/p99 per engine and scene, and
each model's p50 over the first one's. Writes benchmarks/results/speed_changes.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from macformer.benchmarks import SCENES, environment
from macformer.data import cut_window, read_scenario
from macformer.runtime.batching import pack_batches
from macformer.runtime.latency import summarize
from macformer.runtime.predictor import CPU_DISABLED_OPTIMIZERS, Predictor

RESULTS = Path(__file__).resolve().parent / "results"


def torch_engine(checkpoint: str, threads: int):
    """PyTorch eager on the checkpoint: inputs dict -> outputs."""
    import torch

    from macformer.export.onnx_export import GraphModule
    from macformer.model.checkpoint import load_checkpoint

    torch.set_num_threads(threads)
    graph = GraphModule(load_checkpoint(checkpoint)[0]).eval()

    def run(inputs: dict):
        with torch.no_grad():
            return graph(*(torch.from_numpy(x) for x in inputs.values()))

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, metavar="LABEL=PATH", help="ONNX files, the baseline first")
    parser.add_argument("--every-rewrite", nargs="+", default=[], metavar="LABEL",
                        help="run these models with all of onnxruntime's graph rewrites (the predictor leaves some out on CPU)")
    parser.add_argument("--checkpoint", help="also time PyTorch eager on this checkpoint")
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
    protocol = next(iter(predictors.values())).protocol
    report = {"threads": args.threads, "runs": args.runs, "models": models, "every_rewrite": args.every_rewrite,
              "cpu_disabled_optimizers": list(CPU_DISABLED_OPTIMIZERS), "scenes": {}, **environment("speed_changes")}
    baseline = next(iter(engines))
    for scene, path in SCENES.items():
        inputs = pack_batches(cut_window(read_scenario(path), protocol))[0].graph_inputs()
        seconds = {name: [] for name in engines}
        for run in engines.values():  # warm-up
            run(inputs)
        for _ in range(args.runs):
            for name, run in engines.items():
                start = time.perf_counter()
                run(inputs)
                seconds[name].append(time.perf_counter() - start)
        rows = {name: summarize(values) for name, values in seconds.items()}
        for row in rows.values():
            row["p50_over_first"] = row["p50_ms"] / rows[baseline]["p50_ms"]
        report["scenes"][scene] = rows
        for name, row in rows.items():
            print(f"{scene:12s} {name:24s} p50 {row['p50_ms']:9.1f} ms  x{row['p50_over_first']:.3f}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
