"""The multi-task optimisation strategy (MTOS) losses, exactly as in the paper.

L = L_primary + L_couple + L_capture, with
  L_primary = L_gmm + L_m:
    L_gmm = -log sum_i p_i exp(-1/2 ||Y_i - Y_gt||^2)   (unit-variance GMM over the whole
            future, all 5 motion attributes [x, y, cos a, sin a, v])
    L_m   = 1/(K-1) sum_{i != best} max(0, p_i + 1/K - p_best)   (max margin, best = the
            mode closest to the ground truth)
  L_couple  = ||R - R_gt||^2 with R_gt = phi(Y_gt, M)   (coupled motion task)
  L_capture = smooth-L1(J - Y_gt[x, y])                  (motion capture task)
The "balanced" losses of the deployment recipe (`MacFormerConfig.losses`) keep the three
tasks but put every term in comparable units, so that no term drowns the others in the
shared layers:
  L_regression = smooth-L1 of the best mode's positions (winner takes all, by ADE), metres per step, or
                 (`regression_loss="distance"`) the best mode's Euclidean error per step, its ADE
  L_attributes = smooth-L1 of the best mode's cos a, sin a, v, per step
  L_ranking    = cross-entropy of the probabilities on the mode with the smallest endpoint error
  L_couple     = the coupled-motion L2 with distances in units of COUPLE_DISTANCE_SCALE_M
  L_capture    = as in the paper (already metres per step)
Each term is first averaged within a target (over its observed future steps and
segments), then over the targets that count (`loss_mask`), so every target weighs the
same and data-parallel ranks with equal batch sizes average to the single-process loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from macformer.model import geometry
from macformer.model.config import MacFormerConfig


def local_future(agent_future: Tensor, future_valid: Tensor, outputs: dict) -> tuple[Tensor, Tensor, Tensor]:
    """Targets' ground truth in their own frames.

    agent_future [G, A, f, 5] (packing frame, AGENT_STATE), future_valid [G, A, f].
    Returns Y_gt [G, Bt, f, 5] = [x, y, cos a, sin a, v], its mask [G, Bt, f] and the
    packing-frame future positions [G, Bt, f, 2].
    """
    slots = outputs["target_slots"]
    f = agent_future.shape[2]
    future = torch.gather(agent_future, 1, slots[..., None, None].expand(-1, -1, f, agent_future.shape[-1]))  # [G, Bt, f, 5]
    valid = torch.gather(future_valid, 1, slots[..., None].expand(-1, -1, f))  # [G, Bt, f]
    geo = outputs["geometry"]
    xy = geometry.to_frame(future[..., :2], geo["origin"], geo["heading"])
    heading = future[..., 2] - geo["heading"][..., None]
    speed = torch.linalg.vector_norm(future[..., 3:5], dim=-1)
    states = torch.cat([xy, torch.cos(heading)[..., None], torch.sin(heading)[..., None], speed[..., None]], dim=-1)
    return torch.where(valid[..., None], states, torch.zeros_like(states)), valid, future[..., :2]


def _masked_mean(values: Tensor, mask: Tensor, dims: tuple[int, ...] | None = None) -> Tensor:
    """Mean of values where mask, over `dims` (all if None); 0 where nothing is masked in."""
    weights = mask.to(values.dtype)
    if dims is None:
        return (values * weights).sum() / weights.sum().clamp(min=1.0)
    return (values * weights).sum(dims) / weights.sum(dims).clamp(min=1.0)


def gmm_and_margin(local_states: Tensor, probabilities: Tensor, target: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-target L_gmm [...], L_m [...] and the index of the closest mode [...].

    local_states [..., K, f, 5], probabilities [..., K], target [..., f, 5], valid [..., f].
    """
    k = probabilities.shape[-1]
    step_mask = valid[..., None, :, None].to(local_states.dtype)  # [..., 1, f, 1]
    squared = ((local_states - target[..., None, :, :]) ** 2 * step_mask).sum(dim=(-1, -2))  # [..., K]
    log_p = torch.log(probabilities.clamp(min=1e-12))
    gmm = -torch.logsumexp(log_p - 0.5 * squared, dim=-1)
    position_error = (((local_states[..., :2] - target[..., None, :, :2]) ** 2).sum(-1) * step_mask[..., 0]).sum(-1)  # [..., K]
    best = position_error.argmin(dim=-1)
    p_best = torch.gather(probabilities, -1, best[..., None])
    violations = F.relu(probabilities + 1.0 / k - p_best)  # [..., K]; the best mode itself gives exactly 1/K
    margin = (violations.sum(-1) - 1.0 / k) / max(k - 1, 1)
    return gmm, margin, best


COUPLE_DISTANCE_SCALE_M = 10.0  # balanced L_couple: distances to segments (up to 50 m) in tens of metres


def _at_mode(per_mode: Tensor, mode: Tensor) -> Tensor:
    """per_mode [..., K, f] at each target's mode [...]: [..., f]."""
    return torch.gather(per_mode, -2, mode[..., None, None].expand(mode.shape + (1, per_mode.shape[-1])))[..., 0, :]


def _displacement(local_states: Tensor, target: Tensor) -> Tensor:
    """Each mode's position error [..., K, f] (metres) of local_states [..., K, f, 5] against target [..., f, 5]."""
    return torch.linalg.vector_norm(local_states[..., :2] - target[..., None, :, :2], dim=-1)


