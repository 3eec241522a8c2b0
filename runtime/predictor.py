"""The torch-free predictor: an exported MacFormer ONNX file on onnxruntime.

    predictor = Predictor("model.onnx", provider="cpu", threads=2)
    result = predictor.predict(scenario)            # every observed agent, or targets=[...]
    result.predictions["138951"].trajectories       # [K, f, 2] world frame

Loading checks the file's metadata (format, protocol, modes) and the sha256 of its
weights, and that its inputs and outputs are the contract's. Providers: "cpu", "cuda",
"tensorrt"; when the requested one is not in this onnxruntime build, the predictor falls
back to the next one and says so (`predictor.fallback`).
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from macformer import __version__
from macformer.data.prediction import Prediction
from macformer.data.protocol import cut_window, get_protocol
from macformer.data.scenario import TIMESTEP_S, Scenario
from macformer.runtime.contract import FORMAT, input_specs, output_specs
from macformer.runtime.lanes import LaneSegments
from macformer.runtime.packing import PackedBatch, pack_batches

PROVIDERS = {
    "cpu": ["CPUExecutionProvider"],
    "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],
    "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
}
JSON_METADATA = ("macformer.config", "macformer.training", "macformer.agent_state", "macformer.point_attributes")
REQUIRED_METADATA = ("macformer.format", "macformer.protocol", "macformer.num_modes", "macformer.weights_sha256")
BUNDLED_MODEL = Path(__file__).resolve().parent / "models" / "macformer-s-av1.onnx"
# onnxruntime graph rewrites left out on the CPU provider: at hidden size 64 its fused
# SkipLayerNormalization takes 46 ms on [168000, 64] where LayerNormalization takes 16 ms and
# the Add a few (benchmarks/README.md, "Profile and changes").
CPU_DISABLED_OPTIMIZERS = ("SkipLayerNormFusion",)


class ModelError(ValueError):
    """A model file that is not a usable MacFormer export."""


def bundled_model() -> Path | None:
    return BUNDLED_MODEL if BUNDLED_MODEL.is_file() else None


def weights_sha256(model) -> str:
    """sha256 over a model's initializers (name and raw bytes, sorted by name), as recorded at export.

    model: an onnx.ModelProto or the path of an .onnx file.
    """
    import onnx

    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    digest = hashlib.sha256()
    for tensor in sorted(model.graph.initializer, key=lambda t: t.name):
        digest.update(tensor.name.encode())
        digest.update(onnx.numpy_helper.to_array(tensor).tobytes())
    return digest.hexdigest()


@dataclass
class PredictionResult:
    predictions: dict[str, Prediction]  # track id -> K trajectories (world frame) and probabilities
    future_times_s: np.ndarray  # [f] seconds after the prediction time
    timings_ms: dict[str, float]  # preprocess, inference, postprocess, total
    batches: int


@dataclass
class PreparedScene:
    """A scene packed for the graph: its window and the 32-agent batches it needs."""

    window: Scenario
    batches: list[PackedBatch]
    preprocess_ms: float


class Predictor:
    def __init__(
        self,
        model: str | Path | None = None,
        provider: str = "cpu",
        threads: int | None = None,
        warmup: int = 1,
        verify: bool = True,
        disabled_optimizers: tuple[str, ...] | None = None,
        profile_prefix: str | None = None,
    ):
        path = Path(model) if model else bundled_model()
        if path is None:
            raise ModelError("no model given and no trained model is bundled with this installation")
        if not path.is_file():
            raise ModelError(f"{path}: no such model file")
        if provider not in PROVIDERS:
            raise ModelError(f"unknown provider {provider!r}; expected one of {sorted(PROVIDERS)}")
        self.path = path
        available = ort.get_available_providers()
        wanted = [p for p in PROVIDERS[provider] if p in available]
        self.fallback = None
        if wanted[0] != PROVIDERS[provider][0]:
            self.fallback = (
                f"{PROVIDERS[provider][0]} is not available in this onnxruntime build "
                f"(available: {', '.join(available)}); running on {wanted[0]}"
            )
            warnings.warn(self.fallback, RuntimeWarning, stacklevel=2)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        if profile_prefix:  # onnxruntime's profiler on every call; session.end_profiling() writes the JSON and returns its path
            options.enable_profiling = True
            options.profile_file_prefix = profile_prefix
        try:
            if disabled_optimizers is None:  # the default: what is fastest for the provider
                disabled_optimizers = CPU_DISABLED_OPTIMIZERS if wanted[0] == "CPUExecutionProvider" else ()
            self.session = ort.InferenceSession(
                str(path), options, providers=wanted, disabled_optimizers=list(disabled_optimizers)
            )
        except Exception as error:  # onnxruntime raises its own exception types for unreadable files
            raise ModelError(f"{path}: onnxruntime cannot load it ({type(error).__name__}: {error})") from None
        self.providers = self.session.get_providers()
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = [key for key in REQUIRED_METADATA if key not in self.metadata]
        if missing:
            raise ModelError(f"{path}: not a MacFormer export (metadata {missing} missing)")
        if self.metadata["macformer.format"] != FORMAT:
            raise ModelError(
                f"{path}: exported for contract {self.metadata['macformer.format']}, this runtime speaks {FORMAT} "
                "(its target_mask input computes only the agents asked for); re-export the checkpoint: "
                f"macformer export --checkpoint CHECKPOINT --out {path.name}"
            )
        self.protocol = get_protocol(self.metadata["macformer.protocol"])
        self.num_modes = int(self.metadata["macformer.num_modes"])
        self.name = path.stem  # the model's name everywhere: eval tables, predictions, the service's routes
        # Files exported by 0.1.0 recorded "NAME@VERSION"; later ones the version alone.
        self.version = self.metadata.get("macformer.model_version", __version__).rpartition("@")[2]
        if verify and weights_sha256(path) != self.metadata["macformer.weights_sha256"]:
            raise ModelError(f"{path}: the weights do not match the sha256 recorded at export (corrupted or altered file)")
        self._check_contract()
        for _ in range(warmup):
            self.session.run(None, self._empty_inputs())

    def _check_contract(self) -> None:
        types = {"tensor(float)": "float32", "tensor(bool)": "bool"}
        graph = {i.name: (tuple(i.shape), types.get(i.type)) for i in self.session.get_inputs()}
        graph_out = {o.name: (tuple(o.shape), types.get(o.type)) for o in self.session.get_outputs()}
        for specs, found in ((input_specs(self.protocol), graph), (output_specs(self.protocol, self.num_modes), graph_out)):
            for spec in specs:
                if found.get(spec.name) != (spec.shape, spec.dtype):
                    raise ModelError(
                        f"{self.path}: tensor {spec.name!r} is {found.get(spec.name)}, "
                        f"the contract says {(spec.shape, spec.dtype)}"
                    )

    def _empty_inputs(self) -> dict[str, np.ndarray]:
        return {spec.name: np.zeros(spec.shape, spec.dtype) for spec in input_specs(self.protocol)}

    @staticmethod
    def _to_world(batch: PackedBatch, outputs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        trajectories, probabilities = outputs
        return trajectories.astype(np.float64) + batch.origin, probabilities.astype(np.float64)

    def run_inputs(self, inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """One raw graph call: the contract's inputs -> [trajectories, probabilities] (packing frame)."""
        return self.session.run(None, inputs)

    def prepare(
        self,
        scenario: Scenario,
        targets: list[str] | None = None,
        current_step: int | None = None,
        segments: LaneSegments | None = None,
    ) -> PreparedScene:
        """Cut the model's window at `current_step` and pack it (see `predict`)."""
        start = time.perf_counter()
        window = cut_window(scenario, self.protocol, current_step)
        batches = pack_batches(window, targets, segments)
        return PreparedScene(window, batches, (time.perf_counter() - start) * 1e3)

    def collect(self, scene: PreparedScene, outputs: list[list[np.ndarray]]) -> dict[str, Prediction]:
        """Graph outputs of each of the scene's batches -> world-frame predictions of its targets."""
        predictions = {}
        for batch, output in zip(scene.batches, outputs):
            trajectories, probabilities = self._to_world(batch, output)  # [32, K, f, 2], [32, K]
            for slot in np.flatnonzero(batch.is_target):
                predictions[scene.window.tracks.ids[batch.track_index[slot]]] = Prediction(
                    trajectories[slot], probabilities[slot]
                )
        return predictions

    @property
    def future_times_s(self) -> np.ndarray:
        return np.arange(1, self.protocol.future + 1) * TIMESTEP_S

    def predict(
        self,
        scenario: Scenario,
        targets: list[str] | None = None,
        current_step: int | None = None,
        segments: LaneSegments | None = None,
    ) -> PredictionResult:
        """Predict `targets` (default: focal + scored, or every observed agent) at `current_step`.

        A window is cut with the model's protocol; more than 32 targets run as several
        32-agent graph calls. `segments` (the map's `segment_lanes`) can be passed in when
        the same map serves many requests.
        """
        start = time.perf_counter()
        scene = self.prepare(scenario, targets, current_step, segments)
        packed = time.perf_counter()
        outputs = [self.run_inputs(batch.graph_inputs()) for batch in scene.batches]
        inferred = time.perf_counter()
        predictions = self.collect(scene, outputs)
        done = time.perf_counter()
        timings = {
            "preprocess": packed - start,
            "inference": inferred - packed,
            "postprocess": done - inferred,
            "total": done - start,
        }
        return PredictionResult(predictions, self.future_times_s, {k: v * 1e3 for k, v in timings.items()}, len(scene.batches))

    def model_ref(self) -> dict:
        """What every answer says of the model that made it: {"name", "version", "protocol"}."""
        return {"name": self.name, "version": self.version, "protocol": self.protocol.name}

    def describe(self) -> dict:
        return {
            "path": str(self.path),
            "providers": self.providers,
            "fallback": self.fallback,
            "protocol": self.protocol.name,
            "num_modes": self.num_modes,
            "metadata": {k: (json.loads(v) if k in JSON_METADATA else v) for k, v in self.metadata.items()},
        }
