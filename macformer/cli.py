"""The `macformer` command line: its parser and entry point (the commands are in macformer/commands.py)."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from macformer.commands import (
    cmd_average,
    cmd_bench,
    cmd_convert,
    cmd_eval,
    cmd_export,
    cmd_generate,
    cmd_info,
    cmd_mix,
    cmd_plot,
    cmd_predict,
    cmd_replay,
    cmd_schema,
    cmd_serve,
    cmd_train,
    cmd_view,
)
from macformer.data.errors import ScenarioError
from macformer.data.splits import SPLITS
from macformer.model.train_options import HelpWithDefaults


def _add_data_commands(commands) -> None:
    """schema, convert, plot, eval and generate: scenarios and their evaluation."""
    from macformer.sim.network import FREEWAY_SHARE, WINDOWS_PER_SIMULATION  # numpy only: generate's defaults

    schema = commands.add_parser("schema", help="print the JSON Schema of the scenario format")
    schema.add_argument("--out", help="write to this file instead of stdout")
    schema.set_defaults(run=cmd_schema)

    convert = commands.add_parser("convert", help="convert scenarios between the AV2 format and JSON")
    convert.add_argument("source", help="AV2 scenario folder, dataset folder, or .json scenario(s)")
    convert.add_argument("destination", help="a .json file, or a folder (AV2 layout, or <id>.json files with --to json)")
    convert.add_argument("--to", choices=("json", "av2"), help="target format (default: the other one than the input's)")
    convert.add_argument("--indent", type=int, default=None, help="indent JSON output")
    convert.set_defaults(run=cmd_convert)

    plot = commands.add_parser("plot", help="draw a scenario to a PNG")
    plot.add_argument("scenario", help="AV2 scenario folder or .json scenario")
    plot.add_argument("--out", required=True, help="PNG file to write")
    plot.add_argument("--protocol", choices=("av1", "av2"), help="cut to this protocol's window first")
    plot.add_argument("--current-step", type=int, default=None, help="prediction time for --protocol (default: last observed)")
    plot.add_argument("--radius", type=float, default=60.0, help="half width of the view in metres")
    plot.set_defaults(run=cmd_plot)

    evaluate = commands.add_parser("eval", help="minADE/minFDE/MR/brier-minFDE of models and baselines")
    evaluate.add_argument("data", nargs="+", help="dataset folder(s) of AV2 scenarios (or .json scenarios)")
    evaluate.add_argument("--model", action="append", default=[], help="checkpoint .pt or baseline:cv|cv6|lane (repeatable)")
    evaluate.add_argument("--protocol", choices=("av1", "av2"), help="default: the model's, else av1")
    evaluate.add_argument("--agents", choices=("focal", "scored"), default="focal", help="focal only, or focal + scored tracks")
    evaluate.add_argument("--no-baselines", action="store_true", help="skip the baselines that run by default")
    evaluate.add_argument("--limit", type=int, help="evaluate only the first N scenarios")
    evaluate.add_argument("--split", choices=sorted(SPLITS), help="only the scenarios of this split by recording")
    evaluate.add_argument("--exclude-split", choices=sorted(SPLITS), help="leave out the scenarios of this split")
    evaluate.add_argument(
        "--by-motion",
        action="store_true",
        help="also a table by current speed (standing, 0.5-3, 3-8, >= 8 m/s; standing split into stays and "
        "starts) and moving agents split into turns (> 30 deg by the horizon) and straight on",
    )
    evaluate.add_argument("--json", help="write the results to this JSON file")
    evaluate.add_argument("--submission", help="write the first model's predictions as an AV2 submission parquet")
    evaluate.set_defaults(run=cmd_eval)

    generate = commands.add_parser("generate", help="simulate traffic with SUMO and write AV2 scenarios")
    generate.add_argument("--out", required=True, help="dataset folder to write <id>/ scenario folders into")
    generate.add_argument("--scenarios", type=int, required=True, help="number of scenarios to write")
    generate.add_argument("--seed", type=int, default=0, help="same seed -> byte-identical files")
    generate.add_argument("--protocol", choices=("av1", "av2"), default="av1", help="window length: av1 5 s, av2 11 s")
    generate.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel simulations (default: one per core)")
    generate.add_argument(
        "--freeway-share",
        type=float,
        default=FREEWAY_SHARE,
        help=f"share of the simulations on a freeway instead of an urban network (default {FREEWAY_SHARE}; "
        "0: urban only, 1: freeways only)",
    )
    generate.add_argument(
        "--windows-per-simulation",
        type=int,
        default=WINDOWS_PER_SIMULATION,
        help=f"windows cut from each simulation (default {WINDOWS_PER_SIMULATION}); fewer spread the "
        "scenarios over more networks and vehicles, at the cost of more simulations",
    )
    generate.add_argument(
        "--ray",
        metavar="auto|ADDRESS|local",
        help="run the simulations as Ray tasks: join a cluster (auto, or its address) or start Ray here with --workers "
        "CPUs (local); the files are those of a local run (the ray extra; every node needs SUMO)",
    )
    generate.add_argument("--summary", help="also write the summary as JSON to this file")
    generate.set_defaults(run=cmd_generate)


def _add_model_commands(commands) -> None:
    """train, average, mix and export: the commands that need torch when they run."""
    commands.add_parser("train", help="train MacFormer (see macformer train --help)", add_help=False)

    average = commands.add_parser("average", help="average the weights of checkpoints fine-tuned from one another (a model soup)")
    average.add_argument("checkpoints", nargs="+", help="two or more .pt checkpoints of one config")
    average.add_argument("--out", required=True, help="the averaged .pt checkpoint to write")
    average.set_defaults(run=cmd_average)
    mix = commands.add_parser("mix", help="one model from several networks' modes: an equal-weight mixture reduced to K modes")
    mix.add_argument(
        "components",
        nargs="+",
        help="a network's .pt checkpoint, or it and more ranking heads of it as a comma-separated list "
        "(their probabilities averaged); two or more",
    )
    mix.add_argument(
        "--merge-radius",
        type=float,
        metavar="M",
        help="modes whose endpoints lie closer than this are merged into one (default 2 m, AV1's miss threshold)",
    )
    mix.add_argument("--out", required=True, help="the mixture .pt checkpoint to write (predicts and exports like one network)")
    mix.set_defaults(run=cmd_mix)

    export = commands.add_parser("export", help="export a checkpoint to ONNX (fixed 32-agent batch) and validate it")
    export.add_argument("--checkpoint", required=True, help="a .pt checkpoint from macformer train")
    export.add_argument("--out", required=True, help="the .onnx file (or, with --format triton, the model repository folder)")
    export.add_argument("--format", choices=("onnx", "triton"), default="onnx")
    export.add_argument("--opset", type=int, default=None, help="ONNX opset (default 18)")
    export.add_argument("--name", default="macformer", help="model name in a Triton repository")
    export.add_argument("--validate-on", nargs="*", default=None, help="scenarios to compare PyTorch and ONNX on")
    export.add_argument(
        "--standard-ops",
        action="store_true",
        help="attention as standard ONNX operators instead of onnxruntime's fused com.microsoft.MultiHeadAttention "
        "(for runtimes other than onnxruntime; slower there)",
    )
    export.add_argument(
        "--variants",
        nargs="*",
        choices=("int8", "fp16"),
        default=[],
        help="also write int8 (dynamic quantisation, CPU) and/or fp16 (GPU) variants beside the model",
    )
    export.set_defaults(run=cmd_export)


def _add_runtime_commands(commands) -> None:
    """predict, bench, serve and info: the bundled or an exported model."""

    def runtime_options(command, provider_default="cpu"):
        command.add_argument("--model", default=None, help="an exported .onnx file (default: the bundled model)")
        command.add_argument(
            "--provider", choices=("cpu", "cuda", "tensorrt"), default=provider_default, help="onnxruntime execution provider"
        )
        command.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")

    predict = commands.add_parser("predict", help="predict a scenario with an exported model")
    predict.add_argument("scenario", nargs="?", help="AV2 scenario folder or .json scenario")
    predict.add_argument("--sample", action="store_true", help="predict the real NGSIM window bundled in the package")
    runtime_options(predict)
    predict.add_argument("--targets", nargs="*", help="track ids to predict (default: focal + scored, or all observed)")
    predict.add_argument("--current-step", type=int, default=None, help="prediction time (default: last observed step)")
    predict.add_argument("--out", help="write the JSON predictions here instead of stdout")
    predict.add_argument("--plot", help="also draw the predictions to this PNG")
    predict.set_defaults(run=cmd_predict)

    bench = commands.add_parser("bench", help="latency of the runtime on real scenarios (p50/p90/p95/p99)")
    runtime_options(bench)
    bench.add_argument("--runs", type=int, default=20, help="timed calls per scene")
    bench.add_argument("--vs", choices=("torch",), help="also time PyTorch eager on the same inputs")
    bench.add_argument("--checkpoint", help="the PyTorch checkpoint for --vs torch")
    bench.add_argument(
        "--targets",
        choices=("scored", "focal", "all"),
        default="scored",
        help="agents each call predicts (the others are context): focal + scored (default), the focal "
        "agent alone, or every agent in the call",
    )
    bench.add_argument("--json", help="write the report to this JSON file")
    bench.set_defaults(run=cmd_bench)

    serve = commands.add_parser(
        "serve",
        help="run the HTTP prediction service (FastAPI + uvicorn)",
        description="Settings come from these flags, then MACFORMER_* environment variables "
        "(e.g. MACFORMER_TOKEN for bearer auth, MACFORMER_MAX_QUEUE), then defaults.",
    )
    runtime_options(serve, provider_default=None)
    serve.add_argument("--host", default=None, help="default 127.0.0.1 (use 0.0.0.0 in a container)")
    serve.add_argument("--port", type=int, default=None, help="default 8000")
    serve.add_argument("--max-batch-wait-ms", type=float, default=None, help="dynamic batching window (default 5 ms)")
    serve.add_argument(
        "--batching",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="let concurrent requests share graph calls (default off: on CPU it costs throughput, see docs/server.md)",
    )
    serve.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    serve.set_defaults(run=cmd_serve)

    view = commands.add_parser("view", help="the service with a scenario in its browser viewer (/viewer)")
    view.add_argument("scenario", help="AV2 scenario folder or .json scenario to show")
    runtime_options(view, provider_default=None)
    view.add_argument("--host", default=None, help="default 127.0.0.1")
    view.add_argument("--port", type=int, default=None, help="default 8000")
    view.add_argument("--no-browser", action="store_true", help="print the viewer's URL instead of opening a browser")
    view.add_argument("--log-level", default="warning", choices=("critical", "error", "warning", "info", "debug"))
    view.set_defaults(run=cmd_view, max_batch_wait_ms=None, batching=None)

    replay = commands.add_parser("replay", help="stream a recorded scenario to a running service, one frame per step")
    replay.add_argument("scenario", help="AV2 scenario folder or .json scenario")
    replay.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    replay.add_argument("--rate", type=float, default=10.0, help="frames per second (0: as fast as they are answered)")
    replay.add_argument("--ws", action="store_true", help="send the frames on the stream's WebSocket")
    replay.add_argument("--token", default=os.environ.get("MACFORMER_TOKEN"), help="bearer token (default: $MACFORMER_TOKEN)")
    replay.set_defaults(run=cmd_replay)

    info = commands.add_parser("info", help="parameter counts of the presets next to the paper's")
    info.add_argument("--protocol", choices=("av1", "av2"), default="av1")
    info.set_defaults(run=cmd_info)


def build_parser() -> argparse.ArgumentParser:
    from macformer import __version__

    parser = argparse.ArgumentParser(
        prog="macformer", description="MacFormer trajectory prediction toolkit", formatter_class=HelpWithDefaults
    )
    parser.add_argument("--version", action="version", version=f"macformer {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_data_commands, _add_model_commands, _add_runtime_commands):
        add(commands)
    for command in commands.choices.values():  # subcommands do not inherit the formatter
        command.formatter_class = HelpWithDefaults
    return parser


# Files each command writes, by argument name: their folders are made before the work, so a
# folder that cannot be made fails in one line up front, not with a traceback at the end.
OUTPUT_FILES = {
    "schema": ("out",),
    "average": ("out",),
    "mix": ("out",),
    "plot": ("out",),
    "predict": ("out", "plot"),
    "eval": ("json", "submission"),
    "bench": ("json",),
}


def prepare_outputs(args) -> None:
    """Create the parent folders of the command's output files (and of the destination of `convert`)."""
    paths = [(f"--{name}", getattr(args, name)) for name in OUTPUT_FILES.get(getattr(args, "command", None), ())]
    if getattr(args, "command", None) == "convert":  # its folder: the destination itself is made only by a conversion that works
        paths.append(("destination", args.destination))
    for flag, path in paths:
        if path is None:
            continue
        folder = Path(path).parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ScenarioError(flag, f"cannot create the folder {folder} for {path}: {error.strerror or error}") from None
        try:  # a real probe: permission bits do not tell (root, read-only mounts, /proc)
            tempfile.TemporaryFile(dir=folder).close()
        except OSError as error:
            raise ScenarioError(flag, f"cannot write into {folder} for {path}: {error.strerror or error}") from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    if argv[:1] == ["train"]:  # the trainer has its own parser (it is also run by torchrun)
        args = argparse.Namespace(run=cmd_train, arguments=argv[1:])
    else:
        args = parser.parse_args(argv)
    try:
        prepare_outputs(args)
        args.run(args)
    except ScenarioError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
