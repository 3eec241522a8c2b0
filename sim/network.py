"""Random road networks: urban ones with netgenerate, freeways with on- and off-ramps; curved edges,
randomised traffic-light plans.

netgenerate makes straight edges and traffic lights whose plans all start together, with
one 90 s cycle everywhere. We export the network as plain XML, give long edges a smooth
bulge (sin^2 profile: zero offset and zero slope at both ends, so junctions stay clean),
stretch each network's green phases by one random factor (cycles of 90 to 160 s, as on
urban arterials: queues wait longer at red, so more vehicles stand and fewer of the standing
ones start within a 3 s future), shift every traffic light's offset at random, and rebuild
with netconvert. Junctions lie 150-750 m apart, as the signals of US arterials do: with
blocks of 60-300 m the fast cars lost speed over the horizon far more often than real ones.

A freeway (a share of the simulations) is a one-way main line of 3-5 lanes with an on-ramp
and, further on, an off-ramp where one or two lanes end: the bottleneck at which dense
traffic queues and goes stop-and-go, as in the real US-101 recordings. It is written as plain
XML; netconvert's ramp guess adds the on-ramp's acceleration lane. The real freeway
recordings are 46 training windows, and urban SUMO traffic is never at freeway speeds.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from macformer.sim.tools import binary, run

URBAN_KINDS = ("rand", "grid", "spider")  # netgenerate's network types
NETWORK_KINDS = (*URBAN_KINDS, "freeway")
FREEWAY_SHARE = 0.2  # of the simulations, by default (`macformer generate --freeway-share`)
# Windows cut from one simulation, by default (`macformer generate --windows-per-simulation`; kept
# here with FREEWAY_SHARE so that the command line reads both without SUMO). A simulation has
# 150 s of traffic after its warm-up, so its windows overlap in time: at 200, each scored vehicle
# of u23's first 2,000 windows is a sample 4.25 times (5,356 vehicles, 22,778 samples, 10
# networks). Fewer per simulation spread a set of one size over more networks and vehicles.
WINDOWS_PER_SIMULATION = 200
FREEWAY_SPEED_LIMIT_MPS = (24.6, 31.3)  # 55-70 mph; ramps get RAMP_SPEED_MPS
RAMP_SPEED_MPS = 16.7
CURVE_MIN_LENGTH_M = 80.0
CURVE_POINTS = 12
GREEN_STRETCH = (1.0, 2.0)  # range of the per-network factor on netgenerate's green phase durations
# Range of the per-network speed limit, m/s (30-60 km/h: urban limits in Europe and the US). With one
# limit everywhere (netgenerate's 13.89 m/s) every car cruised near it and was only ever at 5-11 m/s
# while speeding up or braking (`python -m macformer.sim.statistics`: cruising share by speed).
SPEED_LIMIT_MPS = (8.3, 16.7)
# Distances between junctions, m (ranges drawn per network). Blocks of 60-300 m made SUMO's cars
# at >= 8 m/s brake for the next junction so often that they lost 1.0-2.6 m/s over 3 s on average,
# where real cars at 8-14 m/s gain 0.5-0.9 m/s (US-101 train); at 2.5 times those lengths, as
# far apart as the signals of US arterials, they lose 0.3-1.4 m/s (`python -m macformer.sim.statistics`:
# the speed profile).
RAND_MIN_DISTANCE_M = 150  # rand: the shortest edge
RAND_MAX_DISTANCE_M = (375, 750)  # rand: the longest edge
GRID_BLOCK_M = (200, 500)  # grid: block length along x and along y
SPIDER_RING_SPACING_M = (200, 400)  # spider: distance between the rings


@dataclass(frozen=True)
class NetworkSpec:
    kind: str
    seed: int
    lanes: int
    turn_lanes: int
    speed_limit_mps: float
    options: tuple[str, ...]


def random_spec(rng: np.random.Generator, freeway_share: float = FREEWAY_SHARE) -> NetworkSpec:
    if rng.random() < freeway_share:
        return NetworkSpec(
            "freeway",
            int(rng.integers(1 << 30)),
            int(rng.integers(3, 6)),
            0,
            round(float(rng.uniform(*FREEWAY_SPEED_LIMIT_MPS)), 2),
            (),
        )
    kind = URBAN_KINDS[int(rng.integers(len(URBAN_KINDS)))]
    if kind == "rand":
        options = (
            "--rand",
            "--rand.iterations",
            str(int(rng.integers(40, 120))),
            "--rand.min-distance",
            str(RAND_MIN_DISTANCE_M),
            "--rand.max-distance",
            str(int(rng.integers(*RAND_MAX_DISTANCE_M))),
            "--rand.min-angle",
            "35",
        )
    elif kind == "grid":
        options = (
            "--grid",
            "--grid.x-number",
            str(int(rng.integers(3, 7))),
            "--grid.y-number",
            str(int(rng.integers(3, 7))),
            "--grid.x-length",
            str(int(rng.integers(*GRID_BLOCK_M))),
            "--grid.y-length",
            str(int(rng.integers(*GRID_BLOCK_M))),
            "--grid.attach-length",
            "100",
        )
    else:
        arms = int(rng.integers(4, 8))
        options = (
            "--spider",
            "--spider.arm-number",
            str(arms),
            "--spider.circle-number",
            str(int(rng.integers(2, 5))),
            "--spider.space-radius",
            str(int(rng.integers(*SPIDER_RING_SPACING_M))),
            *(("--spider.omit-center",) if arms >= 6 else ()),
        )
    return NetworkSpec(
        kind,
        int(rng.integers(1 << 30)),
        int(rng.integers(1, 4)),
        int(rng.integers(0, 2)),
        round(float(rng.uniform(*SPEED_LIMIT_MPS)), 2),
        options,
    )


def build_network(spec: NetworkSpec, rng: np.random.Generator, workdir: Path) -> Path:
    """Plain XML (netgenerate's, or a freeway's) -> curved edges + random TLS offsets -> netconvert. Returns the .net.xml."""
    workdir = workdir.resolve()
    if spec.kind == "freeway":
        _write_freeway(spec, rng, workdir / "plain.nod.xml", workdir / "plain.edg.xml")
    else:
        raw = workdir / "raw.net.xml"
        run(
            [
                binary("netgenerate"),
                *spec.options,
                "--seed",
                str(spec.seed),
                "--tls.guess",
                "--turn-lanes",
                str(spec.turn_lanes),
                "--default.lanenumber",
                str(spec.lanes),
                "--default.speed",
                str(spec.speed_limit_mps),
                "--sidewalks.guess",
                "--sidewalks.guess.max-speed",
                str(SPEED_LIMIT_MPS[1] + 1.0),  # its default (13.89 m/s) left faster networks bare
                "--junctions.internal-link-detail",
                "8",
                "--no-turnarounds",
                "true",
                "-o",
                str(raw),
            ],
            workdir,
        )
        run([binary("netconvert"), "--sumo-net-file", str(raw), "--plain-output-prefix", str(workdir / "plain")], workdir)
    _curve_edges(workdir / "plain.edg.xml", workdir / "plain.nod.xml", rng)
    _randomise_tls_plans(workdir / "plain.tll.xml", rng)
    net = workdir / "net.net.xml"
    inputs = ["--node-files", "plain.nod.xml", "--edge-files", "plain.edg.xml"]
    for option, name in (("--connection-files", "con"), ("--tllogic-files", "tll"), ("--type-files", "typ")):
        if (workdir / f"plain.{name}.xml").exists():
            inputs += [option, f"plain.{name}.xml"]
    ramps = ["--ramps.guess"] if spec.kind == "freeway" else []
    run(
        [
            binary("netconvert"),
            *inputs,
            *ramps,
            "--junctions.internal-link-detail",
            "8",
            "--crossings.guess",
            "--no-turnarounds",
            "true",
            "-o",
            str(net),
        ],
        workdir,
    )
    return net


def _write_freeway(spec: NetworkSpec, rng: np.random.Generator, node_file: Path, edge_file: Path) -> None:
    """A one-way main line (1.5-3 km) with an on-ramp joining it and an off-ramp leaving it further on."""
    length = float(rng.uniform(1500.0, 3000.0))
    merge, diverge = length * rng.uniform(0.25, 0.4), length * rng.uniform(0.6, 0.8)
    ramp = float(rng.uniform(250.0, 400.0))  # ramp length; ramps lie 40 m to the right of the main line
    nodes = {
        "start": (0.0, 0.0),
        "merge": (merge, 0.0),
        "diverge": (diverge, 0.0),
        "end": (length, 0.0),
        "ramp_start": (merge - ramp, -40.0),
        "ramp_end": (diverge + ramp, -40.0),
    }
    node_file.write_text(
        "<nodes>\n" + "".join(f'  <node id="{name}" x="{x:.2f}" y="{y:.2f}"/>\n' for name, (x, y) in nodes.items()) + "</nodes>\n"
    )
    main = spec.speed_limit_mps
    edges = [  # id, from, to, lanes, speed
        ("main0", "start", "merge", spec.lanes, main),
        ("main1", "merge", "diverge", spec.lanes, main),
        ("main2", "diverge", "end", max(2, spec.lanes - 2), main),  # a lane drop: queues form at it
        ("on_ramp", "ramp_start", "merge", 1, RAMP_SPEED_MPS),
        ("off_ramp", "diverge", "ramp_end", 1, RAMP_SPEED_MPS),
    ]
    # A straight shape of its own keeps each edge out of _curve_edges: a bulge of 12 % would swing a ramp across the main line.
    edge_file.write_text(
        "<edges>\n"
        + "".join(
            f'  <edge id="{name}" from="{a}" to="{b}" numLanes="{lanes}" speed="{speed}" priority="{3 if lanes > 1 else 1}" '
            f'shape="{nodes[a][0]:.2f},{nodes[a][1]:.2f} {nodes[b][0]:.2f},{nodes[b][1]:.2f}" disallow="pedestrian bicycle"/>\n'
            for name, a, b, lanes, speed in edges
        )
        + "</edges>\n"
    )


def _curve_edges(edge_file: Path, node_file: Path, rng: np.random.Generator) -> None:
    nodes = {n.get("id"): np.array([float(n.get("x")), float(n.get("y"))]) for n in ET.parse(node_file).getroot().iter("node")}
    tree = ET.parse(edge_file)
    bulge: dict[tuple[str, str], float] = {}  # one amplitude per node pair, so both directions share a shape
    for edge in tree.getroot().iter("edge"):
        start, end = edge.get("from"), edge.get("to")
        if start not in nodes or end not in nodes or edge.get("shape"):
            continue
        a, b = nodes[start], nodes[end]
        length = float(np.linalg.norm(b - a))
        if length < CURVE_MIN_LENGTH_M:
            continue
        key = (min(start, end), max(start, end))
        if key not in bulge:
            bulge[key] = float(rng.uniform(-0.12, 0.12)) * length if rng.random() < 0.7 else 0.0
        if bulge[key] == 0.0:
            continue
        p, q = (nodes[key[0]], nodes[key[1]])
        s = np.linspace(0.0, 1.0, CURVE_POINTS)
        normal = np.array([-(q - p)[1], (q - p)[0]]) / length
        points = p[None] + s[:, None] * (q - p)[None] + (bulge[key] * np.sin(np.pi * s) ** 2)[:, None] * normal[None]
        if start != key[0]:
            points = points[::-1]
        edge.set("shape", " ".join(f"{x:.2f},{y:.2f}" for x, y in points))
    tree.write(edge_file)


def _randomise_tls_plans(tll_file: Path, rng: np.random.Generator) -> None:
    if not tll_file.exists():
        return
    tree = ET.parse(tll_file)
    stretch = float(rng.uniform(*GREEN_STRETCH))  # one factor per network: its signals share a cycle length
    for logic in tree.getroot().iter("tlLogic"):
        for phase in logic.iter("phase"):
            if "y" not in phase.get("state") and "G" in phase.get("state"):  # green phases only; yellow/all-red stay as built
                phase.set("duration", f"{float(phase.get('duration')) * stretch:.1f}")
        cycle = sum(float(phase.get("duration")) for phase in logic.iter("phase"))
        logic.set("offset", f"{rng.uniform(0, max(cycle, 1.0)):.1f}")
    tree.write(tll_file)
