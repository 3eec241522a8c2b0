"""Faster variants of an exported model: int8 dynamic quantisation (CPU) and fp16 (GPU providers).

Both keep the contract (inputs and outputs stay float32/bool, fp16 casts inside the
graph) and the metadata, with the weights' sha256 recomputed and the variant recorded.
"""

from __future__ import annotations

from pathlib import Path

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
