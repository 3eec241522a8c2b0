"""Faster variants of an exported model: int8 quantisation (CPU; dynamic, or static QDQ calibrated
on scenes) and fp16 (GPU providers).

All keep the contract (inputs and outputs stay float32/bool, fp16 casts inside the
graph) and the metadata, with the weights' sha256 recomputed and the variant recorded.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import onnx

from macformer.runtime.predictor import weights_sha256


def _copy_metadata(source: onnx.ModelProto, target_path: Path, variant: str) -> None:
    target = onnx.load(str(target_path))
    del target.metadata_props[:]
    for prop in source.metadata_props:
        if prop.key != "macformer.weights_sha256":
            target.metadata_props.add(key=prop.key, value=prop.value)
    target.metadata_props.add(key="macformer.variant", value=variant)
    target.metadata_props.add(key="macformer.weights_sha256", value=weights_sha256(target))
    onnx.save(target, str(target_path))


def quantize_int8(model_path: str | Path, out_path: str | Path) -> Path:
    """Dynamic int8 quantisation of MatMul weights (activations stay float)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    out_path = Path(out_path)
    quantize_dynamic(str(model_path), str(out_path), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"])
    _copy_metadata(onnx.load(str(model_path)), out_path, "int8-dynamic")
    return out_path


def calibration_inputs(folders: Iterable[str | Path], count: int) -> Iterator[dict[str, np.ndarray]]:
    """The graph inputs of the first 32-agent call of up to `count` scenes from `folders` (every
    scored agent a target, as in serving), for static quantisation's calibration."""
    from macformer.data import AV1, cut_window, read_scenario
    from macformer.runtime.packing import pack_batches

    scenes = sorted(p for folder in folders for p in Path(folder).iterdir() if p.is_dir())[:count]
    if not scenes:
        raise ValueError(f"no scenario folders in {[str(f) for f in folders]} to calibrate on")
    for scene in scenes:
        yield pack_batches(cut_window(read_scenario(scene), AV1))[0].graph_inputs()


def _weight_products(model_path: Path) -> list[str]:
    """The MatMul/Gemm nodes that multiply by a weight (an initializer): the network's linear layers.
    The others (frame rotations of positions in metres, attention scores) stay float: one uint8
    range over a whole scene's coordinates would cost metres."""
    graph = onnx.load(str(model_path)).graph
    weights = {init.name for init in graph.initializer}
    return [node.name for node in graph.node if node.op_type in ("MatMul", "Gemm") and any(i in weights for i in node.input)]


def quantize_int8_static(model_path: str | Path, out_path: str | Path, calibration: Iterable[dict[str, np.ndarray]]) -> Path:
    """Static int8 quantisation in QDQ form: MatMul/Gemm weights per output channel (int8) and their
    activations (uint8) with ranges calibrated (min/max) on `calibration`'s graph inputs."""
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.inputs = iter(calibration)

        def get_next(self):
            return next(self.inputs, None)

    out_path = Path(out_path)
    prepared = out_path.with_suffix(".prepared.onnx")
    try:
        quant_pre_process(str(model_path), str(prepared), skip_optimization=True, skip_symbolic_shape=True)  # ONNX shapes
        quantize_static(
            str(prepared),
            str(out_path),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_quantize=_weight_products(prepared),
            calibrate_method=CalibrationMethod.MinMax,
        )  # keeps every calibration scene's activations: a few GiB for 16
    finally:
        prepared.unlink(missing_ok=True)
    _copy_metadata(onnx.load(str(model_path)), out_path, "int8-static-qdq")
    return out_path


def convert_fp16(model_path: str | Path, out_path: str | Path) -> Path:
    """float16 weights and compute, float32 inputs and outputs (for CUDA / TensorRT)."""
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    model = onnx.load(str(model_path))
    # IsInf has no float16 kernel in onnxruntime; the distance ops stay float32 for exact nearest-segment choice.
    block = list(DEFAULT_OP_BLOCK_LIST) + ["IsInf", "TopK", "ArgMin", "ReduceMin"]
    converted = convert_float_to_float16(model, keep_io_types=True, op_block_list=block)
    out_path = Path(out_path)
    onnx.save(converted, str(out_path))
    _copy_metadata(model, out_path, "fp16")
    return out_path
