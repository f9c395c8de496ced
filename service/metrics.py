"""Prometheus metrics of the service: one registry per process, or, with several workers
(``service/workers.py`` sets PROMETHEUS_MULTIPROC_DIR), their values summed over them."""

import os

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)

REQUESTS = Counter("interdiff_requests_total", "Requests by API, route and status",
                   ["api", "route", "status"])
LATENCY = Histogram("interdiff_request_seconds", "Request latency by API and route",
                    ["api", "route"], buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60))
FIRST_WINDOW = Histogram("interdiff_first_window_seconds", "Time to the first streamed window",
                         buckets=(0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 5))
QUEUE_WAIT = Histogram("interdiff_queue_wait_seconds", "Wait of a window before its first step",
                       buckets=(0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1, 5))
BATCH_ROWS = Histogram("interdiff_batch_rows", "Sample rows per batched network call",
                       buckets=(1, 2, 4, 8, 16, 32, 64, 128))
STEPS = Counter("interdiff_diffusion_steps_total", "Diffusion steps run (per window)")
STEP_SECONDS = Counter("interdiff_diffusion_step_seconds_total",
                       "Time in batched steps (the network and the hooks)")
GC_FROZEN = Gauge("interdiff_gc_frozen_objects", "Objects moved out of the garbage "
                  "collector's sight after the warm-up (gc.freeze)", multiprocess_mode="max")
IN_FLIGHT = Gauge("interdiff_requests_in_flight", "Prediction requests admitted",
                  multiprocess_mode="livesum")  # summed over live workers (service/workers.py)
CACHE = Counter("interdiff_cache_total", "Object geometry cache lookups", ["cache", "result"])
REDIS_ERRORS = Counter("interdiff_redis_errors_total", "Failed Redis calls")
RESAVED = Counter("interdiff_objects_resaved_total",
                  "Objects this process held that the store had lost and were saved again")


def exposition() -> tuple[bytes, str]:
    """The metrics page and its content type: this process's, or every worker's summed."""
    if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        return generate_latest(), CONTENT_TYPE_LATEST
    registry = CollectorRegistry()
    multiprocess.MultiProcessCollector(registry)
    return generate_latest(registry), CONTENT_TYPE_LATEST
