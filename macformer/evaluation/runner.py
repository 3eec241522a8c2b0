"""`macformer eval`: every predictor on the same windows, one table, optional submission file."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from macformer.data import cut_window, iter_scenario_dirs, load_scenario, splits
from macformer.data.errors import ScenarioError
from macformer.data.protocol import Protocol
from macformer.data.scenario import FOCAL_CATEGORY, SCORED_CATEGORY, Scenario
from macformer.evaluation.baselines import BASELINES
from macformer.evaluation.metrics import agent_metrics, by_motion, heading_change, merge, summarise
from macformer.runtime.reference_geometry import latest_observed_step

TABLE_MODES = 6


def load_predictor(spec: str):
    """`baseline:cv|cv6|lane`, a PyTorch checkpoint (.pt), or (with the runtime) an .onnx file."""
    if spec.startswith("baseline:"):
        if spec not in BASELINES:
            raise ScenarioError("--model", f"unknown baseline {spec!r}; expected one of {sorted(BASELINES)}")
        return BASELINES[spec]()
    path = Path(spec)
    if not path.is_file():
        raise ScenarioError("--model", f"{spec} is not a file (nor baseline:cv, baseline:cv6, baseline:lane)")
    if path.suffix == ".onnx":
        return OnnxPredictor(path)
    try:
        from macformer.model.torch_predictor import TorchPredictor
    except ImportError:
        raise ScenarioError("--model", "a PyTorch checkpoint needs torch: pip install -e '.[train]'") from None
    try:
        return TorchPredictor(path)
    except (ValueError, FileNotFoundError) as error:
        raise ScenarioError("--model", str(error)) from None


class OnnxPredictor:
    """An exported model on the torch-free runtime, with the evaluation interface."""

    def __init__(self, path: Path, threads: int | None = None):
        from macformer.runtime.predictor import ModelError, Predictor

        try:
            self.runtime = Predictor(path, threads=threads)
        except ModelError as error:
            raise ScenarioError("--model", str(error)) from None
        self.name, self.num_modes, self.protocol = self.runtime.name, self.runtime.num_modes, self.runtime.protocol

    def predict(self, window, targets: list[str]) -> dict:
        return self.runtime.predict(window, targets).predictions


def default_model() -> Path | None:
    """The shipped trained model: its PyTorch checkpoint where torch is installed (single-target
    evaluation is ~30x cheaper than the fixed 32-agent graph on a CPU), else its ONNX file."""
    from importlib.resources import files

    from macformer.runtime.predictor import bundled_model

    checkpoint = Path(str(files("macformer.model") / "checkpoints" / "macformer-s-av1.pt"))
    try:
        import torch  # noqa: F401
    except ImportError:
        return bundled_model()
    return checkpoint if checkpoint.is_file() else bundled_model()


def evaluation_targets(window, agents: str) -> list[str]:
    """Focal track (default) or focal + scored tracks, each with a ground-truth endpoint."""
    tracks = window.tracks
    h = window.num_observed
    wanted = (FOCAL_CATEGORY,) if agents == "focal" else (FOCAL_CATEGORY, SCORED_CATEGORY)
    usable = tracks.valid[:, :h].any(1) & tracks.valid[:, -1]
    rows = [i for i in np.flatnonzero(usable) if tracks.categories[i] in wanted]
    rows.sort(key=lambda i: -tracks.categories[i])
    return [tracks.ids[i] for i in rows]


def scenario_paths(
    roots: list[str | Path], limit: int | None = None, split: str | None = None, exclude_split: str | None = None
) -> list[Path]:
    """Scenario folders (or .json files) under roots, optionally only those in `split` or not in `exclude_split`
    (macformer.data.splits), then the first `limit`."""
    paths = []
    for root in roots:
        root = Path(root)
        if root.suffix == ".json":
            paths.append(root)
        else:  # AV2 scenario folders, or else the .json scenarios that `macformer convert --to json` writes
            paths.extend(list(iter_scenario_dirs(root)) or sorted(root.glob("*.json")))
    if not paths:
        raise ScenarioError(", ".join(map(str, roots)), "holds no scenario")
    paths = splits.select(paths, split, exclude_split)
    if not paths:
        raise ScenarioError(
            ", ".join(map(str, roots)), f"holds no scenario with split={split!r}, exclude_split={exclude_split!r}"
        )
    return paths[:limit] if limit else paths


def evaluate(
    predictors: list,
    paths: list[Path],
    protocol: Protocol,
    agents: str = "focal",
    progress: bool = True,
    corrupt: Callable[[Scenario, int], Scenario] | None = None,
    motion_groups: bool = False,
) -> dict:
    """Every predictor on every window; `corrupt(window, index)` degrades the history first (robustness);
    `motion_groups` adds the same table within each group of `metrics.motion_groups` (report["by_motion"])."""
    per_agent = {p.name: [] for p in predictors}
    # [N] per scored agent: speed at the latest observed step, distance to its final position, heading change to it
    speeds, moved, turned = [], [], []
    seconds = {p.name: 0.0 for p in predictors}
    predictions = {p.name: {} for p in predictors}  # scenario_id -> {track_id: Prediction}
    scored = 0  # windows with at least one agent to score
    for index, path in enumerate(tqdm(paths, desc="eval", unit="scenario", disable=not progress)):
        window = cut_window(load_scenario(path), protocol)
        targets = evaluation_targets(window, agents)
        if not targets:  # e.g. no ground-truth future: nothing to score in this window
            continue
        scored += 1
        rows = [window.tracks.index(t) for t in targets]
        truth = window.tracks.position[rows, window.num_observed :]  # [N, f, 2]
        valid = window.tracks.valid[rows, window.num_observed :]
        latest = latest_observed_step(window.tracks.valid[rows, : window.num_observed])  # [N]
        speeds.append(np.linalg.norm(window.tracks.velocity[rows, latest], axis=-1))
        moved.append(np.linalg.norm(truth[:, -1] - window.tracks.position[rows, latest], axis=-1))
        turned.append(heading_change(window.tracks.heading[rows, latest], window.tracks.heading[rows, -1]))
        if corrupt is not None:
            window = corrupt(window, index)
        for predictor in predictors:
            start = time.perf_counter()
            predicted = predictor.predict(window, targets)
            seconds[predictor.name] += time.perf_counter() - start
            predictions[predictor.name][window.scenario_id] = predicted
            trajectories = np.stack([predicted[t].trajectories for t in targets])  # [N, K, f, 2]
            probabilities = np.stack([predicted[t].probabilities for t in targets])
            per_agent[predictor.name].append(agent_metrics(trajectories, probabilities, truth, valid))
    if not scored:
        where = str(paths[0].parent) if paths else "the data"
        raise ScenarioError(
            where,
            f"none of its {len(paths)} scenario(s) has a {agents} agent observed in the history and at "
            f"the last of the {protocol.future} future steps: there is nothing to score "
            "(`macformer predict` works on scenes without a future)",
        )
    metrics = {name: merge(chunks) for name, chunks in per_agent.items()}  # predictor -> per-agent metrics [N]
    results = {}
    for predictor in predictors:
        results[predictor.name] = summarise(metrics[predictor.name], TABLE_MODES) | {
            "modes": predictor.num_modes,
            "seconds_per_scenario": seconds[predictor.name] / max(len(paths), 1),
        }
    report = {
        "protocol": protocol.name,
        "agents": agents,
        "scenarios": len(paths),
        "results": results,
        "_predictions": predictions,
    }
    if motion_groups:
        report["by_motion"] = by_motion(
            metrics, np.concatenate(speeds), np.concatenate(moved), np.concatenate(turned), TABLE_MODES
        )
    return report


def format_table(report: dict) -> str:
    k = TABLE_MODES
    columns = [f"minADE{k}", f"minFDE{k}", f"MR{k}", f"brier-minFDE{k}", "minADE1", "minFDE1", "top1-hit", "agents"]
    header = "| model | " + " | ".join(columns) + " |"
    lines = [header, "|" + "---|" * (len(columns) + 1)]
    for name, row in report["results"].items():
        cells = [
            str(row[c]) if c == "agents" else "-" if c == "top1-hit" and row["modes"] == 1 else f"{row[c]:.3f}" for c in columns
        ]  # one mode is always its own best: no top-1 hit rate to speak of
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_motion_table(report: dict) -> str:
    """minFDE6 / minFDE1 of every predictor within each motion group (report["by_motion"])."""
    k = TABLE_MODES
    groups = report["by_motion"]
    names = list(next(iter(groups.values())))
    lines = [
        "| agents | share | count | " + " | ".join(f"{name} minFDE{k} / minFDE1" for name in names) + " |",
        "|" + "---|" * (len(names) + 3),
    ]
    for group, rows in groups.items():
        first = rows[names[0]]
        cells = [f"{rows[name][f'minFDE{k}']:.3f} / {rows[name]['minFDE1']:.3f}" if first["agents"] else "-" for name in names]
        lines.append(f"| {group} | {first['share']:.3f} | {first['agents']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_submission(predictions: dict, path: str | Path) -> int:
    """Argoverse 2 challenge layout: one row per (scenario, track, mode) with
    scenario_id, track_id, probability, predicted_trajectory_x, predicted_trajectory_y."""
    columns = {
        name: [] for name in ("scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y")
    }
    for scenario_id, tracks in predictions.items():
        for track_id, prediction in tracks.items():
            for mode, probability in enumerate(prediction.probabilities):
                columns["scenario_id"].append(scenario_id)
                columns["track_id"].append(track_id)
                columns["probability"].append(float(probability))
                columns["predicted_trajectory_x"].append(prediction.trajectories[mode, :, 0].tolist())
                columns["predicted_trajectory_y"].append(prediction.trajectories[mode, :, 1].tolist())
    schema = pa.schema(
        [
            ("scenario_id", pa.string()),
            ("track_id", pa.string()),
            ("probability", pa.float64()),
            ("predicted_trajectory_x", pa.list_(pa.float64())),
            ("predicted_trajectory_y", pa.list_(pa.float64())),
        ]
    )
    pq.write_table(pa.table(columns, schema=schema), path)
    return len(columns["scenario_id"])
