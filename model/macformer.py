"""MacFormer: map-agent coupled transformer (Feng et al., RA-L 2023).

Shapes: G scenes, A = 32 agent slots per scene, Bt targets per scene (Bt = A for joint
prediction: every agent is a target in its own frame and context for the others; Bt = 1
for single prediction), N = G*Bt, T = h + f timestamps, M = N_m segments per target,
P = P_m points, K modes, D feature dim.

Pipeline (paper Fig. 2):
  coupled layer      agent motion + PE + MLP             -> F_A  [N, T, A, D]
                     TopoGate(map) (+) MotionGate(r_H)    -> F_C  [N, T, M, D]
  social interaction temporal + social self-attention (agents), self-attention (segments)
  context fusion     bilateral query (or stack attention) -> F_A, F_C encoded
  MTOS decoder       coupled motion R [N, M, f, 3], motion capture J [N, f, 2],
                     reference extractor F_psi [N, T, K, D],
                     Y = LSTM(MLP([F_psi, Pool(Z)])) [N, K, f, 5], P = softmax(MLP(F_psi)) [N, K]
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from macformer.data.scenario import TIMESTEP_S
from macformer.model import geometry
from macformer.model.config import MacFormerConfig
from macformer.model.layers import MLP, BilateralQuery, Linear, MultiScaleNode, StackAttention, TransformerLayer, linear_of_concat

POSITION_SCALE_M = 10.0  # metres per unit of the ranking head's path inputs
RANKING_HEAD_MODULES = ("probability_head.", "mode_path_embed.", "mode_compare")  # parameter name prefixes
# What MacFormer.encode computes with and depends on: two networks equal in these decode one encoding (shares_encoder).
ENCODER_MODULES = (
    "time_embedding",
    "agent_embed",
    "point_embed",
    "topo_gate",
    "relative_embed",
    "motion_gate",
    "map_fuse",
    "agent_temporal",
    "agent_social",
    "map_social",
    "fusion",
    "mode_tokens",
    "mode_embedding",
    "token_fuse",
    "reference_cross",
    "reference_self",
    "direct_modes",
    "couple_attention",
    "couple_head",
)
ENCODER_FIELDS = (
    "dim",
    "heads",
    "attention_dim",
    "ffn_multiplier",
    "num_modes",
    "protocol",
    "num_segments",
    "points_per_segment",
    "point_attributes",
    "msn_kernels",
    "dropout",
    "context_fusion",
    "relative_motions",
    "reference_extractor",
)


def masked_max(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Max over `dim` of x [..., L, ..., D] where mask (x's shape without D) is True; 0 if none."""
    filled = x.masked_fill(~mask[..., None], float("-inf")).amax(dim=dim)
    return filled.masked_fill(torch.isinf(filled), 0.0)


def drop_unused_segments(index: Tensor, selected: Tensor) -> tuple[Tensor, Tensor]:
    """Cut the segment slots that no target uses: index, selected [G, Bt, N_m] -> [G, Bt, M].

    Each target's nearest segments come sorted by distance, so its selected ones are a
    prefix of its N_m slots, and M = the longest prefix (at least 1) keeps every selected
    segment. Exact: an unselected slot is masked everywhere. On sparse maps most of the 128
    slots are padding (81 % in the AV2 fixture), and every map-branch tensor scales with M.
    """
    used = selected.sum(dim=-1).amax(dim=(0, 1)).clamp(min=1).item()  # data-dependent: a dynamic size in the exported graph
    torch._check(used >= 1)
    torch._check(used <= index.shape[-1])
    return index[..., :used], selected[..., :used]


