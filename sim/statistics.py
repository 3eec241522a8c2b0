"""How much scenario sets look alike: motion statistics of their scored vehicles, side by side.

    python -m macformer.sim.statistics NAME=DIR [NAME=DIR ...] [--limit 300] [--exclude-split us101-heldout] --json OUT.json

For every vehicle present at all steps of a window (the scored agents' rule), at the
protocol's prediction time: its distance to the nearest vehicle lane's centerline (lateral
placement), whether it stands and, if it stands, whether it starts within the future
(queues at signals release, parked cars stay), how much its speed changes over the future (stop and go),
the spread of its acceleration, the share of moving vehicles that cruise (keep their speed
within 1 m/s) and their mean speed gain (do they speed up or slow down) in each speed band, the
high-frequency jitter of its positions (tracker noise, from the 4th difference of the positions)
and constant velocity's 3 s error split into along-track and cross-track parts, with the sign of
the along-track part (does constant velocity end ahead of the vehicle or behind it), and, for the
vehicles that turn by more than 30 degrees by the horizon, how far they drive from the map's junction
lanes at every step they move through a junction, and to which side (do they cut the corner of the
lanes' arc). Used to make the SUMO generator's traffic look like real traffic (compare against the real
*training* recordings, not the validation sets).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from macformer.benchmarks.reports import environment, write_report
from macformer.data import get_protocol, load_scenario
from macformer.data.scenario import LaneMap
from macformer.data.splits import SPLITS
from macformer.evaluation.runner import scenario_paths
from macformer.thresholds import STANDING_SPEED_MPS, TURN_DEG

VEHICLE_TYPES = ("vehicle", "bus")
STARTED_M = 1.0  # a standing vehicle "starts" when it covers this much within the future
LATERAL_MIN_SPEED_MPS = 2.0  # lateral placement is measured on moving vehicles only (standing ones wait anywhere)
CRUISING_MPS = 1.0  # a moving vehicle "cruises" when its speed changes by less than this over the future
SPEED_BANDS_MPS = ((2.0, 5.0), (5.0, 8.0), (8.0, 11.0), (11.0, 14.0), (14.0, float("inf")))
FAST_MPS = 17.0  # free flow on a freeway; the dense real US-101 traffic is mostly at 8-17 m/s
ALIGNED_RAD = np.pi / 4  # a lane runs a vehicle's way when its centerline is within this angle of the vehicle's heading
ON_LANE_M = 5.0  # farther than this from every lane running its way, a vehicle is off the (cropped) map, not on a lane
# The per-vehicle arrays agent_statistics returns (summarize reads them): NaN junction offsets for a vehicle that does not
# turn through a junction.
AGENT_STATISTICS = (
    "lateral_m",
    "speed_mps",
    "travel_m",
    "speed_change_mps",
    "accel_std_mps2",
    "jitter_m",
    "cv_along_m",
    "cv_cross_m",
    "junction_offset_m",
    "junction_inward_m",
)


def centerline_pieces(lane_map: LaneMap) -> tuple[np.ndarray, np.ndarray]:
    """Every straight piece of every vehicle lane's centerline, [S, 2, 2] (start, end; x y), and whether its lane
    lies in a junction [S]."""
    lanes = [lane for lane in lane_map.lanes.values() if lane.lane_type in ("VEHICLE", "BUS") and len(lane.centerline) > 1]
    if not lanes:
        return np.zeros((0, 2, 2)), np.zeros(0, bool)
    pieces = np.concatenate([np.stack([lane.centerline[:-1, :2], lane.centerline[1:, :2]], axis=1) for lane in lanes])
    in_junction = np.concatenate([np.full(len(lane.centerline) - 1, lane.is_intersection) for lane in lanes])
    return pieces, in_junction


def centerline_segments(lane_map: LaneMap) -> np.ndarray:
    """Every straight piece of every vehicle lane's centerline, [S, 2, 2] (start, end; x y)."""
    return centerline_pieces(lane_map)[0]


