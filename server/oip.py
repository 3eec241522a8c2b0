"""The Open Inference Protocol v2 (KServe / Triton): health, metadata and raw-tensor inference.

The model's tensors are the array contract (docs/contract.md): one 32-agent scene in a
packing frame. Clients that already pack their own inputs (Triton or KServe clients,
services in other languages) use this route; everyone else uses /v1/predict.
"""

from __future__ import annotations

import math

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from pydantic.json_schema import models_json_schema

from macformer import __version__
from macformer.runtime.contract import input_specs, output_specs
from macformer.server.schemas import InferRequest, InferResponse, ModelMetadata, ServerMetadata
from macformer.server.service import ApiError, Service, ServiceDep, disconnection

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
    return ServerMetadata(name="macformer", version=__version__, extensions=["binary_tensor_data"])


def _model(name: str, service: Service) -> Service:
    if name != service.model_name:
        raise ApiError(
            404,
            f"model {name!r} is not served here (this server serves {service.model_name!r})",
            [{"loc": "model_name", "msg": "unknown model"}],
        )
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
    return ModelMetadata(
        name=model_name,
        versions=[service.model_version],
        platform="onnxruntime_onnx",
        inputs=[_tensor_metadata(s) for s in inputs],
        outputs=[_tensor_metadata(s) for s in outputs],
    )


@router.get("/models/{model_name}/ready")
async def model_ready(model_name: str, service: ServiceDep) -> dict:
    _model(model_name, service)
    return {"name": model_name, "ready": True}


HEADER_LENGTH = "Inference-Header-Content-Length"  # the binary tensor data extension: JSON, then raw tensor bytes
BINARY = "application/octet-stream"


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    """(JSON header, binary tensor data) of an infer body; without the header length it is all JSON."""
    if header_length is None:
        return body, b""
    # ASCII digits only: str.isdigit() is also true for "²", which int() refuses
    if not (header_length.isascii() and header_length.isdigit()) or int(header_length) > len(body):
        raise ApiError(
            400,
            f"{HEADER_LENGTH} must be a byte count within the body ({len(body)} bytes), got {header_length!r}",
            [{"loc": f"header.{HEADER_LENGTH.lower()}", "msg": "not a byte count within the body"}],
        )
    return body[: int(header_length)], body[int(header_length) :]


def _parse(json_header: bytes) -> InferRequest:
    """The JSON part of an infer request, whatever its content type (Triton's client sends none that says JSON)."""
    try:
        return InferRequest.model_validate_json(json_header)
    except ValidationError as error:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in error.errors()]) from None


def _tensor_values(spec, tensor, loc: str, binary: bytes, offset: int) -> tuple[np.ndarray, int]:
    """One input's values (from its JSON data or its slice of the binary data) and the next binary offset."""
    count = math.prod(spec.shape)
    size = (tensor.parameters or {}).get("binary_data_size")
    if size is not None:
        if tensor.data is not None:
            raise ApiError(
                400, f"{spec.name}: give data or parameters.binary_data_size, not both", [{"loc": loc, "msg": "data twice"}]
            )
        itemsize = np.dtype(spec.dtype).itemsize
        if not isinstance(size, int) or size != count * itemsize:
            raise ApiError(
                400,
                f"{spec.name}: binary_data_size must be {count * itemsize} bytes ({count} x {itemsize}), got {size}",
                [{"loc": f"{loc}.parameters.binary_data_size", "msg": "wrong byte count"}],
            )
        if offset + size > len(binary):
            raise ApiError(
                400,
                f"{spec.name}: the binary data ends {offset + size - len(binary)} bytes short",
                [{"loc": f"{loc}.parameters.binary_data_size", "msg": "past the end of the body"}],
            )
        raw = binary[offset : offset + size]
        if spec.dtype == "bool":
            values = np.frombuffer(raw, np.uint8)
            if values.max(initial=0) > 1:
                raise ApiError(400, f"{spec.name}: BOOL bytes must be 0 or 1", [{"loc": loc, "msg": "not booleans"}])
            return values.astype(bool), offset + size
        return np.frombuffer(raw, np.dtype(spec.dtype).newbyteorder("<")).astype(np.float64), offset + size
    if tensor.data is None:
        raise ApiError(
            400,
            f"{spec.name}: no data (give data, or parameters.binary_data_size with the bytes after the JSON)",
            [{"loc": f"{loc}.data", "msg": "missing"}],
        )
    if len(tensor.data) != count:
        raise ApiError(
            400,
            f"{spec.name}: {len(tensor.data)} values for shape {list(spec.shape)}",
            [{"loc": f"{loc}.data", "msg": f"needs {count} values"}],
        )
    try:
        return np.asarray(tensor.data, dtype=np.float64 if spec.dtype == "float32" else None), offset
    except OverflowError:  # an integer literal beyond any float (309 digits and more)
        raise ApiError(
            400, f"{spec.name}: a value is too large for {DATATYPES[spec.dtype]}", [{"loc": f"{loc}.data", "msg": "out of range"}]
        ) from None