def _final_error(displacement: Tensor, valid: Tensor) -> Tensor:
    """Each mode's error [..., K] at the last observed future step (valid [..., f]) of displacement [..., K, f]:
    what minFDE scores, so the ranking's target."""
    steps = torch.arange(valid.shape[-1], device=valid.device)
    last = torch.where(valid, steps, 0).amax(dim=-1)  # [...]
    return torch.gather(displacement, -1, last[..., None, None].expand(displacement.shape[:-1] + (1,)))[..., 0]


def endpoint_errors(local_states: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Each mode's endpoint error [..., K] (metres, no gradient): what the balanced losses rank towards.
    local_states [..., K, f, 5], target [..., f, 5], valid [..., f]."""
    return _final_error(_displacement(local_states, target), valid).detach()


def ranking_cross_entropy(probabilities: Tensor, final_error: Tensor) -> Tensor:
    """Per-target L_ranking [...]: cross-entropy of probabilities [..., K] on the mode with the smallest endpoint error
    final_error [..., K] (metres)."""
    ranking_target = F.one_hot(final_error.argmin(dim=-1), probabilities.shape[-1]).to(probabilities.dtype)  # [..., K]
    return -(ranking_target * torch.log(probabilities.clamp(min=1e-12))).sum(-1)


def winner_takes_all(
    local_states: Tensor, probabilities: Tensor, target: Tensor, valid: Tensor, regression: str = "smooth_l1"
) -> dict:
    """Per-target balanced primary terms [...] and the mode each is trained towards.

    local_states [..., K, f, 5], probabilities [..., K], target [..., f, 5], valid [..., f];
    regression: "smooth_l1" per coordinate (beta 1 m) or "distance" (Euclidean, metres per step).
    """
    step_mask = valid[..., None, :].expand(local_states.shape[:-1])  # [..., K, f]
    displacement = _displacement(local_states, target)  # [..., K, f]
    best = _masked_mean(displacement, step_mask, dims=(-1,)).argmin(dim=-1)  # [...] by ADE: the whole path counts
    final_error = _final_error(displacement, valid)  # [..., K]
    closest = final_error.argmin(dim=-1)
    smooth = F.smooth_l1_loss(
        local_states, target[..., None, :, :].expand_as(local_states), reduction="none", beta=1.0
    )  # [..., K, f, 5]
    position_error = displacement if regression == "distance" else smooth[..., :2].sum(-1)  # [..., K, f]
    return {
        "regression": _masked_mean(_at_mode(position_error, best), valid, dims=(-1,)),
        "attributes": _masked_mean(_at_mode(smooth[..., 2:].sum(-1), best), valid, dims=(-1,)),
        "ranking": ranking_cross_entropy(probabilities, final_error),
        "best": best,
        "closest": closest,
    }


def mtos_loss(outputs: dict, agent_future: Tensor, future_valid: Tensor, loss_mask: Tensor, config: MacFormerConfig) -> dict:
    """The total loss and each term. loss_mask [G, Bt]: targets that are trained on."""
    target, valid, future_xy = local_future(agent_future, future_valid, outputs)
    counts = loss_mask & valid.any(dim=-1)  # [G, Bt]
    if config.losses == "balanced":
        primary = winner_takes_all(outputs["local_states"], outputs["probabilities"], target, valid, config.regression_loss)
        terms = {name: _masked_mean(primary[name], counts) for name in ("regression", "attributes", "ranking")}
        terms["primary"] = terms["regression"] + terms["attributes"] + terms["ranking"]
    else:
        gmm, margin, _ = gmm_and_margin(outputs["local_states"], outputs["probabilities"], target, valid)
        terms = {"gmm": _masked_mean(gmm, counts), "margin": _masked_mean(margin, counts)}
        terms["primary"] = terms["gmm"] + terms["margin"]
    total = terms["primary"]

    step_mask = valid & counts[..., None]  # [G, Bt, f]
    capture = F.smooth_l1_loss(outputs["motion_capture"], target[..., :2], reduction="none", beta=1.0).sum(-1)  # [G, Bt, f]
    terms["capture"] = _masked_mean(_masked_mean(capture, step_mask, dims=(-1,)), counts)
    if config.capture_loss:
        total = total + terms["capture"]

    geo = outputs["geometry"]
    with torch.no_grad():
        coupled_target, coupled_valid = geometry.relative_motions(
            future_xy, step_mask, geo["segment_xy"], geo["map_valid"], geo["heading"]
        )
    couple_error = outputs["coupled_motion"] - coupled_target  # [G, Bt, M, f, 3] = [dist, cos b, sin b]
    if config.losses == "balanced":
        couple_error = couple_error / couple_error.new_tensor([COUPLE_DISTANCE_SCALE_M, 1.0, 1.0])
    couple = (couple_error**2).sum(-1)  # [G, Bt, M, f]
    terms["couple"] = _masked_mean(_masked_mean(couple, coupled_valid, dims=(-2, -1)), counts & coupled_valid.flatten(-2).any(-1))
    if config.couple_loss:
        total = total + terms["couple"]
    terms["total"] = total
    return terms
