"""Request and response bodies of the HTTP API (pydantic: they are the OpenAPI schema too)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from macformer.data.json_format import FiniteFloat, LaneMapJSON, ObjectType, ScenarioJSON, Text

MapId = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")]


class _Strict(BaseModel):
    # strict: integers are JSON integers, not true/false or "5"
    model_config = ConfigDict(extra="forbid", strict=True)


class PredictRequest(_Strict):
    scenario: ScenarioJSON = Field(description="agents with their history (and the lane map, unless map_id is given)")
    map_id: MapId | None = Field(
        None, description="use the map uploaded with PUT /v1/maps/{map_id}; scenario.lanes must then be empty"
    )
    targets: list[Annotated[Text, Field(min_length=1)]] | None = Field(
        None, description="track ids to predict (default: focal and scored tracks, else every observed track)"
    )
    current_step: Annotated[int, Field(ge=0)] | None = Field(
        None, description="prediction time as a step of the scenario (default: its last observed step)"
    )


class AgentPrediction(BaseModel):
    track_id: str
    probabilities: list[float] = Field(description="[K], sums to 1")
    trajectories: list[list[list[float]]] = Field(description="[K, f, 2] x, y in metres, world frame")


class ModelRef(BaseModel):
    name: str
    version: str
    protocol: str


class StageTimings(BaseModel):
    preprocess: float
    queue: float = Field(description="waiting for the model (and for other requests to share its call)")
    inference: float
    postprocess: float
    total: float


class PredictResponse(BaseModel):
    model: ModelRef
    scenario_id: str
    prediction_step: int = Field(description="the scenario step the predictions start after")
    future_times_s: list[float] = Field(description="[f] seconds after the prediction time")
    predictions: list[AgentPrediction]
    timings_ms: StageTimings
    graph_calls: int = Field(description="32-agent graph calls this request needed")
    shared_calls: int = Field(description="of those, calls shared with other requests (dynamic batching)")


class StreamRequest(_Strict):
    map_id: MapId | None = Field(None, description="a map uploaded with PUT /v1/maps/{map_id}")
    map: LaneMapJSON | None = Field(None, description="or the lane map itself, as a map upload's body")
    targets: Literal["all", "named"] = Field(
        "all", description="all: predict every agent of a frame (unless the frame names its targets); named: only those named"
    )
    ttl_s: float | None = Field(
        None, gt=0, description="the stream ends this long after its last frame (default and maximum: MACFORMER_STREAM_TTL_S)"
    )


class StreamCreated(BaseModel):
    stream_id: str
    expires_in_s: float


class StreamAgent(_Strict):
    """One tracked object of a frame, in the map's frame."""

    id: Annotated[Text, Field(min_length=1)]
    x: FiniteFloat
    y: FiniteFloat
    heading: FiniteFloat = Field(description="radians, counter-clockwise from +x")
    vx: FiniteFloat = Field(description="metres per second")
    vy: FiniteFloat
    object_type: ObjectType = "vehicle"


class FrameRequest(_Strict):
    timestamp_s: FiniteFloat = Field(description="seconds, increasing from frame to frame (about 0.1 apart)")
    agents: list[StreamAgent] = Field(description="the objects tracked in this frame; an agent left out has a missing step")
    targets: list[Annotated[Text, Field(min_length=1)]] | None = Field(
        None, description="agents to predict at this frame (default: the stream's targets policy)"
    )
    predict: bool = Field(True, description="false: only add the frame to the history (warm-up)")


class StreamInfo(BaseModel):
    stream_id: str
    agents: int = Field(description="agents in the history")
    history_steps: int = Field(description="grid steps the predictions use")
    frames: int = Field(description="frames received")
    last_timestamp_s: float | None
    expires_in_s: float


class MapRequest(LaneMapJSON):
    """A lane map to keep on the server (the map part of the scenario format)."""


class MapInfo(BaseModel):
    map_id: str
    lanes: int
    segments: int = Field(description="lane segments of at most 31 points the runtime cut the lanes into")
    bytes: int = Field(description="memory the cached map takes")


class MapList(BaseModel):
    maps: list[MapInfo]
    bytes: int
    max_bytes: int


class ErrorItem(BaseModel):
    loc: str = Field(description="the field, dotted (scenario.tracks.3.x.7), or empty")
    msg: str


class ErrorResponse(BaseModel):
    error: str
    detail: list[ErrorItem] = Field(default_factory=list)


# --- Open Inference Protocol v2 ----------------------------------------------------------

Datatype = Literal[
    "BOOL", "UINT8", "UINT16", "UINT32", "UINT64", "INT8", "INT16", "INT32", "INT64", "FP16", "FP32", "FP64", "BYTES"
]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class InferTensor(_Strict):
    name: Text
    shape: list[Annotated[int, Field(ge=0)]]
    datatype: Datatype
    data: list[float | int | bool] | None = Field(
        None, description="row-major, flattened; absent when parameters.binary_data_size says the bytes follow the JSON"
    )
    parameters: dict | None = None


class RequestedOutput(_Strict):
    name: Text
    parameters: dict | None = None


class InferRequest(_Strict):
    id: Text | None = None
    # Not in the OIP v2 request body, but the KServe SDK sends them; a model_name must be the route's model.
    model_name: Text | None = None
    model_version: Text | None = None
    inputs: list[InferTensor]
    outputs: list[RequestedOutput] | None = None
    parameters: dict | None = None


class InferOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    data: list[float | int | bool] | None = None  # absent for a binary output (parameters.binary_data_size)
    parameters: dict | None = None


class InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[InferOutput]
