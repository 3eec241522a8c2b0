"""The array contract between the runtime and the model: one spec object in code.

The runtime packs a scene snapshot into the graph inputs below; the model (PyTorch, and
the exported ONNX graph) computes everything agent-centric from them. `docs/contract.md`
describes the same contract in prose and is checked against this module by a test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from macformer.data.protocol import Protocol

FORMAT = "macformer-onnx/2"  # the graph's contract version; 2 added target_mask (graphs of /1 predict every slot)
NUM_AGENTS = 32  # fixed joint-prediction batch: B = N_a + 1
NUM_LANE_SLOTS = 512  # S: lane segments in the scene pool, shared by the 32 agents
SEGMENTS_PER_AGENT = 128  # N_m: nearest segments each agent sees (selected in the graph)
POINTS_PER_SEGMENT = 31  # P_m
LANE_RESAMPLE_STEP_M = 1.0  # centerlines are resampled at <= 1 m before splitting
MAP_RADIUS_M = 50.0  # segments farther than this from an agent are masked for it
DEFAULT_LANE_WIDTH_M = 3.5  # used where a lane has no boundaries
TURN_THRESHOLD_RAD = np.pi / 6  # lane heading change beyond 30 degrees = a turn lane

# Per observed step of each agent, world (scene) frame.
AGENT_STATE = ("x", "y", "heading", "vx", "vy")

# The d_m = 15 attributes of every lane point. The first four are geometry in the
# packing frame and are turned into each agent's frame in the graph; the others do not
# depend on the frame.
POINT_ATTRIBUTES = (
    "x",  # metres
    "y",  # metres
    "dir_cos",  # unit tangent of the centerline at the point (driving direction)
    "dir_sin",
    "width",  # lane width in metres, from the boundaries (DEFAULT_LANE_WIDTH_M without them)
    "is_vehicle_lane",  # lane type one-hot: VEHICLE, BIKE, BUS
    "is_bike_lane",
    "is_bus_lane",
    "is_intersection",  # 1 inside a junction
    "turns_left",  # heading change over the whole lane > +30 degrees
    "turns_right",  # heading change over the whole lane < -30 degrees
    "has_left_neighbor",  # a same-direction lane on the left exists in the map
    "has_right_neighbor",
    "has_predecessor",  # connectivity: the lane continues backwards / forwards
    "has_successor",
)
NUM_POINT_ATTRIBUTES = len(POINT_ATTRIBUTES)
POINT_ATTRIBUTE_INDEX = {name: i for i, name in enumerate(POINT_ATTRIBUTES)}  # attribute name -> its column
FRAME_DEPENDENT_ATTRIBUTES = 4  # x, y, dir_cos, dir_sin

# Agent motion per timestamp as the model sees it, in each target's frame (paper: s).
MOTION_FEATURES = ("x", "y", "cos_heading", "sin_heading", "speed")
# Relative motion from the closest point of a segment to the agent (paper: d_r = 3).
RELATIVE_MOTION_FEATURES = ("distance", "cos_beta", "sin_beta")


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy dtype name: "float32" or "bool"
    description: str

    def check(self, array: np.ndarray) -> None:
        """Raise ValueError naming the tensor if `array` does not fit this spec."""
        if tuple(array.shape) != self.shape:
            raise ValueError(f"{self.name}: shape {tuple(array.shape)} does not match the contract {self.shape}")
        if array.dtype != np.dtype(self.dtype):
            raise ValueError(f"{self.name}: dtype {array.dtype} does not match the contract {self.dtype}")


def input_specs(protocol: Protocol) -> tuple[TensorSpec, ...]:
    h = protocol.history
    return (
        TensorSpec(
            "agent_history",
            (NUM_AGENTS, h, len(AGENT_STATE)),
            "float32",
            "x, y (m), heading (rad), vx, vy (m/s) per observed step, packing frame; last step = prediction time",
        ),
        TensorSpec("agent_valid", (NUM_AGENTS, h), "bool", "step observed; an all-False row is an empty agent slot"),
        TensorSpec(
            "lane_points",
            (NUM_LANE_SLOTS, POINTS_PER_SEGMENT, NUM_POINT_ATTRIBUTES),
            "float32",
            "lane-segment pool, POINT_ATTRIBUTES per point, packing frame",
        ),
        TensorSpec("lane_valid", (NUM_LANE_SLOTS, POINTS_PER_SEGMENT), "bool", "point exists; an all-False row is an empty slot"),
        TensorSpec(
            "target_mask",
            (NUM_AGENTS,),
            "bool",
            "predict this slot; other occupied slots are context only (their output rows are zeros, and cost nothing)",
        ),
    )


def output_specs(protocol: Protocol, num_modes: int) -> tuple[TensorSpec, ...]:
    f = protocol.future
    return (
        TensorSpec("trajectories", (NUM_AGENTS, num_modes, f, 2), "float32", "x, y (m) per future step, packing frame"),
        TensorSpec("probabilities", (NUM_AGENTS, num_modes), "float32", "mode probabilities, sum to 1 per agent"),
    )
