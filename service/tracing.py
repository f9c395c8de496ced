"""Optional OpenTelemetry tracing (``INTERDIFF_TRACING``: ``off`` by default, ``console``,
or ``otlp`` with ``INTERDIFF_OTLP_ENDPOINT``).

Spans: ``forecast`` per request (its object, horizon, samples, steps, correction and request
id); ``queue wait`` per window, from its arrival at the torch thread's queue until it starts;
``diffusion step`` per batched step, linked to every forecast it advanced (one step serves
several requests); inside a step, the forecast's timed sections (``model/timing.py``:
``denoiser``, ``hooks``, ``correction: gate``, ``correction: corrector``, ...). Off, nothing is
created and nothing is imported beyond the API.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext

from opentelemetry import context as otel_context
from opentelemetry import trace

from model import timing

TRACER = trace.get_tracer("interdiff")
enabled = False


def setup(mode: str, endpoint: str | None = None) -> None:
    """Install the exporter for ``mode`` and route the timed sections into spans."""
    global enabled, TRACER
    if mode == "off":
        return
    from opentelemetry.sdk.resources import Resource
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor, ConsoleSpanExporter

    if mode == "console":  # one JSON object per line, on stdout
        exporter = ConsoleSpanExporter(out=sys.stdout,
                                       formatter=lambda s: s.to_json(indent=None) + "\n")
    elif mode == "otlp":
        try:
            from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
        except ImportError:
            raise RuntimeError("INTERDIFF_TRACING=otlp needs opentelemetry-exporter-otlp-"
                               "proto-http (pip install it)") from None
        exporter = OTLPSpanExporter(endpoint=endpoint) if endpoint else OTLPSpanExporter()
    else:
        raise ValueError(f"INTERDIFF_TRACING: expected off, console or otlp, got {mode!r}")
    provider = TracerProvider(resource=Resource.create({"service.name": "interdiff"}))
    provider.add_span_processor(BatchSpanProcessor(exporter, schedule_delay_millis=200))
    trace.set_tracer_provider(provider)
    TRACER = trace.get_tracer("interdiff")
    timing.observe(lambda name: TRACER.start_as_current_span(name))
    enabled = True


def shutdown() -> None:
    provider = trace.get_tracer_provider()
    if enabled and hasattr(provider, "shutdown"):
        provider.shutdown()  # flushes what is batched


def start_forecast(attributes: dict) -> trace.Span | None:
    return TRACER.start_span("forecast", attributes=attributes) if enabled else None


def context_of(span: trace.Span | None) -> otel_context.Context | None:
    return trace.set_span_in_context(span) if span is not None else None


def queue_wait(parent: otel_context.Context | None, since_ns: int) -> None:
    if enabled and parent is not None:
        TRACER.start_span("queue wait", context=parent, start_time=since_ns).end()


def step_span(parents: Sequence[otel_context.Context | None], rows: int
              ) -> AbstractContextManager:
    """The ``diffusion step`` span (current while the step runs), linked to its forecasts;
    nothing when tracing is off."""
    if not enabled:
        return nullcontext()
    links = [trace.Link(trace.get_current_span(c).get_span_context())
             for c in parents if c is not None]
    # A root span of its own: its forecasts are links, not parents (it serves several).
    return TRACER.start_as_current_span("diffusion step", context=otel_context.Context(),
                                        links=links, attributes={"jobs": len(parents),
                                                                 "rows": rows})
