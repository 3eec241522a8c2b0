"""A Python client of the service's streams: the standard library only (no torch, no server packages).

    from macformer.client import StreamClient

    client = StreamClient("http://127.0.0.1:8000", token=None)
    stream = client.open(lane_map={"lanes": [...]})            # or map_id="a-map-uploaded-before"
    answer = client.frame(stream, 0.0, [{"id": "car-1", "x": 0.0, "y": 0.0, "heading": 0.0, "vx": 10.0, "vy": 0.0}])
    client.close(stream)

Each method is one route of docs/server.md ("Streams"); `connect` opens the stream's WebSocket
(/v1/streams/{id}/ws), whose `frame` is the same call, and needs the `websockets` package.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request


class StreamError(RuntimeError):
    """The service refused a call: its HTTP status, message and field-level detail."""

    def __init__(self, status: int, message: str, detail: list | None = None):
        super().__init__(f"{status}: {message}")
        self.status, self.message, self.detail = status, message, detail or []


class StreamClient:
    def __init__(self, url: str, token: str | None = None, timeout_s: float = 60.0):
        self.url, self.token, self.timeout_s = url.rstrip("/"), token, timeout_s

    def open(self, map_id: str | None = None, lane_map: dict | None = None, targets: str = "all", ttl_s=None) -> str:
        """Open a stream on an uploaded map (`map_id`) or on a lane map given here; returns its id."""
        body = {"targets": targets, **({"map_id": map_id} if map_id else {}), **({"map": lane_map} if lane_map else {})}
        return self._call("POST", "/v1/streams", {**body, **({"ttl_s": ttl_s} if ttl_s else {})})["stream_id"]

    def frame(self, stream_id: str, timestamp_s: float, agents: list[dict], targets=None, predict: bool = True) -> dict:
        """Send one frame of tracked agents; returns the prediction at it (empty `predictions` when predict=False)."""
        body = {"timestamp_s": timestamp_s, "agents": agents, "predict": predict}
        return self._call("POST", f"/v1/streams/{stream_id}/frames", {**body, **({"targets": targets} if targets else {})})

    def info(self, stream_id: str) -> dict:
        return self._call("GET", f"/v1/streams/{stream_id}")

    def close(self, stream_id: str) -> None:
        self._call("DELETE", f"/v1/streams/{stream_id}")

    def connect(self, stream_id: str) -> StreamSocket:
        """The stream's WebSocket (/v1/streams/{id}/ws), which answers each frame in order; needs `websockets`."""
        from websockets.sync.client import connect

        address = self.url.replace("http", "ws", 1) + f"/v1/streams/{stream_id}/ws"
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        return StreamSocket(connect(address, additional_headers=headers, open_timeout=self.timeout_s), self.timeout_s)

    def _call(self, method: str, path: str, body: dict | None = None) -> dict:
        request = urllib.request.Request(self.url + path, method=method, data=None if body is None else json.dumps(body).encode())
        request.add_header("Content-Type", "application/json")
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                text = response.read()
        except urllib.error.HTTPError as error:
            try:
                document = json.loads(error.read())
            except ValueError:
                document = {"error": error.reason}
            raise StreamError(error.code, document.get("error", ""), document.get("detail")) from None
        return json.loads(text) if text else {}


class StreamSocket:
    """A stream's WebSocket: `frame` sends one frame and returns its reply (an error reply raises StreamError)."""

    def __init__(self, socket, timeout_s: float):
        self.socket, self.timeout_s = socket, timeout_s

    def frame(self, timestamp_s: float, agents: list[dict], targets=None, predict: bool = True) -> dict:
        body = {"timestamp_s": timestamp_s, "agents": agents, "predict": predict}
        self.socket.send(json.dumps({**body, **({"targets": targets} if targets else {})}))
        reply = json.loads(self.socket.recv(timeout=self.timeout_s))
        if "status" in reply:
            raise StreamError(reply["status"], reply["error"], reply.get("detail"))
        return reply

    def close(self) -> None:
        self.socket.close()

    def __enter__(self) -> StreamSocket:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
