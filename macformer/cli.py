"""The `macformer` command line. Each subcommand imports what it needs when it runs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="macformer", description="MacFormer trajectory prediction toolkit")
    from macformer import __version__

    parser.add_argument("--version", action="version", version=f"macformer {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except ScenarioError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
