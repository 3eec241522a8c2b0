"""One typed configuration for MacFormer, with the paper's S and L presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from macformer.data.protocol import PROTOCOLS, Protocol
from macformer.runtime.contract import NUM_POINT_ATTRIBUTES, POINTS_PER_SEGMENT, SEGMENTS_PER_AGENT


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

    def __post_init__(self):
        if self.dim % self.heads or self.attention_dim % self.heads:
            raise ValueError(f"dim ({self.dim}) and attention_dim ({self.attention_dim}) must be divisible by heads ({self.heads})")
        if self.context_fusion not in ("bilateral", "stack"):
            raise ValueError(f"context_fusion must be 'bilateral' or 'stack', not {self.context_fusion!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, not {self.protocol!r}")

    @property
    def proto(self) -> Protocol:
        return PROTOCOLS[self.protocol]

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
PAPER_PARAMETERS = {"S": 879_000, "L": 2_485_000}


def preset(name: str, **changes) -> MacFormerConfig:
    try:
        return PRESETS[name].with_(**changes)
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None
