"""The Open Inference Protocol v2 (KServe / Triton): health, metadata and raw-tensor inference.

The model's tensors are the array contract (docs/contract.md): one 32-agent scene in a
packing frame. Clients that already pack their own inputs (Triton or KServe clients,
services in other languages) use this route; everyone else uses /v1/predict.
"""

from __future__ import annotations

import math

import numpy as np
from fastapi import APIRouter, Request

from macformer import __version__
from macformer.runtime.contract import input_specs, output_specs
from macformer.server.schemas import InferRequest, InferResponse, ModelMetadata, ServerMetadata
from macformer.server.service import ApiError, Service, ServiceDep

router = APIRouter(prefix="/v2", tags=["open inference protocol v2"])
health = APIRouter(prefix="/v2/health", tags=["open inference protocol v2"])  # never behind the token

DATATYPES = {"float32": "FP32", "bool": "BOOL"}


@health.get("/live")
async def live() -> dict:
    return {"live": True}


@health.get("/ready")
async def ready(request: Request) -> dict:
    if getattr(request.app.state, "service", None) is None:
        raise ApiError(503, "the model is not loaded yet", headers={"Retry-After": "1"})
    return {"ready": True}


@router.get("", response_model=ServerMetadata)
async def server_metadata() -> ServerMetadata:
    return ServerMetadata(name="macformer", version=__version__, extensions=[])


def _model(name: str, service: Service) -> Service:
    if name != service.model_name:
        raise ApiError(404, f"model {name!r} is not served here (this server serves {service.model_name!r})",
                       [{"loc": "model_name", "msg": "unknown model"}])
    return service


def _specs(service: Service):
    protocol = service.predictor.protocol
    return input_specs(protocol), output_specs(protocol, service.predictor.num_modes)


def _tensor_metadata(spec) -> dict:
    return {"name": spec.name, "datatype": DATATYPES[spec.dtype], "shape": list(spec.shape)}


@router.get("/models/{model_name}", response_model=ModelMetadata)
async def model_metadata(model_name: str, service: ServiceDep) -> ModelMetadata:
    _model(model_name, service)
    inputs, outputs = _specs(service)
    return ModelMetadata(name=model_name, versions=[service.model_version], platform="onnxruntime_onnx",
                         inputs=[_tensor_metadata(s) for s in inputs], outputs=[_tensor_metadata(s) for s in outputs])


@router.get("/models/{model_name}/ready")
async def model_ready(model_name: str, service: ServiceDep) -> dict:
    _model(model_name, service)
    return {"name": model_name, "ready": True}


def _decode(request: InferRequest, service: Service) -> dict[str, np.ndarray]:
    """The request's tensors as the contract's arrays, or a 400 naming the tensor."""
    specs = {spec.name: spec for spec in _specs(service)[0]}
    given = {tensor.name: (i, tensor) for i, tensor in enumerate(request.inputs)}
    unknown = sorted(set(given) - set(specs))
    missing = sorted(set(specs) - set(given))
    if unknown or missing or len(given) != len(request.inputs):
        detail = [{"loc": "inputs", "msg": f"unknown tensor {n!r}"} for n in unknown]
        detail += [{"loc": "inputs", "msg": f"missing tensor {n!r}"} for n in missing]
        if len(given) != len(request.inputs):
            detail.append({"loc": "inputs", "msg": "a tensor name appears more than once"})
        raise ApiError(400, f"the inputs must be exactly {sorted(specs)}", detail)
    arrays = {}
    for name, spec in specs.items():
        i, tensor = given[name]
        loc = f"inputs.{i}"
        if tensor.datatype != DATATYPES[spec.dtype]:
            raise ApiError(400, f"{name}: datatype must be {DATATYPES[spec.dtype]}", [{"loc": f"{loc}.datatype", "msg": "wrong datatype"}])
        if tuple(tensor.shape) != spec.shape:
            raise ApiError(400, f"{name}: shape must be {list(spec.shape)}, got {tensor.shape}",
                           [{"loc": f"{loc}.shape", "msg": "wrong shape"}])
        if len(tensor.data) != math.prod(spec.shape):
            raise ApiError(400, f"{name}: {len(tensor.data)} values for shape {list(spec.shape)}",
                           [{"loc": f"{loc}.data", "msg": f"needs {math.prod(spec.shape)} values"}])
        values = np.asarray(tensor.data, dtype=np.float64 if spec.dtype == "float32" else None)
        if spec.dtype == "float32":
            if not np.isfinite(values).all() or np.abs(values).max(initial=0) > 1e6:
                raise ApiError(400, f"{name}: values must be finite and within ±1e6 (a packing frame in metres)",
                               [{"loc": f"{loc}.data", "msg": "non-finite or out-of-range value"}])
        elif values.dtype != bool:
            raise ApiError(400, f"{name}: BOOL data must be true/false", [{"loc": f"{loc}.data", "msg": "not booleans"}])
        arrays[name] = values.astype(spec.dtype).reshape(spec.shape)
    return arrays


@router.post("/models/{model_name}/infer", response_model=InferResponse)
async def infer(model_name: str, request: InferRequest, service: ServiceDep) -> InferResponse:
    _model(model_name, service)
    inputs = _decode(request, service)
    output_specs_ = _specs(service)[1]
    wanted = [o.name for o in request.outputs] if request.outputs else [s.name for s in output_specs_]
    unknown = sorted(set(wanted) - {s.name for s in output_specs_})
    if unknown:
        raise ApiError(400, f"unknown output(s) {unknown}", [{"loc": "outputs", "msg": f"unknown output {n!r}"} for n in unknown])
    values = dict(zip([s.name for s in output_specs_], await service.batcher.run_raw(inputs)))
    service.metrics.graph_calls.inc()
    outputs = [{"name": name, "shape": list(values[name].shape), "datatype": DATATYPES[str(values[name].dtype)],
                "data": values[name].ravel().tolist()} for name in wanted]
    return InferResponse(model_name=model_name, model_version=service.model_version, id=request.id, outputs=outputs)
