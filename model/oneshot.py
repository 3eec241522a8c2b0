"""A prepared one-shot training run for an offline GPU machine that starts bare and receives a small upload.

Here, on the machine with the data (SUMO scenarios are generated here: the GPU image has no SUMO):

    python -m macformer.model.oneshot pack --data ../shared/data/ngsim/train data/sumo-train-sl13 data/sumo-train-sl14 \\
        --limit 0 950 950 --exclude-split us101-heldout --val data/sumo-val-sl --val-limit 200 --out .oneshot

`pack` writes one .tar.xz per folder (the first N scenarios of each; 0: all), the wheels of the
package's dependencies that the GPU image lacks (pydantic, for Python 3.12 on x86-64 Linux; the
image has torch, numpy, pyarrow and tqdm) and a manifest; a bundle over --budget-mib stops at the
folder that passed it and is removed.
git ignores `.oneshot`: carry it. There, from the repository root, in one run of about 9 minutes
(what follows `--` goes to `macformer train` as it is):

    python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site .oneshot/wheels/*.whl . \\
      && PYTHONPATH=/tmp/site python3 -m macformer.model.oneshot run --bundle .oneshot --minutes 8 --out $OUT -- \\
         --repeat 8 1 1 --targets scored --preset S --recipe deploy --init model/checkpoints/macformer-s-av1-kinematic.pt ...

`run` unpacks the bundle, builds the caches on every core, then trains with `--device cuda
--precision bf16 --time-budget` set to what is left of --minutes (less a reserve for loading the
caches), so the LR schedule ends inside the run, and leaves the run folder (last.pt, best.pt,
log.jsonl, config.json) in --out/run, whose files come back.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from macformer.data.splits import SPLITS
from macformer.evaluation.runner import scenario_paths

BUNDLE_VERSION = 1
DEVICE_MISSING = ("pydantic", "pydantic-core", "annotated-types", "typing-inspection")  # imported by macformer.data
LOAD_RESERVE_MINUTES = 1.0  # `run`: time kept for loading the caches and building the model before the training loop


def _archive(paths: list[Path], archive: Path, name: str) -> None:
    """Scenario folders (or .json files) into one .tar.xz, each under `name/`."""
    with tarfile.open(archive, "w:xz", preset=6) as tar:
        for path in tqdm(paths, desc=f"pack {name}", unit="scenario"):
            tar.add(path, arcname=f"{name}/{path.name}")


def _download_wheels(names: tuple[str, ...], folder: Path) -> None:
    """The installed versions of `names`, as wheels for the GPU image's Python (3.12, x86-64 Linux)."""
    pins = [f"{name}=={importlib.metadata.version(name)}" for name in names]
    platforms = [arg for tag in ("manylinux_2_28", "manylinux_2_17", "manylinux2014") for arg in ("--platform", f"{tag}_x86_64")]
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "-q",
            "--no-deps",
            "--only-binary=:all:",
            "--python-version",
            "3.12",
            "--implementation",
            "cp",
            *platforms,
            "-d",
            str(folder),
            *pins,
        ],
        check=True,
    )


def _check_budget(out: Path, budget_mib: float, last: str) -> float:
    """The size of what is in `out` so far, in MiB; over the budget, `out` is removed (pack made it or found it empty)."""
    size_mib = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20
    if size_mib > budget_mib:
        shutil.rmtree(out)
        raise ValueError(
            f"the bundle is {size_mib:.1f} MiB after {last}, over --budget-mib {budget_mib}: lower --limit "
            f"({out} was removed, so the same command can run again)"
        )
    return size_mib


