"""One typed configuration for MacFormer, with the paper's S and L presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from macformer.data.protocol import PROTOCOLS, Protocol
from macformer.evaluation.baselines import KINEMATIC_MODES
from macformer.runtime.contract import NUM_POINT_ATTRIBUTES, POINTS_PER_SEGMENT, SEGMENTS_PER_AGENT


ANCHORS = ("none", "constant_velocity", "kinematic")
REGRESSION_LOSSES = ("smooth_l1", "distance")
# Fields that only change the training loss, not the network: checkpoints that differ only in these can be averaged.
TRAINING_ONLY_FIELDS = ("couple_loss", "capture_loss", "losses", "ranking_temperature", "regression_loss", "top1_weight")


@dataclass(frozen=True)
class MacFormerConfig:
    dim: int = 64  # D
    heads: int = 4
    attention_dim: int = 128  # "all attention layers contain 4 heads and 128 hidden units"
    ffn_multiplier: int = 4  # feed-forward hidden = 4 D, as in the original Transformer
    num_modes: int = 6  # K (10 for nuScenes-style runs)
    protocol: str = "av1"
    num_segments: int = SEGMENTS_PER_AGENT  # N_m
    points_per_segment: int = POINTS_PER_SEGMENT  # P_m
    point_attributes: int = NUM_POINT_ATTRIBUTES  # d_m
    msn_kernels: tuple[int, ...] = (3, 5, 7)  # the multi-scale node's three Conv1d
    dropout: float = 0.0
    # Ablation switches (the paper's Tables I-III).
    context_fusion: str = "bilateral"  # "bilateral" | "stack" (2 cross + 4 self attention layers)
    relative_motions: bool = True  # coupled map with relative motions (False: map topology only)
    reference_extractor: bool = True  # False: regress directly from the agent feature
    couple_loss: bool = True  # MTOS coupled-motion task
    capture_loss: bool = True  # MTOS motion-capture task
    # Deployment recipe (DESIGN.md section 8; each switch off = the paper exactly).
    # Positions = learned offsets from each target's own rollout: "none" (the paper), one
    # constant-velocity rollout for every mode, or one kinematic rollout per mode (baseline:cv6's six).
    anchor: str = "none"  # "none" | "constant_velocity" | "kinematic"
    # Anchored decoders only: each step's offset from its anchor is shortened by this many metres and is zero when
    # shorter (a deadzone), so the anchor itself (stand still on the braking rollout, keep going) is an exact output
    # rather than one the offsets must cancel to the centimetre. 0 = off.
    offset_deadzone: float = 0.0
    # Kinematic anchors only: for a target slower than MOVING_SPEED_MPS at its last observed step, the braking mode's
    # offset is zero, so one mode is the braking rollout exactly (standing still) however the others move.
    stay_mode: bool = False
    # Kinematic anchors only: the turn-left and turn-right rollouts follow the target's lanes where the map has them,
    # taking a junction's left (right) turn lane, instead of turning at a fixed extra 0.15 rad/s (geometry.lane_snapped).
    lane_turns: bool = False
    # lane_turns only: where the target's lane has a same-direction neighbour on that side (outside a junction), the turn
    # mode changes into it instead of keeping the lane (geometry.lane_changed), so on a multi-lane road the two turn modes
    # are not a second and third copy of lane keeping.
    lane_changes: bool = False
    # lane_turns only: a turn mode follows the lanes only where that takes it into a junction's turn lane within the
    # horizon (elsewhere it turns kinematically), and the keep-speed-and-turn-rate mode keeps the lane instead
    # (geometry.with_lane_turns), so lane keeping is one mode, not three, where no junction is ahead.
    junction_turns: bool = False
    # junction_turns only: inside a junction the keep-speed-and-turn-rate mode keeps to the lanes of the way it already
    # turns (left, right, or straight on below ~0.1 rad/s; geometry.TURNING_YAW_RATE_RAMP), not always straight on.
    keep_turn_lanes: bool = False
    # keep_turn_lanes only: the turn mode on the side the keep mode already turns (same ramp) stays the kinematic turn
    # instead of following the same turn lanes, so a turning target's keep and turn modes are not two copies of one path.
    distinct_turn_modes: bool = False
    # junction_turns only: the keep mode, too, follows the lanes only as far as that takes it into a junction's lanes
    # (as the turn modes do) and is the kinematic rollout elsewhere, so where no junction is near every anchor is the
    # kinematic one (on a freeway, the anchors of a model without lane turns).
    junction_keep: bool = False
    ranking_head: str = "paper"  # "paper": MLP(mean F_psi) | "mode_state": also the target, each mode's decoder state and endpoint
    # mode_state ranking only: the head also sees the nearest agent ahead in the target's lane (gap, its speed), the
    # queue state that decides whether a standing car starts or a moving one brakes.
    lead_vehicle: bool = False
    # mode_state ranking only: each mode's features also attend to the other modes' before it is scored (one transformer
    # layer over the K modes), so that a mode's score can depend on which other modes end near it; the head scoring each
    # mode alone gives near modes near scores and splits their votes. Its output starts at zero, so a head fine-tuned
    # from a checkpoint without it starts as that head.
    mode_comparison: bool = False
    losses: str = "paper"  # "paper": GMM + max margin, L_couple in m^2 | "balanced": per-step metres, cross-entropy on the best mode
    # Balanced losses only: 0 = the ranking target is the mode with the smallest endpoint error; T > 0 (metres) = the
    # soft target softmax(-endpoint error / T) over the modes, which credits every mode that ends near the truth.
    ranking_temperature: float = 0.0
    # Balanced losses only: how the best mode's position error is charged. "smooth_l1" (per coordinate, beta 1 m: squared
    # below a metre, so a 5 cm error pulls 20x less than a metre's) | "distance" (Euclidean metres per step, what minADE and
    # minFDE score: every error pulls alike, so a standing agent's prediction is pulled to the centimetre).
    regression_loss: str = "smooth_l1"
    # Balanced losses only: weight of the same regression term on the most probable mode, which winner-takes-all leaves
    # untrained whenever another mode is closer, although it is the one minFDE1 scores. 0 = the best mode only.
    top1_weight: float = 0.0

    def __post_init__(self):
        if self.dim % self.heads or self.attention_dim % self.heads:
            raise ValueError(f"dim ({self.dim}) and attention_dim ({self.attention_dim}) must be divisible by heads ({self.heads})")
        if self.context_fusion not in ("bilateral", "stack"):
            raise ValueError(f"context_fusion must be 'bilateral' or 'stack', not {self.context_fusion!r}")
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {ANCHORS}, not {self.anchor!r}")
        if self.anchor == "kinematic" and self.num_modes != len(KINEMATIC_MODES):
            raise ValueError(f"anchor 'kinematic' has {len(KINEMATIC_MODES)} rollouts; num_modes is {self.num_modes}")
        if self.offset_deadzone < 0:
            raise ValueError(f"offset_deadzone must be >= 0 metres, not {self.offset_deadzone}")
        if self.offset_deadzone and self.anchor == "none":
            raise ValueError("offset_deadzone shortens offsets from an anchor; anchor is 'none'")
        if self.stay_mode and self.anchor != "kinematic":
            raise ValueError(f"stay_mode keeps the kinematic anchors' braking mode; anchor is {self.anchor!r}")
        if self.lane_turns and self.anchor != "kinematic":
            raise ValueError(f"lane_turns snaps the kinematic anchors' turn modes onto lanes; anchor is {self.anchor!r}")
        if self.lane_changes and not self.lane_turns:
            raise ValueError("lane_changes moves the lane-following turn modes into the neighbouring lanes; lane_turns is off")
        if self.junction_turns and not self.lane_turns:
            raise ValueError("junction_turns keeps the lane-following turn modes for a junction's turns; lane_turns is off")
        if self.keep_turn_lanes and not self.junction_turns:
            raise ValueError("keep_turn_lanes chooses the junction lanes of junction_turns' keep mode; junction_turns is off")
        if self.distinct_turn_modes and not self.keep_turn_lanes:
            raise ValueError("distinct_turn_modes keeps a turn mode apart from keep_turn_lanes' keep mode; keep_turn_lanes is off")
        if self.junction_keep and not self.junction_turns:
            raise ValueError("junction_keep limits junction_turns' keep mode to the junctions; junction_turns is off")
        if self.junction_turns and self.lane_changes:
            raise ValueError("junction_turns and lane_changes are two uses of the turn modes away from a junction; choose one")
        if self.ranking_head not in ("paper", "mode_state"):
            raise ValueError(f"ranking_head must be 'paper' or 'mode_state', not {self.ranking_head!r}")
        if self.lead_vehicle and self.ranking_head != "mode_state":
            raise ValueError("lead_vehicle is an input of the mode_state ranking head; ranking_head is " + repr(self.ranking_head))
        if self.mode_comparison and self.ranking_head != "mode_state":
            raise ValueError("mode_comparison compares the mode_state ranking head's mode features; ranking_head is "
                             + repr(self.ranking_head))
        if self.losses not in ("paper", "balanced"):
            raise ValueError(f"losses must be 'paper' or 'balanced', not {self.losses!r}")
        if self.ranking_temperature < 0:
            raise ValueError(f"ranking_temperature must be >= 0 metres, not {self.ranking_temperature}")
        if self.ranking_temperature and self.losses != "balanced":
            raise ValueError("ranking_temperature applies to the balanced losses (the deploy recipe); "
                             "the paper's losses rank with a max margin")
        if self.regression_loss not in REGRESSION_LOSSES:
            raise ValueError(f"regression_loss must be one of {REGRESSION_LOSSES}, not {self.regression_loss!r}")
        if self.regression_loss != "smooth_l1" and self.losses != "balanced":
            raise ValueError("regression_loss applies to the balanced losses (the deploy recipe); the paper's losses use a GMM")
        if self.top1_weight < 0:
            raise ValueError(f"top1_weight must be >= 0, not {self.top1_weight}")
        if self.top1_weight and self.losses != "balanced":
            raise ValueError("top1_weight applies to the balanced losses (the deploy recipe); the paper's losses use a GMM")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, not {self.protocol!r}")

    @property
    def proto(self) -> Protocol:
        return PROTOCOLS[self.protocol]

    @property
    def anchor_modes(self) -> tuple:
        """The (acceleration, yaw-rate offset, observed yaw rate) of each anchor rollout; () for none."""
        return {"none": (), "constant_velocity": ((0.0, 0.0, False),), "kinematic": KINEMATIC_MODES}[self.anchor]

    @property
    def ffn_hidden(self) -> int:
        return self.ffn_multiplier * self.dim

    @property
    def history(self) -> int:
        return self.proto.history

    @property
    def future(self) -> int:
        return self.proto.future

    @property
    def num_timesteps(self) -> int:
        return self.proto.num_timesteps

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "MacFormerConfig":
        values = dict(values)
        values["msn_kernels"] = tuple(values.get("msn_kernels", cls.msn_kernels))
        return cls(**values)

    def with_(self, **changes) -> "MacFormerConfig":
        return replace(self, **changes)


PRESETS = {
    "S": MacFormerConfig(dim=64),
    "L": MacFormerConfig(dim=128),
}
# The recipe of the shipped model: the paper's architecture with an anchored decoder, a
# ranking head that sees what it ranks, and losses whose terms all reach the shared layers.
RECIPES = {
    "paper": {},
    "deploy": {"anchor": "kinematic", "ranking_head": "mode_state", "losses": "balanced"},
}
PAPER_PARAMETERS = {"S": 879_000, "L": 2_485_000}


def preset(name: str, recipe: str = "paper", **changes) -> MacFormerConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {sorted(RECIPES)}")
    return PRESETS[name].with_(**{**RECIPES[recipe], **changes})
