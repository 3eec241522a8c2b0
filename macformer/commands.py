"""What each `macformer` subcommand does. Each imports what it needs when it runs, so that the command line
starts fast and works without the extras a command does not use."""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from macformer import shared_data_dir
from macformer.data.errors import ScenarioError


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
        ray=args.ray,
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
            config = preset(name, "paper", context_fusion=fusion, protocol=args.protocol)
            count = count_parameters(MacFormer(config))
            reference = f"{paper / 1e6:.3f} M" if fusion == "bilateral" else "-"
            difference = f"{(count - paper) / paper:+.1%}" if fusion == "bilateral" else "-"
            print(f"| {name} | {config.dim} | {fusion} | {count / 1e6:.3f} M | {reference} | {difference} |")


def cmd_serve(args) -> None:
    try:
        from pydantic import ValidationError

        from macformer.server.app import serve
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
    try:  # flags, then MACFORMER_* variables, then defaults
        settings = Settings(**{k: v for k, v in flags.items() if v is not None})
    except ValidationError as error:
        first = error.errors()[0]
        raise ScenarioError(f"setting {'.'.join(map(str, first['loc']))}", first["msg"].removeprefix("Value error, ")) from None
    _check_port_free(settings.host, settings.port)
    print(
        f"serving {settings.model or 'the bundled model'} on http://{settings.host}:{settings.port} "
        f"(docs: /docs, auth: {'bearer token' if settings.token else 'off'})",
        file=sys.stderr,
    )
    serve(settings, args.log_level)


def cmd_view(args) -> None:
    """The service with a scenario preloaded in its viewer, and the browser opened at it."""
    import webbrowser

    from macformer.data import load_scenario

    load_scenario(args.scenario)  # a bad scenario fails here, in one line, before the service starts
    os.environ["MACFORMER_VIEWER_SCENARIO"] = str(Path(args.scenario).resolve())
    url = f"http://{args.host or '127.0.0.1'}:{args.port or 8000}/viewer"
    print(f"the viewer: {url}", file=sys.stderr, flush=True)
    if not args.no_browser:
        webbrowser.open(url)
    cmd_serve(args)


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


def cmd_replay(args) -> None:
    """Stream a recorded scenario's observed steps to a running service, one frame each, at --rate frames/s."""
    from macformer.client import StreamClient, StreamError
    from macformer.data import load_scenario, scenario_to_dict
    from macformer.runtime.frames import scenario_frames
    from macformer.runtime.timing import summarize

    scenario = load_scenario(args.scenario)
    doc = scenario_to_dict(scenario)
    client = StreamClient(args.url, token=args.token)
    frames = scenario_frames(scenario, range(scenario.num_observed))
    try:
        stream_id = client.open(lane_map={k: doc[k] for k in ("lanes", "drivable_areas", "pedestrian_crossings")})
        seconds, answers = _send_frames(client, stream_id, frames, args.rate, args.ws)
        client.close(stream_id)
    except (StreamError, OSError) as error:
        raise ScenarioError(args.url, str(error)) from None
    latency = summarize(seconds)
    print(f"{len(frames)} frames: latency p50 {latency['p50_ms']:.1f} ms, p99 {latency['p99_ms']:.1f} ms")
    fde = _final_errors(scenario, answers[-1]["predictions"])
    if fde:
        print(f"minFDE at the last frame against the recorded future: {np.mean(fde):.3f} m over {len(fde)} agents")
    else:
        print("the scenario has no recorded future at the prediction horizon: no minFDE")


def _send_frames(client, stream_id: str, frames: list[dict], rate: float, websocket: bool) -> tuple[list[float], list]:
    """Send the frames at `rate` per second (0: each as soon as the last is answered); each one's latency and answer."""
    import contextlib
    import time

    seconds, answers, started = [], [], time.perf_counter()
    with client.connect(stream_id) if websocket else contextlib.nullcontext(client) as sender:
        for k, frame in enumerate(frames):
            if rate > 0:
                time.sleep(max(0.0, started + k / rate - time.perf_counter()))
            sent = time.perf_counter()
            answers.append(sender.frame(stream_id, **frame) if not websocket else sender.frame(**frame))
            seconds.append(time.perf_counter() - sent)
    return seconds, answers


def _final_errors(scenario, predictions: list[dict]) -> list[float]:
    """minFDE of each predicted agent whose recorded future reaches the horizon."""
    tracks, horizon = scenario.tracks, scenario.num_observed - 1 + 30
    if horizon >= scenario.num_timesteps:
        return []
    errors = []
    for entry in predictions:
        row = tracks.index(entry["track_id"])
        if tracks.valid[row, horizon]:
            ends = np.array(entry["trajectories"])[:, -1]  # [K, 2]
            errors.append(float(np.linalg.norm(ends - tracks.position[row, horizon], axis=1).min()))
    return errors