def pack(
    data: list[Path],
    limits: list[int],
    val: Path,
    val_limit: int | None,
    out: Path,
    budget_mib: float,
    exclude_split: str | None = None,
    wheels: tuple[str, ...] = DEVICE_MISSING,
) -> dict:
    """Write the bundle `run` reads; returns its manifest."""
    if len(limits) != len(data):
        raise ValueError(f"--limit: give one count per --data folder ({len(data)}), got {len(limits)}")
    if out.exists() and any(out.iterdir()):  # `run` would unpack a mix of two bundles
        raise ValueError(f"--out {out} is not empty: remove it or give another folder")
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"version": BUNDLE_VERSION, "data": [], "val": None, "wheels": []}
    for index, (root, limit) in enumerate(zip(data, limits)):
        paths = scenario_paths([root], limit or None, exclude_split=exclude_split)
        name = f"data{index}-{root.name}"
        _archive(paths, out / f"{name}.tar.xz", name)
        _check_budget(out, budget_mib, f"{root}'s {len(paths)} scenarios")  # stop at once, not after every archive
        manifest["data"].append({"folder": name, "source": str(root), "scenarios": len(paths)})
    paths = scenario_paths([val], val_limit)
    _archive(paths, out / "val.tar.xz", "val")
    manifest["val"] = {"folder": "val", "source": str(val), "scenarios": len(paths)}
    if wheels:
        _download_wheels(wheels, out / "wheels")
        manifest["wheels"] = sorted(p.name for p in (out / "wheels").glob("*.whl"))
    manifest["mib"] = round(_check_budget(out, budget_mib, "the validation set and the wheels"), 2)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def run(bundle: Path, out: Path, minutes: float, train_arguments: list[str], work: Path) -> Path:
    """Unpack `bundle` into `work`, train into out/run within `minutes` of this call; returns the run folder."""
    from macformer.model.train import build_caches
    from macformer.model.train import build_parser as train_parser
    from macformer.model.train import main as train_main

    started = time.monotonic()
    manifest = json.loads((bundle / "manifest.json").read_text())
    if manifest.get("version") != BUNDLE_VERSION:
        raise SystemExit(
            f"error: {bundle}: bundle version {manifest.get('version')}, this code reads {BUNDLE_VERSION}: pack it again"
        )
    for entry in [*manifest["data"], manifest["val"]]:
        with tarfile.open(bundle / f"{entry['folder']}.tar.xz") as tar:
            tar.extractall(work, filter="data")
    run_folder = out / "run"
    command = [
        "--data",
        *(str(work / entry["folder"]) for entry in manifest["data"]),
        "--val",
        str(work / "val"),
        "--cache",
        str(work / "cache"),
        "--cache-workers",
        str(os.cpu_count() or 1),
        "--out",
        str(run_folder),
        "--device",
        "cuda",
        "--precision",
        "bf16",
        *train_arguments,
    ]  # the arguments given override these defaults
    build_caches(train_parser().parse_args(command), work / "cache")  # before the budget is set: it takes minutes on CPUs
    left = minutes - (time.monotonic() - started) / 60 - LOAD_RESERVE_MINUTES
    if left <= 0:
        raise SystemExit(f"error: unpacking and caching took the whole --minutes {minutes}")
    train_main(command + ["--time-budget", f"{left:.2f}"])
    return run_folder


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m macformer.model.oneshot", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("pack", help="bundle scenarios and wheels for the GPU machine")
    p.add_argument("--data", nargs="+", type=Path, required=True, help="training dataset folders, as for macformer train")
    p.add_argument("--limit", nargs="+", type=int, required=True, help="scenarios per --data folder (0: all)")
    p.add_argument("--exclude-split", choices=sorted(SPLITS), help="leave this split's recordings out of the bundle")
    p.add_argument("--val", type=Path, required=True, help="validation dataset folder")
    p.add_argument("--val-limit", type=int, default=200)
    p.add_argument("--out", type=Path, default=Path(".oneshot"))
    p.add_argument(
        "--budget-mib",
        type=float,
        default=36.0,
        help="largest bundle: the 64 MiB that travel, less the checkout (about 24 MiB) and some room",
    )
    p.add_argument("--no-wheels", action="store_true", help="do not download the wheels (the GPU image has them)")
    r = commands.add_parser("run", help="on the GPU machine: unpack, cache and train within --minutes")
    r.add_argument("--bundle", type=Path, default=Path(".oneshot"))
    r.add_argument("--out", type=Path, required=True, help="where the run folder goes ($OUT on the device machine)")
    r.add_argument("--minutes", type=float, default=8.0, help="wall time of this whole call, unpacking included")
    r.add_argument("--work", type=Path, default=None, help="where to unpack and cache (default: a temporary folder)")
    r.add_argument("train", nargs=argparse.REMAINDER, help="-- then macformer train's arguments (they override the defaults)")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.command == "pack":
        try:
            manifest = pack(
                args.data,
                args.limit,
                args.val,
                args.val_limit,
                args.out,
                args.budget_mib,
                args.exclude_split,
                () if args.no_wheels else DEVICE_MISSING,
            )
        except ValueError as error:
            raise SystemExit(f"error: {error}") from None
        print(json.dumps(manifest, indent=2))
        return
    train_arguments = args.train[1:] if args.train[:1] == ["--"] else args.train
    if args.work:
        run(args.bundle, args.out, args.minutes, train_arguments, args.work)
    else:
        with tempfile.TemporaryDirectory() as work:
            run(args.bundle, args.out, args.minutes, train_arguments, Path(work))


if __name__ == "__main__":
    main()
