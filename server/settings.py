"""Service settings: defaults, then MACFORMER_* environment variables, then `macformer serve` flags."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MACFORMER_", extra="ignore")

    model: str | None = Field(None, description="ONNX model file (default: the bundled trained model)")
    provider: str = Field("cpu", description="onnxruntime execution provider: cpu, cuda or tensorrt")
    threads: int | None = Field(None, ge=1, description="onnxruntime intra-op threads (default: all cores)")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)

    # Dynamic batching: concurrent requests that fit together share one 32-agent graph call. Off by
    # default: the graph computes only occupied slots, so sharing a call saves no work, and on CPU it
    # cost a third of the throughput (docs/server.md).
    batching: bool = False
    max_batch_wait_ms: float = Field(5.0, ge=0, description="how long a graph call waits for more requests to join")
    max_queue: int = Field(64, ge=1, description="requests waiting for the model; more are refused with 503")
    request_timeout_s: float = Field(30.0, gt=0, description="a request still unanswered after this gets 504")
    shutdown_timeout_s: float = Field(
        10.0,
        ge=0,
        description="on SIGTERM, how long queued requests may still run; past it they get 503 with Retry-After "
        "(the graph call in flight always finishes)",
    )

    # Connections (uvicorn): a bound on open connections and a timeout on bodies that stop arriving.
    max_connections: int = Field(256, ge=1, description="open connections at once; more get 503 (uvicorn limit_concurrency)")
    keep_alive_timeout_s: float = Field(5.0, gt=0, description="idle keep-alive connections are closed after this")
    body_timeout_s: float = Field(
        10.0, gt=0, description="a request body that sends nothing for this long gets 408 and its connection is closed"
    )

    # Input limits (checked before any work is done).
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_agents: int = Field(512, ge=1, description="tracks per scenario")
    max_targets: int = Field(
        256,
        ge=1,
        description="agents predicted per request, named in targets or by default "
        "(each is one pass through the graph: this bounds a request's cost)",
    )
    max_lanes: int = Field(8192, ge=1, description="lanes per scenario or uploaded map")
    max_lane_points: int = Field(2000, ge=2, description="points per lane centerline or boundary")
    max_lane_km: float = Field(
        500.0,
        gt=0,
        description="total centerline length of a scenario's or uploaded map's lanes "
        "(lanes are resampled every metre: this bounds the work and memory a map costs)",
    )
    max_timesteps: int = Field(400, ge=1, description="length of a scenario's step grid (history + future)")

    # Streams (`POST /v1/streams`): the server keeps each stream's history, in memory only.
    max_streams: int = Field(64, ge=1, description="open streams at once; one more gets 503")
    stream_ttl_s: float = Field(60.0, gt=0, description="a stream ends this long after its last frame")

    # Map cache for `PUT /v1/maps/{map_id}`: least recently used maps are evicted beyond these.
    max_maps: int = Field(64, ge=1)
    max_map_cache_bytes: int = Field(512 * 1024 * 1024, ge=1)

    viewer_scenario: str | None = Field(
        None, description="an AV2 scenario folder or JSON file that /viewer opens (macformer view SCENARIO)"
    )

    token: str | None = Field(None, description="if set, every route but health needs 'Authorization: Bearer <token>'")
    public_docs: bool = Field(
        False, description="with a token, leave /openapi.json and /docs open (the API's description, no model or data)"
    )
    cors_origins: list[str] = Field(default_factory=list, description="origins allowed by CORS (none: CORS off)")

    @field_validator("token")
    @classmethod
    def _token_not_empty(cls, token: str | None) -> str | None:
        if token is not None and not token.strip():
            raise ValueError("MACFORMER_TOKEN is set but empty: give it a token, or unset it to serve without auth")
        return token