def nearest_segment(
    points: np.ndarray, segments: np.ndarray, headings: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """For each point [A, 2]: the index [A] of the nearest segment [S, 2, 2] and the signed distance [A] to it (> 0:
    the point lies left of the segment's direction). With headings [A] (rad) only the segments running within
    ALIGNED_RAD of each point's heading count. Index -1 and distance inf where no segment counts."""
    if len(segments) == 0:
        return np.full(len(points), -1), np.full(len(points), np.inf)
    start, direction = segments[:, 0], segments[:, 1] - segments[:, 0]  # [S, 2]
    length2 = np.maximum((direction**2).sum(-1), 1e-12)  # [S]
    along = ((points[:, None] - start[None]) * direction[None]).sum(-1) / length2  # [A, S]
    offset = points[:, None] - (start[None] + np.clip(along, 0.0, 1.0)[..., None] * direction[None])  # [A, S, 2]
    distance = np.linalg.norm(offset, axis=-1)  # [A, S]
    if headings is not None:
        running = np.stack([np.cos(headings), np.sin(headings)], axis=-1) @ (direction / np.sqrt(length2)[:, None]).T  # [A, S]
        distance = np.where(running > np.cos(ALIGNED_RAD), distance, np.inf)
    index = np.argmin(distance, axis=1)  # [A]
    rows = np.arange(len(points))
    left = direction[index, 0] * offset[rows, index, 1] - direction[index, 1] * offset[rows, index, 0] >= 0  # [A]
    nearest = distance[rows, index]
    return np.where(np.isfinite(nearest), index, -1), np.where(left, nearest, -nearest)


def distance_to_segments(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance from each point [A, 2] to the nearest segment [S, 2, 2]; inf without segments."""
    return np.abs(nearest_segment(points, segments)[1])


def junction_turn_offsets(
    position: np.ndarray, heading: np.ndarray, speed: np.ndarray, now: int, pieces: np.ndarray, in_junction: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each vehicle [A] (positions [A, T, 2], headings and speeds [A, T]) that turns by more than TURN_DEG from
    step `now` to the last: the median distance to the nearest junction lane running its way, over the steps it moves
    (LATERAL_MIN_SPEED_MPS) with such a lane within ON_LANE_M and nearer than any other lane running its way, and the mean
    signed distance toward the side it turns (> 0: inside the lanes' arc, it cuts the corner). NaN for the other
    vehicles and where no step is in a junction."""
    distance, inward = np.full(len(position), np.nan), np.full(len(position), np.nan)
    turn = np.angle(np.exp(1j * (heading[:, -1] - heading[:, now])))  # [A] rad, left > 0
    for a in np.flatnonzero(np.abs(turn) > np.radians(TURN_DEG)):
        moving = speed[a] >= LATERAL_MIN_SPEED_MPS  # [T]
        index, signed = nearest_segment(position[a, moving], pieces, heading[a, moving])  # [T_moving] each
        inside = (index >= 0) & in_junction[index] & (np.abs(signed) <= ON_LANE_M)
        if inside.any():
            distance[a] = np.median(np.abs(signed[inside]))
            inward[a] = np.mean(signed[inside]) * np.sign(turn[a])
    return distance, inward


def agent_statistics(root: Path, history: int, future: int, limit: int, exclude: str | None = None) -> dict[str, np.ndarray]:
    """Per-agent statistics of every fully present vehicle of the first `limit` scenarios of `root`."""
    rows: dict[str, list] = {k: [] for k in AGENT_STATISTICS}
    for path in tqdm(scenario_paths([root], limit, exclude_split=exclude), desc=root.name, unit="scenario"):
        scenario = load_scenario(path)
        tracks, now = scenario.tracks, history - 1
        window = slice(0, history + future)
        full = tracks.valid[:, window].all(1) & np.isin(tracks.object_types, VEHICLE_TYPES)
        if not full.any():
            continue
        position = tracks.position[full, window]  # [A, T, 2]
        speed = np.linalg.norm(tracks.velocity[full, window], axis=-1)  # [A, T]
        pieces, in_junction = centerline_pieces(scenario.lane_map)
        rows["lateral_m"].append(distance_to_segments(position[:, now], pieces))
        rows["speed_mps"].append(speed[:, now])
        rows["travel_m"].append(np.linalg.norm(position[:, -1] - position[:, now], axis=-1))
        rows["speed_change_mps"].append(speed[:, -1] - speed[:, now])  # signed: > 0 speeds up
        rows["accel_std_mps2"].append(np.diff(speed, axis=1).std(1) / 0.1)
        # The 4th difference cancels any smooth motion up to a cubic (turns, braking); of white noise with
        # deviation s per axis it leaves a deviation of s * sqrt(70) per axis.
        fourth = np.diff(position, n=4, axis=1)  # [A, T-4, 2]
        rows["jitter_m"].append(np.sqrt((fourth**2).mean((1, 2)) / 70))
        velocity = tracks.velocity[full, now]  # [A, 2]
        error = position[:, -1] - (position[:, now] + velocity * future * 0.1)  # [A, 2]
        heading = tracks.heading[full, now]
        forward = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # [A, 2]
        rows["cv_along_m"].append(-(error * forward).sum(1))  # signed: > 0 constant velocity ends ahead of the vehicle
        rows["cv_cross_m"].append(np.abs(error[:, 0] * forward[:, 1] - error[:, 1] * forward[:, 0]))
        offsets = junction_turn_offsets(position, tracks.heading[full, window], speed, now, pieces, in_junction)
        rows["junction_offset_m"].append(offsets[0])
        rows["junction_inward_m"].append(offsets[1])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}


def summarize(stats: dict[str, np.ndarray]) -> dict:
    moving = stats["speed_mps"] > LATERAL_MIN_SPEED_MPS
    standing = stats["speed_mps"] < STANDING_SPEED_MPS
    lateral = stats["lateral_m"][moving & np.isfinite(stats["lateral_m"])]

    def quantiles(values: np.ndarray) -> dict:
        if len(values) == 0:
            return {"p50": None, "p90": None}
        return {"p50": float(np.median(values)), "p90": float(np.quantile(values, 0.9))}

    def in_band(low: float, high: float, values: np.ndarray, statistic) -> float | None:
        band = (stats["speed_mps"] >= low) & (stats["speed_mps"] < high)
        return float(statistic(values[band])) if band.any() else None

    change = stats["speed_change_mps"]  # [A] signed
    change_size = np.abs(change)  # [A]
    cv_along = stats["cv_along_m"][moving]  # [moving] signed
    turning = np.isfinite(stats["junction_offset_m"])  # [A]: turning vehicles seen in a junction
    inward = stats["junction_inward_m"][turning]  # [turning] signed

    return {
        "agents": int(len(stats["speed_mps"])),
        "standing_share": float(np.mean(standing)) if len(moving) else None,
        "standing_that_start_share": float(np.mean(stats["travel_m"][standing] >= STARTED_M)) if standing.any() else None,
        "speed_mps": quantiles(stats["speed_mps"]),
        "speed_moving_mps": quantiles(stats["speed_mps"][moving]),
        "fast_share_of_moving": float(np.mean(stats["speed_mps"][moving] >= FAST_MPS)) if moving.any() else None,
        "lateral_offset_moving_m": quantiles(lateral),
        "speed_change_3s_mps": quantiles(change_size),
        "accel_std_mps2": quantiles(stats["accel_std_mps2"]),
        "cruising_share_by_speed": {
            f"{low:g}-{high:g}": in_band(low, high, change_size < CRUISING_MPS, np.mean) for low, high in SPEED_BANDS_MPS
        },
        "mean_speed_gain_3s_by_speed_mps": {
            f"{low:g}-{high:g}": in_band(low, high, change, np.mean) for low, high in SPEED_BANDS_MPS
        },
        "jitter_m": quantiles(stats["jitter_m"]),
        "cv_error_along_3s_m": quantiles(np.abs(stats["cv_along_m"])),
        "cv_ahead_along_3s_moving_m": (
            {"mean": float(cv_along.mean()), "p50": float(np.median(cv_along))} if moving.any() else None
        ),
        "cv_error_cross_3s_m": quantiles(stats["cv_cross_m"]),
        "junction_turning_vehicles": int(turning.sum()),
        "junction_lane_offset_turning_m": quantiles(stats["junction_offset_m"][turning]),
        "junction_inward_turning_m": {"mean": float(inward.mean()), "p50": float(np.median(inward))} if turning.any() else None,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sets", nargs="+", metavar="NAME=DIR", help="scenario sets to compare")
    parser.add_argument("--limit", type=int, default=300, help="scenarios read per set")
    parser.add_argument("--protocol", choices=("av1", "av2"), default="av1")
    parser.add_argument("--exclude-split", choices=sorted(SPLITS), help="leave this split's scenarios out of every set")
    parser.add_argument("--json", required=True, help="where to write the statistics")
    args = parser.parse_args(argv)
    protocol = get_protocol(args.protocol)
    report = {"protocol": protocol.name, "sets": {}, **environment("macformer.sim.statistics")}
    for item in args.sets:
        name, sep, directory = item.partition("=")
        if not sep or not Path(directory).is_dir():
            parser.error(f"set {item!r}: expected NAME=DIR with an existing directory")
        report["sets"][name] = summarize(
            agent_statistics(Path(directory), protocol.history, protocol.future, args.limit, args.exclude_split)
        )
    write_report(report, args.json)
    header = [
        "set",
        "agents",
        "standing",
        "of them start",
        f"moving: speed p50/p90, >= {FAST_MPS:g} m/s",
        "lateral p50/p90",
        "speed change p50/p90",
        "accel std p50",
        "jitter p50",
        "cv along/cross p50",
        "cv ahead mean/p50 (moving)",
        "turning in junctions: vehicles, junction lane offset p50/p90, inward mean/p50",
        *(f"{what} by speed " + " ".join(f"{lo:g}-{hi:g}" for lo, hi in SPEED_BANDS_MPS) for what in ("cruising", "mean gain")),
    ]
    print(" | ".join(header))
    for name, s in report["sets"].items():
        lateral, change, along, cross = (
            s[k] for k in ("lateral_offset_moving_m", "speed_change_3s_mps", "cv_error_along_3s_m", "cv_error_cross_3s_m")
        )
        starts = "-" if s["standing_that_start_share"] is None else f"{s['standing_that_start_share']:.3f}"
        speed, fast = s["speed_moving_mps"], s["fast_share_of_moving"]
        moving = "-" if fast is None else f"{speed['p50']:.1f}/{speed['p90']:.1f}, {fast:.0%}"
        cv_ahead = s["cv_ahead_along_3s_moving_m"]
        ahead = "-" if cv_ahead is None else f"{cv_ahead['mean']:+.2f}/{cv_ahead['p50']:+.2f}"
        offset, inward = s["junction_lane_offset_turning_m"], s["junction_inward_turning_m"]
        junction = f"{s['junction_turning_vehicles']}" + (
            "" if inward is None else (f", {offset['p50']:.2f}/{offset['p90']:.2f}, {inward['mean']:+.2f}/{inward['p50']:+.2f}")
        )
        by_band = [
            " ".join("-" if c is None else f"{c:{form}}" for c in s[key].values())
            for key, form in (("cruising_share_by_speed", ".2f"), ("mean_speed_gain_3s_by_speed_mps", "+.2f"))
        ]
        print(
            f"{name} | {s['agents']} | {s['standing_share']:.3f} | {starts} | {moving} | "
            f"{lateral['p50']:.2f}/{lateral['p90']:.2f} | "
            f"{change['p50']:.2f}/{change['p90']:.2f} | {s['accel_std_mps2']['p50']:.2f} | {s['jitter_m']['p50']:.3f} | "
            f"{along['p50']:.2f}/{cross['p50']:.2f} | {ahead} | {junction} | " + " | ".join(by_band)
        )


if __name__ == "__main__":
    main()
