"""Export a trained checkpoint to ONNX with the contract's fixed 32-agent batch.

The graph takes the contract's four arrays (runtime/contract.py) and returns trajectories
in the packing frame and probabilities: the agent-centric transforms, the per-agent
selection of the 128 nearest segments, the relative motions and the back-transform are
all inside, so a service in any language only packs arrays.

Validation follows Hugging Face Optimum: output names match, shapes match, values within
atol of PyTorch on real scenarios; plus `onnx.checker.check_model(full_check=True)`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from macformer import __version__
from macformer.data import cut_window, load_scenario
from macformer.model.checkpoint import load_model
from macformer.model.layers import standard_onnx_attention
from macformer.model.macformer import MacFormer
from macformer.model.mixture import ModeMixture
from macformer.runtime.contract import AGENT_STATE, FORMAT, POINT_ATTRIBUTES, input_specs, output_specs
from macformer.runtime.packing import PackedBatch, pack_batches
from macformer.runtime.predictor import weights_sha256

OPSET = 18  # dynamo writes 18 even when asked for 17; 23 emits an Attention op onnxruntime 1.32 rejects
ATOL = 1e-4


class GraphModule(nn.Module):
    """The exported graph: one 32-agent scene in, predictions for the slots in target_mask out.

    Only the occupied slots (observed at least once) enter the network as context, and
    only the occupied targets among them are predicted: each target is its own
    agent-centric pass, so a target's answer is exactly that of the all-targets call, and
    one target costs about 1/32 of 32. Other slots get zeros.
    """

    def __init__(self, model: MacFormer | ModeMixture):
        super().__init__()
        self.model = model

    def forward(
        self, agent_history: Tensor, agent_valid: Tensor, lane_points: Tensor, lane_valid: Tensor, target_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        occupied = agent_valid.any(dim=-1)  # [32]
        first = torch.arange(occupied.shape[0], device=occupied.device) == 0
        predicted = target_mask & occupied  # [32]
        # With no target (an empty scene, or an empty mask) slot 0 still runs, so no tensor is
        # empty, and its answer is zeroed below.
        run = predicted | (first & ~predicted.any())  # [32]
        context = torch.nonzero(occupied | run)[:, 0]  # [Bc]: context slots, a dynamic size in the graph
        targets = torch.nonzero(run)[:, 0]  # [Bt]
        position = torch.cumsum((occupied | run).long(), dim=0) - 1  # [32]: each slot's row among the context slots
        out = self.model(
            agent_history[context][None],
            agent_valid[context][None],
            lane_points[None],
            lane_valid[None],
            target_slots=position[targets][None],
        )
        keep = predicted[targets].to(out["trajectories"].dtype)  # [Bt]: 0 for the stand-in slot 0
        trajectories = out["trajectories"].new_zeros((occupied.shape[0],) + out["trajectories"].shape[2:])  # [32, K, f, 2]
        probabilities = out["probabilities"].new_zeros((occupied.shape[0], out["probabilities"].shape[-1]))  # [32, K]
        return (
            trajectories.index_copy(0, targets, out["trajectories"][0] * keep[:, None, None, None]),
            probabilities.index_copy(0, targets, out["probabilities"][0] * keep[:, None]),
        )


def metadata(model: MacFormer | ModeMixture, checkpoint: Path, sha256: str, recorded: dict | None = None) -> dict[str, str]:
    """The ONNX metadata_props; `recorded` is the checkpoint dict (its training record goes in too; a mixture's
    components, their configs and sources, in `macformer.mixture`, `macformer.config` being the first's)."""
    config = model.config
    protocol = config.proto
    training = {
        key: recorded[key] for key in ("step", "best_validation_minFDE", "training") if (recorded or {}).get(key) is not None
    }
    return {
        "macformer.training": json.dumps(training),
        "macformer.format": FORMAT,
        "macformer.model_version": __version__,
        "macformer.protocol": protocol.name,
        "macformer.history": str(protocol.history),
        "macformer.future": str(protocol.future),
        "macformer.num_modes": str(config.num_modes),
        "macformer.dim": str(config.dim),
        "macformer.agent_state": json.dumps(list(AGENT_STATE)),
        "macformer.point_attributes": json.dumps(list(POINT_ATTRIBUTES)),
        "macformer.config": json.dumps(config.to_dict()),
        "macformer.weights_sha256": sha256,
        **(
            {
                "macformer.mixture": json.dumps(
                    {
                        "merge_radius_m": model.merge_radius_m,
                        "pooled_ranking": model.pooled_ranking is not None,
                        "components": [
                            {"sources": component["sources"], "config": component["config"]}
                            for component in recorded["components"]
                        ],
                    }
                )
            }
            if isinstance(model, ModeMixture)
            else {}
        ),
    }


def example_batch(protocol) -> PackedBatch:
    """A small real-shaped scene for tracing: three agents on a two-lane road, two of them targets
    (so the trace keeps the number of targets apart from the number of context agents)."""
    from macformer.data.scenario import LaneMap, LaneSegment, Scenario, Tracks

    t = protocol.num_timesteps
    steps = np.arange(t) * 0.1
    position = np.stack([np.stack([10 * steps + 5 * i, np.full(t, 3.5 * (i % 2))], -1) for i in range(3)])
    velocity = np.broadcast_to(np.array([10.0, 0.0]), position.shape).copy()
    tracks = Tracks(
        [f"a{i}" for i in range(3)],
        ["vehicle"] * 3,
        np.array([3, 2, 2]),
        position,
        np.zeros((3, t)),
        velocity,
        np.ones((3, t), bool),
    )
    lanes = {
        i: LaneSegment(i, np.array([[-50.0, 3.5 * (i - 1), 0], [150.0, 3.5 * (i - 1), 0]]), np.zeros((0, 3)), np.zeros((0, 3)))
        for i in (1, 2)
    }
    scenario = Scenario("example", tracks, protocol.history, LaneMap(lanes), "a0")
    return pack_batches(scenario, targets=["a0", "a1"])[0]


@contextlib.contextmanager
def _quiet_symbolic_shapes():
    """torch.export warns with a whole graph listing about the data-dependent sizes (occupied
    slots, used segments), which are intended; keep its errors."""
    logger = logging.getLogger("torch.fx.experimental.symbolic_shapes")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


@dataclass
class ExportReport:
    path: Path
    seconds: float
    size_bytes: int
    sha256: str
    checks: list[str] = field(default_factory=list)
    max_difference: dict[str, float] = field(default_factory=dict)
    passed: bool = True


def export(
    checkpoint: str | Path,
    out: str | Path,
    opset: int = OPSET,
    validate_on: list[str | Path] = (),
    fmt: str = "onnx",
    name: str = "macformer",
    standard_ops: bool = False,
) -> ExportReport:
    """Export, embed metadata, validate. fmt "triton" writes <out>/<name>/config.pbtxt + <out>/<name>/1/model.onnx.

    standard_ops: attention as standard ONNX operators, not onnxruntime's fused
    com.microsoft.MultiHeadAttention (for other runtimes; slower on onnxruntime).
    """
    checkpoint = Path(checkpoint)
    model, recorded = load_model(checkpoint)
    graph = GraphModule(model).eval()
    protocol = model.config.proto
    out = Path(out)
    onnx_path = out / name / "1" / "model.onnx" if fmt == "triton" else out
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    example = example_batch(protocol)
    inputs = tuple(torch.from_numpy(x) for x in example.graph_inputs().values())
    names = [spec.name for spec in input_specs(protocol)]
    outputs = [spec.name for spec in output_specs(protocol, model.config.num_modes)]
    with _quiet_symbolic_shapes(), standard_onnx_attention() if standard_ops else contextlib.nullcontext():
        torch.onnx.export(
            graph,
            inputs,
            str(onnx_path),
            input_names=names,
            output_names=outputs,
            opset_version=opset,
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    proto = onnx.load(str(onnx_path))
    sha256 = weights_sha256(proto)
    for key, value in {
        **metadata(model, checkpoint, sha256, recorded),
        "macformer.attention": "standard" if standard_ops else "fused",
    }.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(onnx_path))  # one file: onnxruntime's quantisation tools need it
    report = ExportReport(onnx_path, time.perf_counter() - started, onnx_path.stat().st_size, sha256)
    _check(graph, onnx_path, example, validate_on, report)
    if fmt == "triton":
        (out / name / "config.pbtxt").write_text(triton_config(name, protocol, model.config.num_modes))
    return report


def validate(checkpoint: str | Path, onnx_path: str | Path, validate_on: list[str | Path] = ()) -> ExportReport:
    """export()'s checks on a file exported before (the bundled model, say), against the checkpoint it came from."""
    model, _ = load_model(Path(checkpoint))
    onnx_path = Path(onnx_path)
    report = ExportReport(onnx_path, 0.0, onnx_path.stat().st_size, weights_sha256(onnx.load(str(onnx_path))))  # nothing exported
    _check(GraphModule(model).eval(), onnx_path, example_batch(model.config.proto), validate_on, report)
    return report


def _check(
    graph: GraphModule, onnx_path: Path, example: PackedBatch, validate_on: list[str | Path], report: ExportReport
) -> None:
    """check_model, then Optimum's checks on the example batch and the first batch of each scenario."""
    onnx.checker.check_model(str(onnx_path), full_check=True)
    report.checks.append("[✓] onnx.checker.check_model(full_check=True)")
    protocol = graph.model.config.proto
    batches = [example] + [b for path in validate_on for b in pack_batches(cut_window(load_scenario(path), protocol))[:1]]
    _validate(graph, onnx_path, batches, report)


def _validate(graph: GraphModule, onnx_path: Path, batches: list[PackedBatch], report: ExportReport) -> None:
    import onnxruntime as ort

    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    expected = [o.name for o in session.get_outputs()]
    reference_names = ["trajectories", "probabilities"]
    ok = expected == reference_names
    report.checks.append(f"[{'✓' if ok else 'x'}] ONNX model output names match reference model ({', '.join(expected)})")
    report.passed &= ok
    worst = {name: 0.0 for name in reference_names}
    shapes_ok = True
    for batch in batches:
        with torch.no_grad():
            reference = [t.numpy() for t in graph(*(torch.from_numpy(x) for x in batch.graph_inputs().values()))]
        produced = session.run(None, batch.graph_inputs())
        for name, ref, got in zip(reference_names, reference, produced):
            shapes_ok &= ref.shape == got.shape
            worst[name] = max(worst[name], float(np.abs(ref - got).max()))
    report.checks.append(f"[{'✓' if shapes_ok else 'x'}] output shapes match on {len(batches)} scene(s)")
    report.passed &= shapes_ok
    for name, difference in worst.items():
        close = difference <= ATOL
        report.checks.append(f'[{"✓" if close else "x"}] "{name}" values close (atol {ATOL}): max difference {difference:.2e}')
        report.passed &= close
    report.max_difference = worst
    alone = max(_target_alone_difference(session, batch) for batch in batches)
    report.checks.append(
        f"[{'✓' if alone <= ATOL else 'x'}] a target predicted alone gets its answer in the full call "
        f"(atol {ATOL}): max difference {alone:.2e}"
    )
    report.passed &= alone <= ATOL


def _target_alone_difference(session, batch: PackedBatch) -> float:
    """Largest difference between the first target's outputs predicted alone and with every target;
    also checks that the slots left out of target_mask come back as zeros."""
    inputs = batch.graph_inputs()
    together = session.run(None, inputs)
    mask = np.zeros_like(inputs["target_mask"])
    mask[0] = True
    alone = session.run(None, {**inputs, "target_mask": mask})
    differences = [np.abs(a[0] - b[0]).max() for a, b in zip(alone, together)]
    differences += [np.abs(a[1:]).max() for a in alone]  # zeros elsewhere
    return float(max(differences))


_TRITON_TYPES = {"float32": "TYPE_FP32", "bool": "TYPE_BOOL"}


def triton_config(name: str, protocol, num_modes: int) -> str:
    """config.pbtxt for Triton's onnxruntime backend: no batching dimension, the contract's fixed dims."""

    def block(specs) -> str:
        entries = [
            f'  {{\n    name: "{s.name}"\n    data_type: {_TRITON_TYPES[s.dtype]}\n'
            f"    dims: [ {', '.join(map(str, s.shape))} ]\n  }}"
            for s in specs
        ]
        return ",\n".join(entries)

    return (
        f'name: "{name}"\nplatform: "onnxruntime_onnx"\nmax_batch_size: 0\n'
        f"input [\n{block(input_specs(protocol))}\n]\noutput [\n{block(output_specs(protocol, num_modes))}\n]\n"
    )


def format_report(report: ExportReport) -> str:
    lines = [f"Validating ONNX model {report.path}..."] + [f"\t-{check}" for check in report.checks]
    status = "✅ export succeeded" if report.passed else "❌ validation failed"
    lines.append(
        f"{status}: {report.path} ({report.size_bytes / 1e6:.1f} MB, {report.seconds:.1f} s, "
        f"weights sha256 {report.sha256[:12]}...)"
    )
    return "\n".join(lines)