def _decode(request: InferRequest, binary: bytes, service: Service) -> dict[str, np.ndarray]:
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
        raise ApiError(400, f"the inputs must be exactly {sorted(specs)}: " + ", ".join(d["msg"] for d in detail), detail)
    arrays, offset = {}, 0
    for i, tensor in enumerate(request.inputs):  # binary data comes in the order of the inputs
        spec, loc = specs[tensor.name], f"inputs.{i}"
        if tensor.datatype != DATATYPES[spec.dtype]:
            raise ApiError(
                400,
                f"{spec.name}: datatype must be {DATATYPES[spec.dtype]}",
                [{"loc": f"{loc}.datatype", "msg": "wrong datatype"}],
            )
        if tuple(tensor.shape) != spec.shape:
            raise ApiError(
                400,
                f"{spec.name}: shape must be {list(spec.shape)}, got {tensor.shape}",
                [{"loc": f"{loc}.shape", "msg": "wrong shape"}],
            )
        values, offset = _tensor_values(spec, tensor, loc, binary, offset)
        if spec.dtype == "float32":
            if not np.isfinite(values).all() or np.abs(values).max(initial=0) > 1e6:
                raise ApiError(
                    400,
                    f"{spec.name}: values must be finite and within ±1e6 (a packing frame in metres)",
                    [{"loc": f"{loc}.data", "msg": "non-finite or out-of-range value"}],
                )
        elif values.dtype != bool:
            raise ApiError(400, f"{spec.name}: BOOL data must be true/false", [{"loc": f"{loc}.data", "msg": "not booleans"}])
        arrays[spec.name] = values.astype(spec.dtype).reshape(spec.shape)
    if offset != len(binary):
        raise ApiError(
            400,
            f"{len(binary) - offset} bytes of binary data are not claimed by any input's binary_data_size",
            [{"loc": f"header.{HEADER_LENGTH.lower()}", "msg": "binary data left over"}],
        )
    return arrays


def _wants_binary(request: InferRequest, name: str) -> bool:
    """Binary output: asked per output (parameters.binary_data) or for all (request parameters.binary_data_output)."""
    for output in request.outputs or []:
        if output.name == name and (output.parameters or {}).get("binary_data") is not None:
            return bool(output.parameters["binary_data"])
    return bool((request.parameters or {}).get("binary_data_output", False))


INFER_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/InferRequest"}},
            BINARY: {
                "schema": {"type": "string", "format": "binary"},
                "description": f"binary tensor data extension: the JSON InferRequest ({HEADER_LENGTH} bytes), then the raw "
                "bytes of each input that has parameters.binary_data_size, in input order",
            },
        },
    }
}


def request_schemas() -> dict:
    """OpenAPI components for the infer body, which the route reads itself (JSON or JSON + binary)."""
    _, schema = models_json_schema([(InferRequest, "validation")], ref_template="#/components/schemas/{model}")
    return schema["$defs"]


@router.post(
    "/models/{model_name}/infer",
    response_model=InferResponse,
    openapi_extra=INFER_BODY,
    responses={
        200: {
            "content": {BINARY: {}},
            "description": f"JSON, or with binary outputs JSON ({HEADER_LENGTH} bytes) followed by their raw bytes",
        }
    },
)
async def infer(model_name: str, raw: Request, service: ServiceDep) -> Response:
    _model(model_name, service)
    json_header, binary = _split_body(await raw.body(), raw.headers.get(HEADER_LENGTH))
    request = await run_in_threadpool(_parse, json_header)  # a large body's parsing must not stall the event loop
    if request.model_name not in (None, model_name):
        raise ApiError(
            400,
            f"the body names model {request.model_name!r}, the path {model_name!r}",
            [{"loc": "model_name", "msg": "differs from the model in the path"}],
        )
    inputs = await run_in_threadpool(_decode, request, binary, service)
    output_specs_ = _specs(service)[1]
    wanted = [o.name for o in request.outputs] if request.outputs else [s.name for s in output_specs_]
    unknown = sorted(set(wanted) - {s.name for s in output_specs_})
    if unknown:
        raise ApiError(400, f"unknown output(s) {unknown}", [{"loc": "outputs", "msg": f"unknown output {n!r}"} for n in unknown])
    job = await service.infer(raw=inputs, client_gone=disconnection(raw))  # the same queue bound and timeout as /v1/predict
    values = dict(zip([s.name for s in output_specs_], job.outputs[0]))
    outputs, chunks = [], []
    for name in wanted:
        value = values[name]
        entry = {"name": name, "shape": list(value.shape), "datatype": DATATYPES[str(value.dtype)]}
        if _wants_binary(request, name):
            chunks.append(np.ascontiguousarray(value, value.dtype.newbyteorder("<")).tobytes())
            entry["parameters"] = {"binary_data_size": len(chunks[-1])}
        else:
            entry["data"] = value.ravel().tolist()
        outputs.append(entry)
    document = InferResponse(model_name=model_name, model_version=service.model_version, id=request.id, outputs=outputs)
    header = document.model_dump_json(exclude_none=True).encode()
    if not chunks:
        return Response(header, media_type="application/json")
    return Response(header + b"".join(chunks), media_type=BINARY, headers={HEADER_LENGTH: str(len(header))})
