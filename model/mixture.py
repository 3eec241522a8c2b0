"""Several MacFormers' modes as one prediction: an equal-weight mixture reduced to K modes.

A component is one network, ranked by its own head and, optionally, by more ranking heads of the same network
(re-trained with `macformer train --trainable ranking_head`, so the trajectories are the network's): the heads'
probabilities are averaged. Components may predict different modes (e.g. kinematic modes and lane modes); each
weighs 1/C, and their C x K modes are reduced to K by `reduce_modes`. The module has MacFormer's forward signature
and its `trajectories` / `probabilities` outputs, so the predictor and the ONNX export take it as they take one
network.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from macformer.model.layers import MLP, Linear, TransformerLayer
from macformer.model.macformer import POSITION_SCALE_M, MacFormer
from macformer.thresholds import MISS_THRESHOLD_M


def reduce_modes(
    trajectories: Tensor, weights: Tensor, num_modes: int, radius_m: float = MISS_THRESHOLD_M
) -> tuple[Tensor, Tensor]:
    """M weighted modes per row reduced to K, heaviest first (greedy, as endpoint NMS).

    trajectories [N, M, f, 2], weights [N, M] -> trajectories [N, K, f, 2], probabilities [N, K] by weight.
    Taken heaviest first, a mode whose endpoint lies within `radius_m` of a kept one adds its weight to the nearest
    kept mode; one beyond every kept mode is kept while fewer than K are, and dropped after. Should fewer than K
    stay apart, the absorbed mode farthest from every kept one comes back with its own weight, until K are kept.
    Fixed loops over M and K (no data-dependent control flow), so the export unrolls them.
    """
    m = weights.shape[1]
    weights, order = torch.topk(weights, m, dim=-1)  # [N, M] heaviest first (topk: ONNX has no stable sort)
    trajectories = trajectories.gather(1, order[:, :, None, None].expand_as(trajectories))  # [N, M, f, 2]
    ends = trajectories[:, :, -1]  # [N, M, 2]
    gaps = torch.linalg.vector_norm(ends[:, :, None] - ends[:, None], dim=-1)  # [N, M, M] endpoint distances
    modes = torch.arange(m, device=weights.device)  # [M]
    kept = torch.zeros_like(weights, dtype=torch.bool)  # [N, M]
    owner = torch.full_like(order, -1)  # [N, M]: the kept mode that absorbed each mode, -1 if none
    for i in range(m):
        to_kept = gaps[:, i].masked_fill(~kept, float("inf"))  # [N, M]
        nearest_gap, nearest = to_kept.min(dim=-1)  # [N]
        absorbed = nearest_gap < radius_m
        keep = ~absorbed & (kept.sum(dim=-1) < num_modes)
        kept = kept | ((modes == i) & keep[:, None])
        owner = torch.where((modes == i) & absorbed[:, None], nearest[:, None], owner)
    for _ in range(num_modes - 1):  # at most K - 1 come back: the first mode is always kept
        spare = (owner >= 0) & ~kept  # [N, M]
        room = (kept.sum(dim=-1) < num_modes) & spare.any(dim=-1)  # [N]
        to_kept = gaps.masked_fill(~kept[:, None, :], float("inf")).amin(dim=-1)  # [N, M] each mode to its nearest kept
        back = to_kept.masked_fill(~spare, -1.0).argmax(dim=-1)  # [N]
        returned = (modes == back[:, None]) & room[:, None]  # [N, M]
        kept = kept | returned
        owner = owner.masked_fill(returned, -1)
    absorbed_weight = torch.zeros_like(weights).scatter_add(1, owner.clamp(min=0), weights * (owner >= 0))  # [N, M]
    mass = (weights + absorbed_weight).masked_fill(~kept, float("-inf"))  # [N, M]
    mass, top = torch.topk(mass, num_modes, dim=-1)  # [N, K] the kept modes by weight
    return trajectories.gather(1, top[:, :, None, None].expand(-1, -1, *trajectories.shape[2:])), mass / mass.sum(
        -1, keepdim=True
    )


class PooledRanking(nn.Module):
    """Log-weights [N, C K] of a mixture's pooled modes: the components' own (their heads' probabilities, averaged
    and weighted 1/C) plus a correction read from every pooled mode against all the others.

    Each mode is a token of its component's ranking feature (MacFormer.mode_features, projected to D), its path (mid
    and end points in the target's frame, the same for every component) and its own log-weight; one attention layer
    compares the C x K tokens. The correction's output layer starts at zero, so an untrained pooled ranking is the
    plain mixture."""

    def __init__(self, feature_dims: list[int], dim: int, heads: int, inner: int, ffn_hidden: int):
        super().__init__()
        self.feature_in = nn.ModuleList(Linear(features, dim) for features in feature_dims)
        self.component_embedding = nn.Parameter(torch.randn(len(feature_dims), dim) * 0.02)
        self.mode_embed = MLP(4 + 1, dim, dim)  # mid point, end point (x, y each) and the log-weight
        self.compare = TransformerLayer(dim, heads, inner, ffn_hidden)
        self.correction = Linear(dim, 1)
        nn.init.zeros_(self.correction.weight)
        nn.init.zeros_(self.correction.bias)

    def forward(self, features: list[Tensor], paths: Tensor, log_weights: Tensor) -> Tensor:
        """features[c] [N, K, F_c], paths [N, C K, 4] (metres), log_weights [N, C K] -> log-weights [N, C K]."""
        tokens = torch.cat(
            [
                project(feature) + embedding
                for project, feature, embedding in zip(self.feature_in, features, self.component_embedding)
            ],
            dim=1,
        )  # [N, C K, D]
        tokens = tokens + self.mode_embed(torch.cat([paths / POSITION_SCALE_M, log_weights[..., None]], dim=-1))
        return log_weights + self.correction(self.compare(tokens))[..., 0]


class ModeMixture(nn.Module):
    """components[c] = [network, more ranking heads of it ...]: each component's modes with the mean probability of
    its heads, weighted 1/C, optionally re-weighted by a pooled ranking, reduced to K modes."""

    def __init__(self, components: list[list[MacFormer]], merge_radius_m: float = MISS_THRESHOLD_M):
        super().__init__()
        if len(components) < 2:
            raise ValueError(f"a mixture needs at least two components, got {len(components)}")
        self.components = nn.ModuleList(nn.ModuleList(component) for component in components)
        self.config = components[0][0].config  # the contract's fields (protocol, K) are every component's
        self.merge_radius_m = merge_radius_m
        self.pooled_ranking: PooledRanking | None = None
        networks = [network for network, *_ in components]
        for network in networks[1:]:
            if (network.config.num_modes, network.config.proto) != (self.config.num_modes, self.config.proto):
                raise ValueError("mixture components must predict the same number of modes on the same protocol")
        # The component whose encoding each decodes: the first with the same encoder (often all of them, e.g. networks
        # that differ only in their anchors and heads), so a shared encoder runs once.
        self.encoder_sources = tuple(
            next(j for j in range(c + 1) if network.shares_encoder(networks[j])) for c, network in enumerate(networks)
        )

    def add_pooled_ranking(self) -> PooledRanking:
        """A fresh pooled ranking (the plain mixture until trained); the components' heads must read mode features."""
        networks = [network for network, *_ in self.components]
        if any(network.config.ranking_head != "mode_state" for network in networks):
            raise ValueError(
                "a pooled ranking reads the components' mode features: every component needs the mode_state ranking head"
            )
        c = self.config
        self.pooled_ranking = PooledRanking(
            [4 * network.config.dim for network in networks], c.dim, c.heads, c.attention_dim, c.ffn_hidden
        )
        return self.pooled_ranking

    def ranking_head_parameters(self) -> list[nn.Parameter]:
        """What `macformer train --trainable ranking_head` trains in a mixture: its pooled ranking alone."""
        return list(self.pooled_ranking.parameters()) if self.pooled_ranking is not None else []

    def score_modes(self, log_weights: Tensor, paths: Tensor, **features: Tensor) -> Tensor:
        """The pooled ranking's log-weights [N, C K] from ranking_inputs' tensors (features_c [N, K, F_c])."""
        return self.pooled_ranking([features[f"features_{c}"] for c in range(len(features))], paths, log_weights)

    def forward(
        self,
        agent_history: Tensor,
        agent_valid: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
        target_slots: Tensor | None = None,
    ) -> dict:
        """MacFormer's inputs; returns trajectories [G, Bt, K, f, 2] (packing frame) and probabilities [G, Bt, K];
        with a pooled ranking also what training it needs: the pooled modes' local_states [G, Bt, C K, f, 5], the
        ranking_inputs, target_slots and the (first component's, the same for all) target frames."""
        trajectories, weights, outputs, encodings = [], [], [], {}
        for c, (network, *heads) in enumerate(self.components):
            source = self.encoder_sources[c]
            if source == c:
                encodings[c] = network.encode(agent_history, agent_valid, lane_points, lane_valid, target_slots)
                out = network.decode(encodings[c])
            else:  # the same encoder's answer, decoded from this network's own anchors
                out = network.decode(network.reanchored(encodings[source]))
            probabilities = out["probabilities"]  # [G, Bt, K]
            for head in heads:  # the same modes ranked by another head of this network
                logits = head.score_modes(**out["ranking_inputs"])  # [N, K]
                probabilities = probabilities + torch.softmax(logits.float(), dim=-1).reshape(probabilities.shape)
            trajectories.append(out["trajectories"])
            weights.append(probabilities / (len(heads) + 1) / len(self.components))
            outputs.append(out)
        pooled = torch.cat(trajectories, dim=2)  # [G, Bt, C K, f, 2]
        g, bt, _, f, _ = pooled.shape
        k = self.config.num_modes
        pooled_weights = torch.cat(weights, dim=2).flatten(0, 1)  # [N, C K]
        extra = {}
        if self.pooled_ranking is not None:
            local = torch.cat([out["local_states"] for out in outputs], dim=2)  # [G, Bt, C K, f, 5]
            ranking_inputs = {
                "log_weights": torch.log(pooled_weights.clamp(min=1e-12)),
                "paths": torch.cat([out["ranking_inputs"]["path"][..., :4] for out in outputs], dim=1),  # [N, C K, 4] mid, end
                **{
                    f"features_{c}": network.mode_features(**out["ranking_inputs"])
                    for c, ((network, *_), out) in enumerate(zip(self.components, outputs))
                },
            }
            pooled_weights = torch.softmax(self.score_modes(**ranking_inputs).float(), dim=-1)
            extra = {
                "local_states": local,
                "ranking_inputs": ranking_inputs,
                "target_slots": outputs[0]["target_slots"],
                "geometry": outputs[0]["geometry"],
            }
        reduced, probabilities = reduce_modes(pooled.flatten(0, 1), pooled_weights, k, self.merge_radius_m)
        return {"trajectories": reduced.reshape(g, bt, k, f, 2), "probabilities": probabilities.reshape(g, bt, k), **extra}
