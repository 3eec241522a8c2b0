"""Prometheus metrics of one app (its own registry, so several apps in one process stay apart)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "macformer_http_requests", "HTTP requests by route and status", ["route", "method", "status"], registry=self.registry
        )
        self.stage_seconds = Histogram(
            "macformer_stage_seconds", "Prediction latency per stage", ["stage"], buckets=STAGE_BUCKETS_S, registry=self.registry
        )
        self.queue_depth = Gauge("macformer_queue_depth", "32-agent batches waiting for the model", registry=self.registry)
        self.graph_calls = Counter("macformer_graph_calls", "Graph calls run", registry=self.registry)
        self.batch_fill = Histogram(
            "macformer_batch_fill_ratio",
            "Share of the 32 agent slots filled per graph call",
            buckets=(1 / 32, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0),
            registry=self.registry,
        )
        self.batch_requests = Histogram(
            "macformer_batch_requests",
            "Requests sharing one graph call",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32),
            registry=self.registry,
        )
        self.rejected = Counter(
            "macformer_rejected", "Requests refused or dropped by the batcher", ["reason"], registry=self.registry
        )
        self.maps_cached = Gauge("macformer_maps_cached", "Maps in the map cache", registry=self.registry)
        self.map_cache_bytes = Gauge("macformer_map_cache_bytes", "Memory held by the map cache", registry=self.registry)
        self.streams = Gauge("macformer_streams", "Open streams", registry=self.registry)
        self.frames = Counter(
            "macformer_stream_frames", "Stream frames received, by outcome", ["outcome"], registry=self.registry
        )
