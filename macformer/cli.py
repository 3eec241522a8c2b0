"""The `macformer` command line. Each subcommand imports what it needs when it runs."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path

from macformer import shared_data_dir
from macformer.data.errors import ScenarioError
from macformer.data.splits import SPLITS
from macformer.model.train_options import HelpWithDefaults


def _scenario_inputs(source: Path) -> list[Path]:
    """Scenario paths named by `source`: a JSON file, an AV2 folder, or a folder of either."""
    from macformer.data import iter_scenario_dirs

    if source.suffix == ".json" or source.suffix == ".parquet":
        if not source.exists():
            raise ScenarioError(str(source), "does not exist")
        return [source]
    if not source.is_dir():
        raise ScenarioError(str(source), "does not exist or is not a scenario folder, dataset folder or .json file")
    found = list(iter_scenario_dirs(source)) or sorted(source.glob("*.json"))
    if not found:
        raise ScenarioError(str(source), "holds no AV2 scenario folder and no .json scenario")
    return found


def cmd_schema(args) -> None:
    from macformer.data import json_schema

    text = json.dumps(json_schema(), indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
        print(f"wrote the scenario JSON Schema to {args.out}", file=sys.stderr)
    else:
        print(text)


def cmd_convert(args) -> None:
    from tqdm import tqdm

    from macformer.data import load_scenario, write_json, write_scenario

    inputs = _scenario_inputs(Path(args.source))
    destination = Path(args.destination)
    # Default: the other format than the input's.
    to = args.to or ("av2" if inputs[0].suffix == ".json" and destination.suffix != ".json" else "json")
    if destination.suffix == ".json" and len(inputs) > 1:
        raise ScenarioError(str(destination), f"is one file but {len(inputs)} scenarios were found; give a folder")
    for path in tqdm(inputs, desc="convert", unit="scenario", disable=len(inputs) == 1):
        scenario = load_scenario(path)
        if to == "json":
            out = destination if destination.suffix == ".json" else destination / f"{scenario.scenario_id}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            write_json(scenario, out, indent=args.indent)
        else:
            out = write_scenario(scenario, destination)
    print(f"converted {len(inputs)} scenario(s) to {to}: {out if len(inputs) == 1 else destination}", file=sys.stderr)


def cmd_plot(args) -> None:
    from macformer.data import cut_window, get_protocol, load_scenario
    from macformer.plot import plot_scenario

    scenario = load_scenario(args.scenario)
    if args.protocol:
        scenario = cut_window(scenario, get_protocol(args.protocol), args.current_step)
    plot_scenario(scenario, args.out, view_radius_m=args.radius)
    print(f"wrote {args.out}", file=sys.stderr)


def cmd_eval(args) -> None:
    from macformer.data import get_protocol
    from macformer.evaluation.baselines import BASELINES
    from macformer.evaluation.runner import (
        default_model,
        evaluate,
        format_motion_table,
        format_table,
        load_predictor,
        scenario_paths,
        write_submission,
    )

    specs = args.model or ([str(default_model())] if default_model() else [])
    models = [load_predictor(spec) for spec in specs]
    if not models:
        print("note: no --model given and no trained model is bundled; evaluating the baselines", file=sys.stderr)
    baselines = [] if args.no_baselines else [cls() for name, cls in BASELINES.items() if name not in args.model]
    predictors = models + baselines
    if not predictors:
        raise ScenarioError("--model", "nothing to evaluate (give --model or drop --no-baselines)")
    model_protocols = {p.protocol.name for p in models if hasattr(p, "protocol")}
    protocol_name = args.protocol or (model_protocols.pop() if len(model_protocols) == 1 else "av1")
    report = evaluate(
        predictors,
        scenario_paths(args.data, args.limit, args.split, args.exclude_split),
        get_protocol(protocol_name),
        args.agents,
        motion_groups=args.by_motion,
    )
    predictions = report.pop("_predictions")
    report["data"] = [str(d) for d in args.data]
    print(f"{report['scenarios']} scenarios, protocol {protocol_name}, {args.agents} agents")
    print(format_table(report))
    if args.by_motion:
        print(f"\nby motion at the prediction time\n{format_motion_table(report)}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    if args.submission:
        rows = write_submission(predictions[predictors[0].name], args.submission)
        print(f"wrote {rows} rows of {predictors[0].name} predictions to {args.submission}", file=sys.stderr)


def cmd_generate(args) -> None:
    from macformer.data import get_protocol
    from macformer.sim.generate import generate

    if args.scenarios < 1:
        raise ScenarioError("--scenarios", "must be at least 1")
    if not 0.0 <= args.freeway_share <= 1.0:
        raise ScenarioError("--freeway-share", f"must be between 0 and 1, got {args.freeway_share}")
    if args.windows_per_simulation < 1:
        raise ScenarioError("--windows-per-simulation", f"must be at least 1, got {args.windows_per_simulation}")
    summary = generate(
        Path(args.out),
        args.scenarios,
        args.seed,
        get_protocol(args.protocol),
        workers=args.workers,
        freeway_share=args.freeway_share,
        windows_per_simulation=args.windows_per_simulation,
    )
    print(
        f"wrote {summary['scenarios']} {summary['protocol']} scenarios from {summary['simulations']} simulations to {args.out}: "
        f"{summary['agents_per_scenario']:.1f} agents per scenario, {summary['turning_share']:.0%} turning focal agents, "
        f"{summary['cpu_seconds_per_scenario']:.3f} CPU s per scenario "
        f"({summary['scenarios_per_cpu_minute']:.0f} per CPU-minute), "
        f"{summary['wall_seconds']:.0f} s wall"
    )
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")


def cmd_train(args) -> None:
    from macformer.model.train_options import build_parser

    build_parser().parse_args(args.arguments)  # --help and bad options answer without torch
    _needs_torch("training")
    from macformer.model.train import main as train_main

    train_main(args.arguments)


TORCH_HINT = "pip install -e '.[train]' (from a clone of the repository)"


def _needs_torch(what: str) -> None:
    """Exit with one line naming what needs torch and how to install it, when torch is missing."""
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        raise SystemExit(f"{what} needs torch: {TORCH_HINT}")


def cmd_average(args) -> None:
    _needs_torch("averaging checkpoints")
    from macformer.model.checkpoint import average_checkpoints

    try:
        average_checkpoints(args.checkpoints, args.out)
    except (FileNotFoundError, ValueError) as error:
        raise ScenarioError("checkpoints", str(error)) from None
    print(f"wrote the average of {len(args.checkpoints)} checkpoints: {args.out}")


def cmd_mix(args) -> None:
    _needs_torch("mixing checkpoints")
    from macformer.model.checkpoint import save_mixture

    components = [[path for path in spec.split(",") if path] for spec in args.components]
    if args.merge_radius is not None and not args.merge_radius > 0:
        raise ScenarioError("--merge-radius", f"must be a distance above 0 m, got {args.merge_radius}")
    try:
        save_mixture(components, args.out, **({} if args.merge_radius is None else {"merge_radius_m": args.merge_radius}))
    except (FileNotFoundError, ValueError) as error:
        raise ScenarioError("components", str(error)) from None
    print(f"wrote the mixture of {len(components)} components: {args.out}")


def cmd_export(args) -> None:
    _needs_torch("export")
    from macformer.export.onnx_export import OPSET, export, format_report

    validate_on = args.validate_on
    if validate_on is None:  # the real scenarios beside the repository, when present
        shared = shared_data_dir()
        validate_on = [p for p in (shared / "av2").glob("*")] + sorted((shared / "ngsim" / "val").glob("*"))[:3]
    report = export(
        args.checkpoint,
        args.out,
        opset=args.opset or OPSET,
        validate_on=validate_on,
        fmt=args.format,
        name=args.name,
        standard_ops=args.standard_ops,
    )
    print(format_report(report))
    if not report.passed:
        raise SystemExit(1)
    if args.variants:
        from macformer.export.variants import convert_fp16, quantize_int8

        for variant in args.variants:
            target = report.path.with_suffix(f".{variant}.onnx")
            (quantize_int8 if variant == "int8" else convert_fp16)(report.path, target)
            print(f"wrote the {variant} variant: {target} ({target.stat().st_size / 1e6:.1f} MB)")
    print(f"next: macformer predict SCENARIO --model {report.path}   |   macformer bench --model {report.path}")


def _load_predictor(args):
    from macformer.runtime.predictor import ModelError, Predictor

    try:
        with warnings.catch_warnings(record=True):  # a provider fallback is one line of its own, below
            warnings.simplefilter("always")
            predictor = Predictor(args.model, provider=args.provider, threads=args.threads)
    except ModelError as error:
        raise ScenarioError("--model", str(error)) from None
    if predictor.fallback:
        print(f"warning: --provider {args.provider}: {predictor.fallback}", file=sys.stderr)
    return predictor


def cmd_predict(args) -> None:
    from macformer.data import SAMPLE_SCENARIO, load_scenario
    from macformer.data.prediction import prediction_entries

    if (args.scenario is None) == (not args.sample):
        raise ScenarioError("scenario", "give one scenario (an AV2 folder or a .json file), or --sample")
    predictor = _load_predictor(args)
    scenario = load_scenario(SAMPLE_SCENARIO if args.sample else args.scenario)
    result = predictor.predict(scenario, args.targets or None, args.current_step)
    document = {
        "model": predictor.model_ref(),
        "scenario_id": scenario.scenario_id,
        "protocol": predictor.protocol.name,
        "future_times_s": result.future_times_s.round(3).tolist(),
        "timings_ms": {k: round(v, 3) for k, v in result.timings_ms.items()},
        "predictions": prediction_entries(result.predictions),
    }
    text = json.dumps(document)
    if args.out:
        Path(args.out).write_text(text + "\n")
        print(f"wrote predictions of {len(result.predictions)} agent(s) to {args.out}", file=sys.stderr)
    else:
        print(text)
    if args.plot:
        from macformer.data import cut_window
        from macformer.plot import plot_scenario

        window = cut_window(scenario, predictor.protocol, args.current_step)
        plot_scenario(window, args.plot, predictions=result.predictions)
        print(f"wrote {args.plot}", file=sys.stderr)


def _bench_windows(protocol) -> list:
    from macformer.data import cut_window, iter_scenario_dirs, read_scenario

    shared = shared_data_dir()
    folders = list(iter_scenario_dirs(shared / "ngsim" / "val")) + list(iter_scenario_dirs(shared / "av2"))
    if not folders:
        raise ScenarioError(str(shared), "the benchmark reads the real scenarios in ../shared/data, which are missing")
    return [cut_window(read_scenario(f), protocol) for f in folders]


def cmd_bench(args) -> None:
    import platform

    from macformer.runtime.timing import allocator, measure

    if args.vs == "torch":  # checked before the onnxruntime run, not after it
        if not args.checkpoint:
            raise ScenarioError("--checkpoint", "--vs torch needs the PyTorch checkpoint the ONNX file was exported from")
        try:
            import torch
        except ImportError:
            raise SystemExit("error: --vs torch runs the PyTorch model: pip install -e '.[train]'") from None
        from macformer.export.onnx_export import GraphModule
        from macformer.model.checkpoint import load_model

        if args.threads:
            torch.set_num_threads(args.threads)
        graph = GraphModule(load_model(args.checkpoint)[0]).eval()
    predictor = _load_predictor(args)
    windows = _bench_windows(predictor.protocol)
    report = {
        "model": str(predictor.path),
        "provider": predictor.providers[0],
        "fallback": predictor.fallback,
        "threads": args.threads,
        "runs": args.runs,
        "scenarios": len(windows),
        "targets": args.targets,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "allocator": allocator(),
        "onnxruntime": measure(
            lambda batch: predictor.run_inputs(batch.graph_inputs()), windows, args.runs, targets=args.targets
        ),
    }
    rows = [("onnxruntime", report["onnxruntime"])]
    if args.vs == "torch":

        def torch_run(batch):
            with torch.no_grad():
                return graph(*(torch.from_numpy(x) for x in batch.graph_inputs().values()))

        report["torch"] = measure(torch_run, windows, args.runs, targets=args.targets)
        report["inference_p50_ratio_onnxruntime_over_torch"] = (
            report["onnxruntime"]["inference"]["p50_ms"] / report["torch"]["inference"]["p50_ms"]
        )
        rows.append(("torch eager", report["torch"]))
    print("| engine | stage | p50 ms | p90 ms | p95 ms | p99 ms |")
    print("|---|---|---|---|---|---|")
    for engine, result in rows:
        for stage in ("preprocess", "inference", "postprocess", "total"):
            r = result[stage]
            print(f"| {engine} | {stage} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p95_ms']:.1f} | {r['p99_ms']:.1f} |")
    for engine, result in rows:
        print(
            f"{engine}: {result['throughput_targets_per_s']:.1f} predicted agents/s "
            f"({result['targets_per_call_p50']:.0f} targets per call, p50)"
        )
    if "inference_p50_ratio_onnxruntime_over_torch" in report:
        print(f"onnxruntime / torch inference p50: {report['inference_p50_ratio_onnxruntime_over_torch']:.2f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


def cmd_info(args) -> None:
    try:
        from macformer.model.config import PAPER_PARAMETERS, preset
        from macformer.model.macformer import MacFormer, count_parameters
    except ImportError:
        raise SystemExit("`macformer info` builds the PyTorch model: pip install -e '.[train]'") from None

    print("| preset | D | context fusion | parameters | paper | difference |")
    print("|---|---|---|---|---|---|")
    for name, paper in PAPER_PARAMETERS.items():
        for fusion in ("bilateral", "stack"):
            config = preset(name, context_fusion=fusion, protocol=args.protocol)
            count = count_parameters(MacFormer(config))
            reference = f"{paper / 1e6:.3f} M" if fusion == "bilateral" else "-"
            difference = f"{(count - paper) / paper:+.1%}" if fusion == "bilateral" else "-"
            print(f"| {name} | {config.dim} | {fusion} | {count / 1e6:.3f} M | {reference} | {difference} |")


def cmd_serve(args) -> None:
    try:
        import uvicorn

        from macformer.server.app import create_app
        from macformer.server.settings import Settings
    except ImportError as error:
        raise ScenarioError(
            "macformer serve", f"needs the serve extra ({error.name} is missing): pip install -e '.[serve]'"
        ) from None
    flags = {
        "model": args.model,
        "provider": args.provider,
        "threads": args.threads,
        "host": args.host,
        "port": args.port,
        "max_batch_wait_ms": args.max_batch_wait_ms,
        "batching": args.batching,
    }
    settings = Settings(**{k: v for k, v in flags.items() if v is not None})  # flags, then MACFORMER_* variables, then defaults
    _check_port_free(settings.host, settings.port)
    print(
        f"serving {settings.model or 'the bundled model'} on http://{settings.host}:{settings.port} "
        f"(docs: /docs, auth: {'bearer token' if settings.token else 'off'})",
        file=sys.stderr,
    )
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=args.log_level)


def _check_port_free(host: str, port: int) -> None:
    """One clear line, before anything starts, when the address is taken (uvicorn would log its start-up first)."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds: a port in TIME_WAIT is free
        try:
            probe.bind((host, port))
        except OSError as error:
            raise ScenarioError("--port", f"cannot listen on {host}:{port}: {error.strerror or error}") from None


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
    bench.add_argument("--runs", type=int, default=20)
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