class MacFormer(nn.Module):
    def __init__(self, config: MacFormerConfig):
        super().__init__()
        self.config = config
        d, kernels = config.dim, config.msn_kernels
        attention = (config.heads, config.attention_dim, config.ffn_hidden)  # heads, inner width, FFN hidden
        self.time_embedding = nn.Parameter(torch.randn(config.num_timesteps, d) * 0.02)  # PE per timestamp

        # Coupled layer: agents ([x, y, cos a, sin a, v] + observed flag) and the coupled map.
        self.agent_embed = MLP(5 + 1, d, d)
        self.point_embed = MLP(config.point_attributes, d, d)
        self.topo_gate = MultiScaleNode(d, kernels)  # spatial MSN over the P_m points
        if config.relative_motions:
            self.relative_embed = MLP(3 + 1, d, d)  # [dist, cos b, sin b] + observed flag
            self.motion_gate = MultiScaleNode(d, kernels)  # temporal MSN over T
            self.map_fuse = MLP(2 * d, d, d)

        # Social interaction within each domain.
        self.agent_temporal = TransformerLayer(d, *attention, config.dropout)
        self.agent_social = TransformerLayer(d, *attention, config.dropout)
        self.map_social = TransformerLayer(d, *attention, config.dropout)

        # Context fusion.
        fusion = BilateralQuery if config.context_fusion == "bilateral" else StackAttention
        self.fusion = fusion(d, *attention)

        # Map-conditioned decoder.
        if config.reference_extractor:
            self.mode_tokens = nn.Parameter(torch.randn(config.num_modes, d) * 0.02)
            self.mode_embedding = nn.Parameter(torch.randn(config.num_modes, d) * 0.02)
            self.token_fuse = Linear(2 * d, d)
            self.reference_cross = TransformerLayer(d, *attention, config.dropout, few_queries=True)  # K tokens over M segments
            self.reference_self = TransformerLayer(d, *attention, config.dropout)
        else:
            self.direct_modes = MLP(d, d, config.num_modes * d)

        # MTOS heads.
        self.couple_attention = TransformerLayer(d, *attention, config.dropout)
        self.couple_head = MLP(d, d, 3)
        self.capture_head = MLP(d, d, 2)
        self.z_couple = MLP(3, d // 2, d // 2)
        self.z_capture = MLP(2, d // 2, d // 2)
        self.decoder_in = MLP(2 * d, d, d)
        self.decoder_lstm = nn.LSTM(d, d, batch_first=True)
        self.decoder_out = Linear(d, 5)
        if config.anchor != "none":  # offsets from the anchors start near zero: "keep going" is the easy output
            nn.init.normal_(self.decoder_out.weight, std=0.01)
            nn.init.zeros_(self.decoder_out.bias)
        if config.ranking_head == "mode_state":
            # Each mode is scored from what distinguishes it: its reference feature, its decoder
            # state and its path (mid and end points, and the end point against its anchor),
            # next to the target's own encoded state at the current step.
            self.mode_path_embed = MLP(6, d, d)
            self.probability_head = MLP(4 * d, d, 1)
            if config.mode_comparison:  # a correction from the other modes, zero at first: a fine-tuned head starts as its source
                self.mode_compare_in = Linear(4 * d, d)
                self.mode_compare = TransformerLayer(d, *attention, config.dropout)
                self.mode_compare_out = Linear(d, 1)
                nn.init.zeros_(self.mode_compare_out.weight)
                nn.init.zeros_(self.mode_compare_out.bias)
        else:
            self.probability_head = MLP(d, d, 1)

    def ranking_head_parameters(self) -> list[nn.Parameter]:
        """The parameters that only the mode probabilities depend on (`macformer train --trainable ranking_head`)."""
        return [p for name, p in self.named_parameters() if name.startswith(RANKING_HEAD_MODULES)]

    # --- geometry ------------------------------------------------------------------

    def coupled_inputs(
        self, agent_history: Tensor, agent_valid: Tensor, lane_points: Tensor, lane_valid: Tensor, target_slots: Tensor
    ) -> dict:
        """Agent-centric inputs (see runtime/reference_geometry.py) of the Bt targets of each of G scenes.

        target_slots [G, Bt]: which agent slots to predict (all 32 for joint prediction).
        """
        h = agent_valid.shape[-1]
        agent_origin, heading, present = geometry.agent_frames(agent_history, agent_valid)  # [G, A, ...]
        origin = torch.gather(agent_origin, 1, target_slots[..., None].expand(-1, -1, 2))  # [G, Bt, 2]
        heading = torch.gather(heading, 1, target_slots)  # [G, Bt]
        target_present = torch.gather(present, 1, target_slots)  # [G, Bt]
        # Gathered whole, then sliced: other runtimes (OpenVINO) want GatherElements indices of the data's shape.
        target_state = torch.gather(agent_history, 1, target_slots[..., None, None].expand(-1, -1, h, agent_history.shape[-1]))
        target_xy = target_state[..., :2]  # [G, Bt, h, 2]
        target_valid = torch.gather(agent_valid, 1, target_slots[..., None].expand(-1, -1, h))  # [G, Bt, h]
        index, selected = geometry.select_segments(lane_points, lane_valid, origin, target_present, self.config.num_segments)
        index, selected = drop_unused_segments(index, selected)  # [G, Bt, M <= N_m]
        map_points, map_valid, segment_xy = geometry.map_features(lane_points, lane_valid, index, selected, origin, heading)
        relative, relative_valid = geometry.relative_motions(target_xy, target_valid, segment_xy, map_valid, heading)
        motion = geometry.agent_motion(agent_history, agent_valid, origin, heading, target_present)  # [G, Bt, A, h, 5]
        return {
            **self.anchor_inputs(target_state, target_valid, heading, map_points, map_valid),
            "target_state": target_state,  # [G, Bt, h, 5] packing frame
            "target_valid": target_valid,  # [G, Bt, h]
            "origin": origin,  # [G, Bt, 2]
            "heading": heading,  # [G, Bt]
            "context_agents": geometry.context_agents(agent_origin, present, origin),  # [G, Bt, A]
            "segment_index": index,  # [G, Bt, M]: pool slot of each selected segment
            "motion": motion,  # [G, Bt, A, h, 5]
            "map_points": map_points,  # [G, Bt, M, P, 15]
            "map_valid": map_valid,  # [G, Bt, M, P]
            "segment_xy": segment_xy,  # [G, Bt, M, P, 2] packing frame
            "relative_motion": relative,  # [G, Bt, M, h, 3]
            "relative_valid": relative_valid,  # [G, Bt, M, h]
        }

    def anchor_inputs(
        self, target_state: Tensor, target_valid: Tensor, heading: Tensor, map_points: Tensor, map_valid: Tensor
    ) -> dict:
        """Each target's own rollouts, in its frame: anchors [G, Bt, 1 or K, f, 2] (the first keeps the speed) and
        velocity [G, Bt, 2]; none for the paper's decoder and head. The only inputs that depend on the decoder's
        config (anchor and lane switches), so a network with other anchors can decode another's encoding."""
        cfg = self.config
        if cfg.anchor == "none" and cfg.ranking_head != "mode_state":
            return {}
        anchors, velocity = geometry.kinematic_rollouts(
            target_state, target_valid, heading, cfg.anchor_modes or ((0.0, 0.0, False),), cfg.future, TIMESTEP_S
        )
        if cfg.lane_turns:
            anchors = geometry.with_lane_turns(
                anchors, map_points, map_valid, cfg.junction_turns, cfg.keep_turn_lanes, cfg.distinct_turn_modes
            )
        return {"anchors": anchors, "velocity": velocity}

    # --- network (time-major after the temporal layers: [N, T, L, D]) ----------------

    def _pad_future(self, x: Tensor, observed: Tensor) -> tuple[Tensor, Tensor]:
        """Append f masked (zero) future steps on the time axis -2 of x [..., h, C]; flag [..., T]."""
        f = self.config.future
        x = torch.cat([x, x.new_zeros(x.shape[:-2] + (f, x.shape[-1]))], dim=-2)
        flag = torch.cat([observed, observed.new_zeros(observed.shape[:-1] + (f,))], dim=-1)
        return x, flag

    def encode_agents(self, motion: Tensor, agent_valid: Tensor, agent_mask: Tensor) -> Tensor:
        """motion [N, A, h, 5], agent_valid [N, A, h], agent_mask [N, A] -> F_A [N, T, A, D]."""
        n, a = motion.shape[:2]
        t, d = self.config.num_timesteps, self.config.dim
        motion, flag = self._pad_future(motion, agent_valid)
        x = self.agent_embed(torch.cat([motion, flag[..., None].to(motion.dtype)], dim=-1)) + self.time_embedding
        x = self.agent_temporal(x.reshape(n * a, t, d)).reshape(n, a, t, d).transpose(1, 2)  # [N, T, A, D]
        mask = agent_mask[:, None, :].expand(n, t, a).reshape(n * t, a)
        return self.agent_social(x.reshape(n * t, a, d), key_mask=mask).reshape(n, t, a, d)

    def encode_map(
        self, map_points: Tensor, map_valid: Tensor, relative: Tensor, relative_valid: Tensor
    ) -> tuple[Tensor, Tensor]:
        """-> F_C [N, T, M, D] and the segment mask [N, M]."""
        n, m, p = map_valid.shape
        t, d = self.config.num_timesteps, self.config.dim
        points = self.point_embed(map_points).reshape(n * m, p, d)
        topology = self.topo_gate(points, map_valid.reshape(n * m, p).to(points.dtype)).reshape(p, n, m, d)  # point-major
        topology = masked_max(topology, map_valid.permute(2, 0, 1), dim=0)[:, None]  # [N, 1, M, D]
        segment_mask = map_valid.any(dim=-1)  # [N, M]
        if self.config.relative_motions:
            # Embedded on the h observed steps only: the f future steps are zeros (the MSN masks them).
            h = relative_valid.shape[-1]
            flagged = torch.cat([relative, relative_valid[..., None].to(relative.dtype)], dim=-1)  # [N, M, h, 4]
            r, flag = self._pad_future(self.relative_embed(flagged) + self.time_embedding[:h], relative_valid)  # [N, M, T, D]
            r = self.motion_gate(r.reshape(n * m, t, d), flag.reshape(n * m, t).to(r.dtype))  # [T, N*M, D]
            r = r.reshape(t, n, m, d).transpose(0, 1)  # [N, T, M, D]
            coupled = self.map_fuse.of_concat(topology, r)  # topology projected once per segment, not per timestamp
        else:
            coupled = topology + self.time_embedding[None, :, None, :]  # map topology only (ablation)
        mask = segment_mask[:, None, :].expand(n, t, m).reshape(n * t, m)
        return self.map_social(coupled.reshape(n * t, m, d), key_mask=mask).reshape(n, t, m, d), segment_mask

    def fuse(self, agents: Tensor, agent_mask: Tensor, segments: Tensor, segment_mask: Tensor) -> tuple[Tensor, Tensor]:
        """Context fusion at every timestamp: [N, T, A, D], [N, T, M, D] -> same shapes."""
        n, t, a, d = agents.shape
        m = segments.shape[2]
        agent_mask = agent_mask[:, None, :].expand(n, t, a).reshape(n * t, a)
        map_mask = segment_mask[:, None, :].expand(n, t, m).reshape(n * t, m)
        agents, segments = self.fusion(agents.reshape(n * t, a, d), agent_mask, segments.reshape(n * t, m, d), map_mask)
        return agents.reshape(n, t, a, d), segments.reshape(n, t, m, d)

    def references(self, segments: Tensor, segment_mask: Tensor, target: Tensor) -> Tensor:
        """F_psi [N, T, K, D]: K learnable tokens read the encoded coupled map (or direct regression)."""
        n, t, m, d = segments.shape
        k = self.config.num_modes
        if not self.config.reference_extractor:
            return self.direct_modes(target).reshape(n, t, k, d)
        pooled = masked_max(segments, segment_mask[:, None, :].expand(n, t, m), dim=2)  # [N, T, D]
        tokens = (self.mode_tokens + self.mode_embedding)[None] + self.time_embedding[:, None]  # [T, K, D]
        tokens = linear_of_concat(self.token_fuse, tokens, pooled[:, :, None])  # [N, T, K, D]
        mask = segment_mask[:, None, :].expand(n, t, m).reshape(n * t, m)
        queries = self.reference_cross(tokens.reshape(n * t, k, d), segments.reshape(n * t, m, d), mask)
        return self.reference_self(queries).reshape(n, t, k, d)

    def ranking_inputs(self, refs: Tensor, final_state: Tensor, target_now: Tensor, positions: Tensor, geo: dict) -> dict:
        """What the ranking head scores the K modes from, every tensor [N, ...] with the target first.

        refs F_psi [N, T, K, D], final_state [N, K, D] (the decoder LSTM's last step), target_now
        [N, D] (the target's encoded feature at the current step), positions [G, Bt, K, f, 2] in
        each target's frame. Nothing here depends on the ranking head's own parameters, so a
        ranking re-trained alone (`macformer train --ranking-passes`) can compute it once per sample.
        """
        if self.config.ranking_head == "paper":
            return {"refs": refs.mean(dim=1)}  # P = softmax(MLP(F_psi)): the mean reference feature only
        n, k = final_state.shape[:2]
        f = positions.shape[-2]
        end = positions[..., -1, :]  # [G, Bt, K, 2]
        path = torch.cat([positions[..., f // 2 - 1, :], end, end - geo["anchors"][..., -1, :]], dim=-1)  # [G, Bt, K, 6]
        # The path and the decoder state are inputs, not targets: ranking must not bend the trajectories.
        inputs = {
            "refs": refs.mean(dim=1),
            "final_state": final_state.detach(),
            "target_now": target_now,
            "path": path.detach().reshape(n, k, 6),
        }
        return inputs

    def mode_features(self, refs: Tensor, final_state: Tensor, target_now: Tensor, path: Tensor) -> Tensor:
        """The mode_state head's feature of each mode [N, K, 4D] from ranking_inputs' tensors: refs [N, K, D] (the
        mean F_psi), final_state [N, K, D], target_now [N, D], path [N, K, 6] (mid point, end point and end
        against its anchor, metres)."""
        k = refs.shape[1]
        path = self.mode_path_embed(path / POSITION_SCALE_M)  # [N, K, D]
        return torch.cat([refs, final_state, target_now[:, None].expand(-1, k, -1), path], dim=-1)  # [N, K, 4D]

    def score_modes(
        self, refs: Tensor, final_state: Tensor | None = None, target_now: Tensor | None = None, path: Tensor | None = None
    ) -> Tensor:
        """Unnormalised log-probabilities [N, K] of the modes from ranking_inputs' tensors (see mode_features);
        the paper's head reads refs only."""
        if self.config.ranking_head == "paper":
            return self.probability_head(refs)[..., 0]
        features = self.mode_features(refs, final_state, target_now, path)  # [N, K, 4D]
        scores = self.probability_head(features)[..., 0]  # [N, K]
        if self.config.mode_comparison:
            compared = self.mode_compare(self.mode_compare_in(features))  # [N, K, D]: each mode against the others
            scores = scores + self.mode_compare_out(compared)[..., 0]
        return scores

    def encode(
        self,
        agent_history: Tensor,
        agent_valid: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
        target_slots: Tensor | None = None,
    ) -> dict:
        """The inputs of forward -> everything the decoder reads that does not depend on the anchors: the targets'
        geometry, their encoded features, the coupled motion R and the references F_psi. A network whose encoder
        layers and encoder config are another's (ENCODER_MODULES, ENCODER_FIELDS) decodes this encoding as its own."""
        cfg = self.config
        g, a, h = agent_valid.shape
        if target_slots is None:
            target_slots = torch.arange(a, device=agent_valid.device)[None].expand(g, a)
        bt = target_slots.shape[1]
        n, f = g * bt, cfg.future
        geo = self.coupled_inputs(agent_history, agent_valid, lane_points, lane_valid, target_slots)
        m, p = geo["map_valid"].shape[2:]

        agent_mask = geo["context_agents"].reshape(n, a)  # the agents each target attends to
        context_valid = agent_valid[:, None].expand(g, bt, a, h).reshape(n, a, h)
        agents = self.encode_agents(geo["motion"].reshape(n, a, h, 5), context_valid, agent_mask)  # [N, T, A, D]
        segments, segment_mask = self.encode_map(
            geo["map_points"].reshape(n, m, p, -1),
            geo["map_valid"].reshape(n, m, p),
            geo["relative_motion"].reshape(n, m, h, 3),
            geo["relative_valid"].reshape(n, m, h),
        )  # [N, T, M, D], [N, M]
        agents, segments = self.fuse(agents, agent_mask, segments, segment_mask)
        own = target_slots.reshape(n)  # each target's own slot among its context agents
        target = torch.gather(agents, 2, own[:, None, None, None].expand(-1, agents.shape[1], 1, cfg.dim))[:, :, 0]  # [N, T, D]

        # MTOS: coupled motion R on the future timestamps (motion capture J, an anchor's correction, is decoded).
        future_mask = segment_mask[:, None, :].expand(n, f, m)  # [N, f, M]
        coupled = self.couple_attention(segments[:, h:].reshape(n * f, m, -1), key_mask=future_mask.reshape(n * f, m))
        return {
            "geometry": geo,
            "target_slots": target_slots,  # [G, Bt]
            "target": target,  # [N, T, D]
            "future_mask": future_mask,  # [N, f, M]
            "coupled_motion": self.couple_head(coupled.reshape(n, f, m, -1)),  # R [N, f, M, 3]
            "refs": self.references(segments, segment_mask, target),  # F_psi [N, T, K, D]
        }

    def decode(self, encoded: dict) -> dict:
        """encode's output (its geometry's anchors this network's own) -> forward's outputs."""
        cfg = self.config
        geo, target_slots, target, future_mask = (
            encoded["geometry"],
            encoded["target_slots"],
            encoded["target"],
            encoded["future_mask"],
        )
        coupled_motion, refs = encoded["coupled_motion"], encoded["refs"]
        g, bt = target_slots.shape
        n, f, k, m = g * bt, cfg.future, cfg.num_modes, future_mask.shape[-1]
        h = geo["target_valid"].shape[-1]
        motion_capture = self.capture_head(target[:, h:])  # J [N, f, 2]
        if cfg.anchor != "none":  # J, too, is a correction to the first anchor (constant velocity, or keep speed and turn rate)
            motion_capture = motion_capture + geo["anchors"][:, :, 0].reshape(n, f, 2)
        z = torch.cat([self.z_couple(coupled_motion), self.z_capture(motion_capture)[:, :, None].expand(-1, -1, m, -1)], dim=-1)
        z_pooled = masked_max(z, future_mask, dim=2)  # Pool(Z) [N, f, D]

        # Primary task: map-conditioned regression guided by the references.
        decoder_input = self.decoder_in.of_concat(refs[:, h:], z_pooled[:, :, None])  # [N, f, K, D]
        hidden, _ = self.decoder_lstm(decoder_input.transpose(1, 2).reshape(n * k, f, -1))  # over the f steps
        steps = self.decoder_out(hidden).float().reshape(g, bt, k, f, 5)  # fp32 even under bf16 autocast: summed below
        # Positions are the running sum of per-step displacements (each point builds on the
        # previous ones, and holding a velocity is the easy case); cos a, sin a, v are direct.
        positions = torch.cumsum(steps[..., :2], dim=-2)  # [G, Bt, K, f, 2]
        attributes = steps[..., 2:]  # [G, Bt, K, f, 3] = cos a, sin a, v
        if cfg.anchor != "none":  # the outputs are corrections to the anchors: zero = keep going, or stand still
            speed = torch.linalg.vector_norm(geo["velocity"], dim=-1)  # [G, Bt]
            if cfg.stay_mode:  # a standing target's braking mode stands still exactly, whatever the other modes do
                positions = positions * geometry.stay_gate(speed, k)
            positions = positions + geo["anchors"]  # [G, Bt, 1 or K, f, 2] broadcast over the K modes
            held = torch.stack([torch.ones_like(speed), torch.zeros_like(speed), speed], dim=-1)  # heading and speed held
            attributes = attributes + held[:, :, None, None]
        local_states = torch.cat([positions, attributes], dim=-1)  # Y in each target's frame
        ranking_inputs = self.ranking_inputs(refs, hidden[:, -1].reshape(n, k, -1), target[:, h - 1], positions, geo)
        logits = self.score_modes(**ranking_inputs)  # [N, K]
        probabilities = torch.softmax(logits.float(), dim=-1).reshape(g, bt, k)  # fp32: bf16 would round p to 3 digits
        trajectories = geometry.from_frame(local_states[..., :2], geo["origin"], geo["heading"])  # [G, Bt, K, f, 2]
        return {
            "trajectories": trajectories,
            "probabilities": probabilities,
            "local_states": local_states,  # [G, Bt, K, f, 5] = [x, y, cos a, sin a, v]
            "coupled_motion": coupled_motion.reshape(g, bt, f, m, 3).transpose(2, 3),  # R [G, Bt, M, f, 3]
            "motion_capture": motion_capture.reshape(g, bt, f, 2),  # J
            "target_slots": target_slots,
            "geometry": geo,
            "ranking_inputs": ranking_inputs,  # what the ranking head reads (MacFormer.ranking_inputs)
        }

    def reanchored(self, encoded: dict) -> dict:
        """Another network's encoding (shares_encoder) with this network's anchors in its geometry, ready to decode."""
        geo = encoded["geometry"]
        anchors = self.anchor_inputs(
            geo["target_state"], geo["target_valid"], geo["heading"], geo["map_points"], geo["map_valid"]
        )
        return {**encoded, "geometry": {**geo, **anchors}}

    def shares_encoder(self, other: MacFormer) -> bool:
        """Whether this network's encoding is other's: the same encoder config and the very same encoder layers
        (as checkpoint.share_equal_weights makes them where the weights are equal)."""
        same_config = all(getattr(self.config, name) == getattr(other.config, name) for name in ENCODER_FIELDS)
        return same_config and all(getattr(self, name, None) is getattr(other, name, None) for name in ENCODER_MODULES)

    def forward(
        self,
        agent_history: Tensor,
        agent_valid: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
        target_slots: Tensor | None = None,
    ) -> dict:
        """agent_history [G, A, h, 5], agent_valid [G, A, h], lane_points [G, S, P, 15], lane_valid [G, S, P].

        target_slots [G, Bt] (default: every slot, joint prediction). Returns trajectories
        [G, Bt, K, f, 2] (packing frame) and probabilities [G, Bt, K], plus what the MTOS
        losses need.
        """
        return self.decode(self.encode(agent_history, agent_valid, lane_points, lane_valid, target_slots))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
