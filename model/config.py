"""One typed configuration for MacFormer, with the paper's S and L presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from macformer.data.protocol import PROTOCOLS, Protocol
from macformer.evaluation.baselines import KINEMATIC_MODES
from macformer.runtime.contract import NUM_POINT_ATTRIBUTES, POINTS_PER_SEGMENT, SEGMENTS_PER_AGENT

ANCHORS = ("none", "kinematic")
# Fields that older checkpoints carry at these values; anything else is refused by from_dict.
RETIRED_FIELDS = {
    "offset_deadzone": 0.0,
    "lane_changes": False,
    "junction_keep": False,
    "lead_vehicle": False,
    "ranking_temperature": 0.0,
    "top1_weight": 0.0,
}
REGRESSION_LOSSES = ("smooth_l1", "distance")


def switch(default, help: str, choices: tuple | None = None):
    """A config field that `macformer train` exposes as an option, with its help (and choices)."""
    return field(default=default, metadata={"help": help, "choices": choices})


# Fields that only change the training loss, not the network: checkpoints that differ only in these can be averaged.
TRAINING_ONLY_FIELDS = ("couple_loss", "capture_loss", "losses", "regression_loss")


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
    # The switches below are `macformer train` options (--couple-loss / --no-couple-loss, ...), made from their help.
    couple_loss: bool = switch(True, "MTOS coupled-motion task L_couple (--no-couple-loss: the ablation without it)")
    capture_loss: bool = switch(True, "MTOS motion-capture task L_capture (--no-capture-loss: the ablation without it)")
    # The deployment recipe: each switch at its default is the paper exactly.
    anchor: str = switch(
        "none",
        "positions are learned offsets from each target's own rollouts: none (the paper) or "
        "kinematic (one rollout per mode, baseline:cv6's six)",
        ANCHORS,
    )
    stay_mode: bool = switch(
        False, "kinematic anchors: a target slower than 0.5 m/s keeps its braking mode's rollout exactly (standing still)"
    )
    lane_turns: bool = switch(
        False,
        "kinematic anchors: the turn-left and turn-right rollouts follow the lanes, taking a "
        "junction's turn lanes, instead of turning at a fixed rate",
    )
    junction_turns: bool = switch(
        False,
        "with lane_turns: a turn mode follows the lanes only into a junction's turn lane "
        "(elsewhere it turns kinematically), and the keep mode keeps the lane",
    )
    keep_turn_lanes: bool = switch(
        False,
        "with junction_turns: inside a junction the keep mode follows the lanes of the way "
        "it already turns, not always straight on",
    )
    distinct_turn_modes: bool = switch(
        False,
        "with keep_turn_lanes: the turn mode on the side the keep mode already turns "
        "stays the kinematic turn, not a second copy of the keep mode",
    )
    ranking_head: str = switch(
        "paper",
        "paper: MLP(mean F_psi); mode_state: also the target, each mode's decoder state and path",
        ("paper", "mode_state"),
    )
    mode_comparison: bool = switch(
        False,
        "mode_state ranking: each mode's features attend to the other modes' before it is "
        "scored (one transformer layer over the K modes, its output zero at first)",
    )
    losses: str = switch(
        "paper",
        "paper: GMM + max margin, L_couple in m^2; balanced: per-step metres, cross-entropy on the best mode",
        ("paper", "balanced"),
    )
    regression_loss: str = switch(
        "smooth_l1",
        "balanced losses: the best mode's position error as smooth-L1 (beta 1 m) or as Euclidean metres per step",
        REGRESSION_LOSSES,
    )

    def __post_init__(self):
        if self.dim % self.heads or self.attention_dim % self.heads:
            raise ValueError(
                f"dim ({self.dim}) and attention_dim ({self.attention_dim}) must be divisible by heads ({self.heads})"
            )
        if self.context_fusion not in ("bilateral", "stack"):
            raise ValueError(f"context_fusion must be 'bilateral' or 'stack', not {self.context_fusion!r}")
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {ANCHORS}, not {self.anchor!r}")
        if self.anchor == "kinematic" and self.num_modes != len(KINEMATIC_MODES):
            raise ValueError(f"anchor 'kinematic' has {len(KINEMATIC_MODES)} rollouts; num_modes is {self.num_modes}")
        if self.stay_mode and self.anchor != "kinematic":
            raise ValueError(f"stay_mode keeps the kinematic anchors' braking mode; anchor is {self.anchor!r}")
        if self.lane_turns and self.anchor != "kinematic":
            raise ValueError(f"lane_turns snaps the kinematic anchors' turn modes onto lanes; anchor is {self.anchor!r}")
        if self.junction_turns and not self.lane_turns:
            raise ValueError("junction_turns keeps the lane-following turn modes for a junction's turns; lane_turns is off")
        if self.keep_turn_lanes and not self.junction_turns:
            raise ValueError("keep_turn_lanes chooses the junction lanes of junction_turns' keep mode; junction_turns is off")
        if self.distinct_turn_modes and not self.keep_turn_lanes:
            raise ValueError(
                "distinct_turn_modes keeps a turn mode apart from keep_turn_lanes' keep mode; keep_turn_lanes is off"
            )
        if self.ranking_head not in ("paper", "mode_state"):
            raise ValueError(f"ranking_head must be 'paper' or 'mode_state', not {self.ranking_head!r}")
        if self.mode_comparison and self.ranking_head != "mode_state":
            raise ValueError(
                "mode_comparison compares the mode_state ranking head's mode features; ranking_head is " + repr(self.ranking_head)
            )
        if self.losses not in ("paper", "balanced"):
            raise ValueError(f"losses must be 'paper' or 'balanced', not {self.losses!r}")
        if self.regression_loss not in REGRESSION_LOSSES:
            raise ValueError(f"regression_loss must be one of {REGRESSION_LOSSES}, not {self.regression_loss!r}")
        if self.regression_loss != "smooth_l1" and self.losses != "balanced":
            raise ValueError("regression_loss applies to the balanced losses (the deploy recipe); the paper's losses use a GMM")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, not {self.protocol!r}")

    @property
    def proto(self) -> Protocol:
        return PROTOCOLS[self.protocol]

    @property
    def anchor_modes(self) -> tuple:
        """The (acceleration, yaw-rate offset, observed yaw rate) of each anchor rollout; () for none."""
        return {"none": (), "kinematic": KINEMATIC_MODES}[self.anchor]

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
    def from_dict(cls, values: dict) -> MacFormerConfig:
        values = dict(values)
        for name, default in RETIRED_FIELDS.items():  # fields of older checkpoints that no shipped model used
            value = values.pop(name, default)
            if value != default:
                raise ValueError(f"this checkpoint was trained with {name}={value!r}, which this version no longer has")
        values["msn_kernels"] = tuple(values.get("msn_kernels", cls.msn_kernels))
        return cls(**values)

    def with_(self, **changes) -> MacFormerConfig:
        return replace(self, **changes)


PRESETS = {
    "S": MacFormerConfig(dim=64),
    "L": MacFormerConfig(dim=128),
}
# Named recipes: the paper's, and the one the shipped model's networks are trained with (its lane network adds
# --lane-turns --junction-turns --keep-turn-lanes --distinct-turn-modes --mode-comparison).
RECIPES = {
    "paper": {},
    "deploy": {
        "anchor": "kinematic",
        "stay_mode": True,
        "ranking_head": "mode_state",
        "losses": "balanced",
        "regression_loss": "distance",
    },
}
DEFAULT_RECIPE = "deploy"
SWITCHES = tuple(f for f in fields(MacFormerConfig) if "help" in f.metadata)
PAPER_PARAMETERS = {"S": 879_000, "L": 2_485_000}


def preset(name: str, recipe: str = DEFAULT_RECIPE, **changes) -> MacFormerConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {sorted(RECIPES)}")
    return PRESETS[name].with_(**{**RECIPES[recipe], **changes})
