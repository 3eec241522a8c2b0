"""What each loss term does: its gradient at the shared encoder and at each head, and how the ranking fares.

    python -m macformer.benchmarks.loss_balance [--model CKPT.pt | --recipe paper|deploy] \
        [--data DIR ...] [--agents scored] [--samples 64] [--json OUT]

For one batch of real samples, every term of the model's training loss is differentiated
on its own, and the gradient norm is reported per parameter group: the shared encoder
(coupled layer, social interaction, context fusion) and each head. A term whose norm at
the shared layers is orders of magnitude below another's barely shapes the features.
Beside it: the probability head's entropy (uniform: ln K), the probability it gives the
mode closest to the truth, and its top-1 hit rate (how often its most probable mode is
the one minFDE scores; uniform: 1/K). Last, the regression term by the targets' current
speed, under each regression loss the balanced recipe offers: how far the best mode is, and
how hard the term pulls it (the norm of its gradient at the best mode's positions, summed
over the steps: 1 = a unit pull at every step). Under smooth-L1 (beta 1 m) a target whose
best mode is 5 cm off pulls 20x less than one a metre off, which is most standing agents.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from macformer import shared_data_dir
from macformer.evaluation.metrics import SPEED_BOUNDS_MPS
from macformer.evaluation.runner import scenario_paths
from macformer.model.checkpoint import load_checkpoint
from macformer.model.config import RECIPES, REGRESSION_LOSSES, preset
from macformer.model.dataset import collate, samples_of_scenario
from macformer.model.losses import local_future, mtos_loss, winner_takes_all
from macformer.model.macformer import MacFormer
from macformer.model.train import _predict_targets, _to_tensors

RESULTS = Path(__file__).resolve().parent / "results"
# The shipped mixture's kinematic network (its component 0): the probe measures one network's training losses.
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "model" / "checkpoints" / "macformer-s-av1-kinematic.pt"
# Parameter groups by the first part of a parameter's name.
GROUPS = {
    "shared": ("time_embedding", "agent_embed", "point_embed", "topo_gate", "relative_embed", "motion_gate", "map_fuse",
               "agent_temporal", "agent_social", "map_social", "fusion"),
    "reference": ("mode_tokens", "mode_embedding", "token_fuse", "reference_cross", "reference_self", "direct_modes"),
    "decoder": ("z_couple", "z_capture", "decoder_in", "decoder_lstm", "decoder_out"),
    "ranking": ("probability_head", "mode_path_embed", "lead_embed"),
    "couple": ("couple_attention", "couple_head"),
    "capture": ("capture_head",),
}
SPEED_BUCKETS_MPS = (0.0, *SPEED_BOUNDS_MPS)  # lower bounds, as `macformer eval --by-motion` groups the agents
# "top1" is measured unweighted, whether or not the config trains on it (--top1-weight).
TERMS = {"paper": ("gmm", "margin", "couple", "capture"),
         "balanced": ("regression", "top1", "attributes", "ranking", "couple", "capture")}


def group_of(name: str) -> str:
    first = name.split(".")[0]
    return next(group for group, prefixes in GROUPS.items() if first in prefixes)


def gradient_norms(model: MacFormer, terms: dict, names: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """{term: {group: L2 norm of d term / d parameters of the group}}."""
    params = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    norms = {}
    for term in names:
        grads = torch.autograd.grad(terms[term], [p for _, p in params], retain_graph=True, allow_unused=True)
        squares = dict.fromkeys(GROUPS, 0.0)
        for (name, _), grad in zip(params, grads):
            if grad is not None:
                squares[group_of(name)] += float(grad.double().pow(2).sum())
        norms[term] = {group: math.sqrt(value) for group, value in squares.items()}
    return norms


@torch.no_grad()
def ranking_stats(outputs: dict, batch: dict) -> dict[str, float]:
    """Entropy, p(closest mode) and top-1 hit rate of the probabilities, over targets with a future."""
    target, valid, _ = local_future(batch["agent_future"], batch["future_valid"], outputs)
    probabilities = outputs["probabilities"]
    closest = winner_takes_all(outputs["local_states"], probabilities, target, valid)["closest"]  # [G, Bt]
    keep = valid.any(-1)
    p = probabilities[keep].double()  # [N, K]
    entropy = -(p * p.clamp(min=1e-12).log()).sum(-1)
    hit = (p.argmax(-1) == closest[keep]).double()
    return {"entropy": float(entropy.mean()), "uniform_entropy": math.log(p.shape[-1]),
            "p_closest": float(p.gather(-1, closest[keep][:, None]).mean()), "top1_hit_rate": float(hit.mean()),
            "top1_mode_share": torch.bincount(p.argmax(-1), minlength=p.shape[-1]).double().div(len(p)).tolist()}


def regression_by_speed(outputs: dict, batch: dict, regression: str) -> list[dict]:
    """Per bucket of the targets' current speed: their share, the best mode's ADE and the pull of the regression term."""
    target, valid, _ = local_future(batch["agent_future"], batch["future_valid"], outputs)
    local_states = outputs["local_states"]  # [G, 1, K, f, 5]
    terms = winner_takes_all(local_states, outputs["probabilities"], target, valid, regression=regression)
    keep = valid.any(-1)  # [G, 1]
    # Each target's own term, summed rather than averaged: every target's gradient at its own outputs.
    gradient = torch.autograd.grad((terms["regression"] * keep).sum(), local_states, retain_graph=True)[0][..., :2]
    pull = torch.linalg.vector_norm(gradient, dim=-1).sum(dim=(-1, -2))[keep]  # [N]: summed over modes (the best only) and steps
    # The best mode's ADE is the distance loss of that mode (the loss picks its best mode by ADE).
    best_distance = winner_takes_all(local_states.detach(), outputs["probabilities"], target, valid, regression="distance")
    ade = best_distance["regression"][keep]  # [N]
    h = batch["agent_valid"].shape[-1]
    speed = torch.linalg.vector_norm(batch["agent_history"][:, 0, h - 1, 3:5], dim=-1)[keep[:, 0]]  # [N] m/s, the target's now
    bucket = torch.bucketize(speed, torch.tensor(SPEED_BUCKETS_MPS[1:], dtype=speed.dtype), right=True)
    rows = []
    for i, low in enumerate(SPEED_BUCKETS_MPS):
        inside = bucket == i
        high = f"{SPEED_BUCKETS_MPS[i + 1]:g}" if i + 1 < len(SPEED_BUCKETS_MPS) else ""
        n = int(inside.sum())
        rows.append({"speed_mps": f"{low:g}-{high}", "targets": n, "share_of_targets": n / max(len(speed), 1),
                     "best_mode_ade_m": float(ade[inside].mean()) if n else None,
                     "pull_per_target": float(pull[inside].mean()) if n else None,
                     "share_of_pull": float(pull[inside].sum() / pull.sum().clamp(min=1e-12))})
    return rows


def probe(model: MacFormer, batch: dict) -> dict:
    model.train()
    outputs = _predict_targets(model, batch)
    mask = torch.ones(outputs["probabilities"].shape[:2], dtype=torch.bool)
    terms = mtos_loss(outputs, batch["agent_future"], batch["future_valid"], mask, model.config)
    names = TERMS[model.config.losses]
    return {"config": {k: model.config.to_dict()[k] for k in ("dim", "anchor", "ranking_head", "losses")},
            "loss": {name: float(terms[name].detach()) for name in (*names, "total")},
            "gradient_norm": gradient_norms(model, terms, names), "ranking": ranking_stats(outputs, batch),
            "regression_by_speed": {loss: regression_by_speed(outputs, batch, loss) for loss in REGRESSION_LOSSES}}


def format_report(report: dict) -> str:
    groups = list(GROUPS)
    lines = [f"| term | loss | {' | '.join(groups)} |", "|---|---|" + "---|" * len(groups)]
    for term, norms in report["gradient_norm"].items():
        lines.append(f"| {term} | {report['loss'][term]:.3f} | " + " | ".join(f"{norms[g]:.3g}" for g in groups) + " |")
    r = report["ranking"]
    lines.append(f"\nentropy {r['entropy']:.3f} (uniform {r['uniform_entropy']:.3f}), p(closest mode) {r['p_closest']:.3f}, "
                 f"top-1 hit rate {r['top1_hit_rate']:.3f}, share of each mode as top-1 {[round(x, 2) for x in r['top1_mode_share']]}")
    lines.append("\nregression term by the target's current speed (pull: gradient norm at the best mode, summed over steps)")
    lines.append("| loss | speed (m/s) | targets | best-mode ADE (m) | pull per target | share of pull |")
    lines.append("|---|---|---|---|---|---|")
    for loss, rows in report["regression_by_speed"].items():
        for row in rows:
            if row["targets"]:
                lines.append(f"| {loss} | {row['speed_mps']} | {row['targets']} ({row['share_of_targets']:.0%}) | "
                             f"{row['best_mode_ade_m']:.3f} | {row['pull_per_target']:.3f} | {row['share_of_pull']:.0%} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m macformer.benchmarks.loss_balance", description=__doc__.splitlines()[0])
    source = p.add_mutually_exclusive_group()
    source.add_argument("--model", default=None, help=f"checkpoint to probe (default: the shipped {DEFAULT_MODEL.name})")
    source.add_argument("--recipe", choices=sorted(RECIPES), help="probe a freshly initialised MacFormer-S of this recipe instead")
    p.add_argument("--data", nargs="+", default=None, help="AV2 folders (default: ../shared/data/ngsim/train)")
    p.add_argument("--agents", choices=("focal", "scored"), default="scored")
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=str(RESULTS / "loss_balance.json"))
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    if args.recipe:
        model, label = MacFormer(preset("S", args.recipe)), f"fresh MacFormer-S, recipe {args.recipe}"
    else:
        model, _ = load_checkpoint(args.model or DEFAULT_MODEL)
        label = str(args.model or DEFAULT_MODEL)
    data = args.data or [shared_data_dir() / "ngsim" / "train"]
    samples = []
    for path in scenario_paths(data):
        samples.extend(samples_of_scenario(path, model.config.protocol, args.agents))
        if len(samples) >= args.samples:
            break
    batch = _to_tensors(collate(samples[: args.samples]), "cpu")
    report = {"model": label, "data": [str(d) for d in data], "agents": args.agents, "samples": min(len(samples), args.samples),
              **probe(model, batch)}
    print(f"{label}: {report['samples']} {args.agents} agents of {', '.join(map(str, data))}\n" + format_report(report))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
