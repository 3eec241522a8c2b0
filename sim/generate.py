"""`macformer generate`: many short simulations in parallel, each cut into AV2 scenarios.

Deterministic by seed: simulation i draws everything from numpy's generator seeded with
(seed, i) and gets its quota of windows before any simulation runs, so the files do not
depend on the number of workers or on which worker finishes first.

The simulations run in local processes, or as Ray tasks (`ray="auto"` or a cluster address to join one,
"local" to start one on this machine with `workers` CPUs; the `ray` extra). A Ray task writes its windows into
a temporary folder of its node and returns their bytes, which are written here: the files are byte-identical to
a local run's. Every node needs SUMO.
"""

from __future__ import annotations

import math
import resource
import tempfile
import time
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from macformer.data.av2 import write_scenario
from macformer.data.protocol import Protocol
from macformer.sim.convert import lane_map_from_net, tracks_from_fcd
from macformer.sim.network import FREEWAY_SHARE, NETWORK_KINDS, WINDOWS_PER_SIMULATION, build_network, random_spec
from macformer.sim.tools import SimulatorCrash
from macformer.sim.traffic import random_traffic, simulate
from macformer.sim.windows import FREEWAY_WARMUP_S, WARMUP_S, choose_windows, lane_boxes, window_scenario


@dataclass
class SimulationResult:
    index: int
    written: int
    agents: int
    turning: int
    seconds: float
    network: str
    crashed: bool = False  # twice: skipped
    retried: bool = False  # SUMO crashed once and ran again


def simulation_seconds(protocol: Protocol, warmup_s: float = WARMUP_S) -> float:
    """Long enough for the window quota: warm-up plus a few window lengths of traffic."""
    return warmup_s + max(150.0, 12 * protocol.num_timesteps * 0.1)


def _children_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # SUMO's processes, once waited for
    return usage.ru_utime + usage.ru_stime


def run_simulation(
    index: int, seed: int, quota: int, protocol: Protocol, out: Path, freeway_share: float = FREEWAY_SHARE
) -> SimulationResult:
    start, children_start = time.process_time(), _children_cpu_seconds()
    rng = np.random.default_rng([seed, index])
    with tempfile.TemporaryDirectory(prefix=f"macformer-sim{index}-") as tmp:
        workdir = Path(tmp)
        spec = random_spec(rng, freeway_share)
        net = build_network(spec, rng, workdir)
        freeway = spec.kind == "freeway"
        warmup_s = FREEWAY_WARMUP_S if freeway else WARMUP_S
        traffic = random_traffic(rng, simulation_seconds(protocol, warmup_s), freeway=freeway)
        try:
            vehicles, persons, retried = _simulate_retrying_once(net, traffic, workdir, index)
        except SimulatorCrash as crash:
            # Crashed twice: that simulation gives no windows and the next round makes up its quota.
            tqdm.write(f"simulation {index} skipped: {crash}")
            cpu = time.process_time() - start + _children_cpu_seconds() - children_start
            return SimulationResult(index, 0, 0, 0, cpu, spec.kind, crashed=True, retried=True)
        lane_map, _ = lane_map_from_net(net)
        tracks = tracks_from_fcd(vehicles, persons, traffic.lengths)
    windows = choose_windows(tracks, protocol, quota, rng, warmup_s)
    boxes = lane_boxes(lane_map)
    agents = 0
    for number, window in enumerate(windows):
        scenario_id = f"sumo-{seed}-{index:05d}-{number:03d}"
        scenario = window_scenario(tracks, lane_map, boxes, window, protocol, scenario_id, f"sumo-{spec.kind}", index)
        write_scenario(scenario, out)
        agents += scenario.tracks.num_tracks
    cpu = time.process_time() - start + _children_cpu_seconds() - children_start  # a worker runs many simulations
    return SimulationResult(index, len(windows), agents, sum(w.turning for w in windows), cpu, spec.kind, retried=retried)


def simulated_files(
    index: int, seed: int, quota: int, protocol: Protocol, freeway_share: float
) -> tuple[SimulationResult, dict[str, bytes]]:
    """One simulation as a Ray task: its result and the files it wrote, by path relative to the output folder."""
    with tempfile.TemporaryDirectory(prefix="macformer-task-") as tmp:
        result = run_simulation(index, seed, quota, protocol, Path(tmp), freeway_share)
        files = {str(p.relative_to(tmp)): p.read_bytes() for p in sorted(Path(tmp).rglob("*")) if p.is_file()}
    return result, files


