"""Argoverse motion-forecasting metrics (the AV1/AV2 leaderboard definitions).

For each agent the *best* mode is the one with the smallest endpoint error; then
  minFDE_K = its final displacement error,
  minADE_K = its average displacement error (the leaderboard convention: the ADE of the
             best-endpoint mode, not the smallest ADE over modes),
  MR_K     = 1 if minFDE_K > 2.0 m,
  brier-minFDE_K = minFDE_K + (1 - p_best)^2,
  top1-hit = 1 if the most probable mode is the best one (uniform probabilities: 1/K).
The K = 1 metrics use the most probable mode. Agents whose ground truth lacks the final
future step have no endpoint and are not scored.

`by_motion` splits the agents by their speed at the latest observed step, the standing
ones by whether they start (cover STARTS_M or more by the horizon), and the moving ones by
whether they turn (heading change over TURN_DEG by the horizon): urban sets are over half
standing agents, whose errors are centimetres, and most moving agents drive straight on, so a
mean over all agents hides both the moving ones and the turns at junctions.
"""

from __future__ import annotations

import numpy as np

from macformer.thresholds import MISS_THRESHOLD_M, STANDING_SPEED_MPS, TURN_DEG

SPEED_BOUNDS_MPS = (STANDING_SPEED_MPS, 3.0, 8.0)  # standing | creeping or starting | slow urban | fast
STARTS_M = 1.0  # a standing agent that covers this much by the horizon starts


def displacement_errors(trajectories: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ADE [N, K] (over valid steps) and FDE [N, K] (at the final step).

    trajectories [N, K, f, 2], truth [N, f, 2], valid [N, f] (valid[:, -1] must be True).
    """
    error = np.linalg.norm(trajectories - truth[:, None], axis=-1)  # [N, K, f]
    weights = valid[:, None, :].astype(float)
    ade = (error * weights).sum(-1) / weights.sum(-1).clip(min=1.0)
    return ade, error[..., -1]


def agent_metrics(
    trajectories: np.ndarray, probabilities: np.ndarray, truth: np.ndarray, valid: np.ndarray
) -> dict[str, np.ndarray]:
    """Per-agent metrics [N] for predictions [N, K, f, 2] with probabilities [N, K]."""
    ade, fde = displacement_errors(trajectories, truth, valid)
    rows = np.arange(len(fde))
    best = fde.argmin(axis=1)
    top = probabilities.argmax(axis=1)
    min_fde = fde[rows, best]
    return {
        "minADE": ade[rows, best],
        "minFDE": min_fde,
        "MR": (min_fde > MISS_THRESHOLD_M).astype(float),
        "brier-minFDE": min_fde + (1.0 - probabilities[rows, best]) ** 2,
        "ADE1": ade[rows, top],
        "FDE1": fde[rows, top],
        "top1-hit": (top == best).astype(float),
    }


def merge(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per-agent metrics of several batches (from `agent_metrics`) joined into one set."""
    keys = ("minADE", "minFDE", "MR", "brier-minFDE", "ADE1", "FDE1", "top1-hit")
    return {key: np.concatenate([c[key] for c in chunks]) if chunks else np.zeros(0) for key in keys}


def summarise(per_agent: dict[str, np.ndarray], num_modes: int) -> dict[str, float]:
    """Means over agents, named with K (minADE6, ...), plus the agent count."""
    names = {
        "minADE": f"minADE{num_modes}",
        "minFDE": f"minFDE{num_modes}",
        "MR": f"MR{num_modes}",
        "brier-minFDE": f"brier-minFDE{num_modes}",
        "ADE1": "minADE1",
        "FDE1": "minFDE1",
        "top1-hit": "top1-hit",
    }
    count = len(per_agent["minFDE"])
    summary = {names[key]: float(np.mean(values)) if count else float("nan") for key, values in per_agent.items()}
    summary["agents"] = count
    return summary


def heading_change(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """[N] absolute change (rad, 0 to pi) from heading `start` to heading `end`."""
    change = end - start
    return np.abs(np.arctan2(np.sin(change), np.cos(change)))


def turning(speed: np.ndarray, turned: np.ndarray) -> np.ndarray:
    """[N] moving agents (speed in m/s) whose heading changes by more than TURN_DEG (`turned`, rad) by the horizon."""
    return (speed >= STANDING_SPEED_MPS) & (turned > np.radians(TURN_DEG))


def motion_groups(speed: np.ndarray, moved: np.ndarray, turned: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks [N] by current speed (m/s); standing agents by the distance moved by the horizon (m),
    moving ones by the absolute heading change by the horizon (rad)."""
    slow, urban, fast = SPEED_BOUNDS_MPS
    standing = speed < slow
    turns = turning(speed, turned)
    return {
        f"standing (< {slow:g} m/s)": standing,
        f"standing, stays (< {STARTS_M:g} m in the horizon)": standing & (moved < STARTS_M),
        f"standing, starts (>= {STARTS_M:g} m)": standing & (moved >= STARTS_M),
        f"{slow:g}-{urban:g} m/s": ~standing & (speed < urban),
        f"{urban:g}-{fast:g} m/s": (speed >= urban) & (speed < fast),
        f">= {fast:g} m/s": speed >= fast,
        f"moving, turns (> {TURN_DEG:g} deg by the horizon)": turns,
        f"moving, straight on (<= {TURN_DEG:g} deg)": ~standing & ~turns,
    }


def by_motion(
    per_predictor: dict[str, dict[str, np.ndarray]], speed: np.ndarray, moved: np.ndarray, turned: np.ndarray, num_modes: int
) -> dict[str, dict[str, dict]]:
    """group -> predictor -> `summarise` of its per-agent metrics within the group, with the group's share of the agents."""
    return {
        group: {
            name: summarise({key: values[mask] for key, values in metrics.items()}, num_modes)
            | {"share": float(mask.mean()) if len(mask) else float("nan")}
            for name, metrics in per_predictor.items()
        }
        for group, mask in motion_groups(speed, moved, turned).items()
    }
