"""Where onnxruntime spends a call: its profiler's kernel time per operator type, on one real scene.

    python -m macformer.benchmarks.profile [--model runtime/models/macformer-s-av1.onnx] [--scene ngsim-dense] [--runs 3]

The graph runs in the runtime's own `Predictor` (its session options and rewrites), on the
scene's all-scored-agents call, once and then `runs` times with onnxruntime's profiler on; the
first call is left out. Reports ms per call for each operator type, largest first, and its share
of the kernel time.
Writes benchmarks/results/profile.json.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
from pathlib import Path

from macformer.benchmarks import SCENES
from macformer.benchmarks.reports import RESULTS_DIR, environment, write_report
from macformer.data import cut_window, read_scenario
from macformer.runtime.packing import pack_batches
from macformer.runtime.predictor import BUNDLED_MODEL, Predictor


def kernel_ms_by_op_type(model: str | Path, scene: Path, runs: int, threads: int) -> tuple[dict[str, float], list[float]]:
    """(ms per call of each operator type, the profiled calls' wall ms), over `runs` profiled calls."""
    with tempfile.TemporaryDirectory() as folder:
        predictor = Predictor(model, threads=threads, warmup=0, profile_prefix=str(Path(folder) / "profile"))
        inputs = pack_batches(cut_window(read_scenario(scene), predictor.protocol))[0].graph_inputs()
        for _ in range(runs + 1):  # the first call (the arena and the kernels' first-call work) is dropped below
            predictor.run_inputs(inputs)
        events = json.loads(Path(predictor.session.end_profiling()).read_text())
    calls = [event for event in events if event.get("name") == "model_run"]
    first_call_end = calls[0]["ts"] + calls[0]["dur"]
    microseconds = collections.Counter()
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time") and event["ts"] >= first_call_end:
            microseconds[event["args"]["op_name"]] += event["dur"]
    return ({op: us / 1e3 / runs for op, us in microseconds.most_common()}, [call["dur"] / 1e3 for call in calls[1:]])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m macformer.benchmarks.profile", description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(BUNDLED_MODEL))
    parser.add_argument("--scene", choices=sorted(SCENES), default="ngsim-dense")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=str(RESULTS_DIR / "profile.json"))
    args = parser.parse_args(argv)
    by_op, calls_ms = kernel_ms_by_op_type(args.model, SCENES[args.scene], args.runs, args.threads)
    kernels = sum(by_op.values())
    for op, ms in list(by_op.items())[:15]:
        print(f"{op:28s} {ms:9.1f} ms per call  {ms / kernels:6.1%}")
    print(f"kernels {kernels:.0f} ms per call; calls took {', '.join(f'{ms:.0f}' for ms in calls_ms)} ms")
    write_report(
        {
            "model": Path(args.model).name,
            "scene": args.scene,
            "runs": args.runs,
            "threads": args.threads,
            "kernel_ms_per_call": kernels,
            "call_ms": calls_ms,
            "ms_per_call_by_op_type": by_op,
            **environment("macformer.benchmarks.profile"),
        },
        args.json,
    )


if __name__ == "__main__":
    main()