class _RayPool:
    """Simulations as Ray tasks; each future's result is the SimulationResult, once its files are written."""

    def __init__(self, address: str, workers: int, out: Path):
        try:
            import ray
        except ImportError:
            raise SystemExit("--ray needs Ray: pip install -e '.[ray]'") from None
        self.ray, self.out = ray, out
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        self.task = ray.remote(simulated_files)

    def submit(self, function, index, seed, quota, protocol, out, freeway_share) -> Future:
        written: Future = Future()

        def write(done: Future) -> None:
            try:
                result, files = done.result()
                for name, data in files.items():
                    (self.out / name).parent.mkdir(parents=True, exist_ok=True)
                    (self.out / name).write_bytes(data)
                written.set_result(result)
            except BaseException as error:  # the task's failure is the future's
                written.set_exception(error)

        self.task.remote(index, seed, quota, protocol, freeway_share).future().add_done_callback(write)
        return written

    def __enter__(self) -> _RayPool:
        return self

    def __exit__(self, *exc) -> None:
        self.ray.shutdown()


def _simulate_retrying_once(net: Path, traffic, workdir: Path, index: int) -> tuple[Path, Path, bool]:
    """(vehicle FCD, person FCD, whether SUMO was retried). SUMO's sublane model segfaults on a few random
    networks, and not always on the same ones: `--seed 25` skipped one simulation in one run and two
    (18 and 33) in another. A rerun that does not crash writes what a first run would have."""
    try:
        return *simulate(net, traffic, workdir), False
    except SimulatorCrash as crash:
        tqdm.write(f"simulation {index} crashed, running it again: {crash}")
    return *simulate(net, traffic, workdir), True


def generate(
    out: Path,
    scenarios: int,
    seed: int,
    protocol: Protocol,
    workers: int = 1,
    progress: bool = True,
    freeway_share: float = FREEWAY_SHARE,
    windows_per_simulation: int = WINDOWS_PER_SIMULATION,
    ray: str | None = None,
) -> dict:
    if windows_per_simulation < 1:
        raise ValueError(f"windows_per_simulation must be at least 1, got {windows_per_simulation}")
    out.mkdir(parents=True, exist_ok=True)
    results: list[SimulationResult] = []
    remaining, next_index = scenarios, 0
    wall = time.perf_counter()
    bar = tqdm(total=scenarios, desc="generate", unit="scenario", disable=not progress)
    with _RayPool(ray, workers, out) if ray else ProcessPoolExecutor(max_workers=workers) as pool:
        while remaining > 0:
            count = math.ceil(remaining / windows_per_simulation)
            quotas = [min(windows_per_simulation, remaining - i * windows_per_simulation) for i in range(count)]
            futures = [
                pool.submit(run_simulation, next_index + i, seed, q, protocol, out, freeway_share) for i, q in enumerate(quotas)
            ]
            for future in as_completed(futures):
                bar.update(future.result().written)
            round_results = [f.result() for f in futures]  # in simulation order
            written = sum(r.written for r in round_results)
            if written == 0 and not any(r.crashed for r in round_results):
                raise RuntimeError("a whole round of simulations produced no window; check the SUMO installation")
            results.extend(round_results)
            crashed = sum(r.crashed for r in results)
            if crashed > len(results) // 2 + 1:  # a few crashes are SUMO's; this many mean a broken installation
                raise RuntimeError(f"SUMO crashed in {crashed} of {len(results)} simulations; check the SUMO installation")
            remaining -= written
            next_index += count
    bar.close()
    total = sum(r.written for r in results)
    cpu = sum(r.seconds for r in results)
    return {
        "scenarios": total,
        "simulations": len(results),
        "protocol": protocol.name,
        "seed": seed,
        "windows_per_simulation": windows_per_simulation,
        "agents_per_scenario": sum(r.agents for r in results) / max(total, 1),
        "turning_share": sum(r.turning for r in results) / max(total, 1),
        "networks": {kind: sum(r.network == kind for r in results) for kind in NETWORK_KINDS},
        "crashed_simulations": sum(r.crashed for r in results),
        "retried_simulations": sum(r.retried for r in results),
        "cpu_seconds": cpu,
        "wall_seconds": time.perf_counter() - wall,
        "scenarios_per_cpu_minute": total / (cpu / 60) if cpu else float("nan"),
        "cpu_seconds_per_scenario": cpu / max(total, 1),
    }
