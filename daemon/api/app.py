"""The FastAPI application: ``create_app(store, station, …)`` wires the objects the endpoints
need into ``app.state``, adds the middleware and includes the routers (``routes_*.py``, one per
area of the API, in the order their routes were always matched).

Endpoint functions that touch the database are plain ``def``: FastAPI runs them on its thread
pool, so the event loop never waits for a commit, and instrument I/O never happens here at all
(it belongs to the sequencer's instrument workers, decision 0001).  Hence the API's latency does
not depend on what a running sequence is doing.
"""

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from ..config import StationConfig
from ..metrics import InstrumentHealthCollector
from ..storage import Store
from . import (
    problems,
    routes_calibrations,
    routes_console,
    routes_events,
    routes_lamps,
    routes_protocols,
    routes_reports,
    routes_runs,
    routes_system,
    routes_tokens,
)
from .deps import API, INT64_MAX, package_version
from .devices import DeviceProvider, RunningStationDevices, StationDevices
from .events import EventHub
from .problems import Problem, problem_response
from .service import RunService, StorageRunService
from .settings import KIB, MIB, ApiSettings

log = logging.getLogger(__name__)
# the routers in matching order: a request goes to the first route whose path and method fit
ROUTERS = (
    routes_system.router,
    routes_protocols.router,
    routes_runs.router,
    routes_reports.router,
    routes_events.router,
    routes_lamps.router,
    routes_calibrations.router,
    routes_calibrations.files_router,
    routes_tokens.router,
    routes_console.router,
)


# ------------------------------------------------------------------------- middleware
class BodyLimit:
    """Refuses request bodies over the limit with 413 before they are buffered (uploads are
    the only large bodies; everything else is small JSON)."""

    def __init__(self, app: Any, settings: ApiSettings):
        self.app = app
        self.settings = settings

    def limit_for(self, path: str) -> int:
        if path.startswith(f"{API}/calibrations/") or path.startswith(f"{API}/runs/import"):
            return self.settings.max_calibration_bytes
        return self.settings.max_body_bytes

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit_for(scope["path"])
        length = dict(scope.get("headers") or []).get(b"content-length")
        too_big = Problem(
            413,
            "too-large",
            "Request body too large",
            f"the body exceeds {limit} bytes for {scope['path']}; "
            "send less (split the upload or downsample the array)",
            limit_bytes=limit,
        )
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                n = -1
            if n < 0:
                p = Problem(
                    400,
                    "bad-request",
                    "Bad Content-Length",
                    "Content-Length must be a non-negative integer",
                )
                return await problem_response(p)(scope, receive, send)
            if n > limit:
                return await problem_response(too_big)(scope, receive, send)
        seen = 0
        responded = False

        async def limited_receive() -> dict:  # type: ignore[type-arg]
            nonlocal seen, responded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # answer now and tell the app the client is gone; whatever it then
                    # tries to send is dropped by guarded_send
                    if not responded:
                        responded = True
                        await problem_response(too_big)(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: dict) -> None:  # type: ignore[type-arg]
            if not responded:
                await send(message)

        await self.app(scope, limited_receive, guarded_send)


# label values are bounded: an invented HTTP method is "other", a path no route matched is
# "unmatched", and a matched path is its route template (/runs/{run_id}, never the id)
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class _Metrics:
    """Request count and latency per route template (pure ASGI: BaseHTTPMiddleware would add
    a task and a memory stream to every request)."""

    def __init__(self, app: Any, requests_total: Counter, latency: Histogram):
        self.app, self.requests_total, self.latency = app, requests_total, latency

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = [500]

        async def send_status(message: dict) -> None:  # type: ignore[type-arg]
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            # the router writes the matched route into this same scope dict
            path = getattr(scope.get("route"), "path", None)
            if not isinstance(path, str):
                path = "unmatched"
            method = scope["method"] if scope["method"] in HTTP_METHODS else "other"
            self.requests_total.labels(method, path, str(status[0])).inc()
            self.latency.labels(path).observe(time.perf_counter() - t0)


class _RunsCollector(Collector):
    def __init__(self, store: Store):
        self.store = store

    def collect(self):  # type: ignore[no-untyped-def]
        g = GaugeMetricFamily("spherelab_runs", "Runs by state", labels=["state"])
        try:
            for state, n in self.store.count_runs_by_state().items():
                g.add_metric([state], n)
        except Exception:  # a scrape must not fail because the database is slow
            log.exception("metrics: counting runs failed")
        yield g


# ------------------------------------------------------------------------- factory
def create_app(
    store: Store,
    station: StationConfig | None = None,
    *,
    run_service: RunService | None = None,
    devices: DeviceProvider | None = None,
    settings: ApiSettings | None = None,
) -> FastAPI:
    settings = settings or ApiSettings.from_station(station)
    service = run_service or StorageRunService(store, station)
    devices = devices or StationDevices(station)
    hub = EventHub()
    registry = CollectorRegistry()
    requests_total = Counter(
        "spherelab_http_requests", "HTTP requests", ["method", "route", "status"], registry=registry
    )
    latency = Histogram(
        "spherelab_http_request_seconds",
        "HTTP request latency",
        ["route"],
        registry=registry,
        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1, 5),
    )
    registry.register(_RunsCollector(store))
    registry.register(InstrumentHealthCollector.for_devices(devices))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub.bind(asyncio.get_running_loop())
        store.add_listener(hub.notify)
        try:
            yield
        finally:
            hub.close()
            store.remove_listener(hub.notify)

    app = FastAPI(
        title="spherelab",
        version=package_version(),
        description=(
            "Instrument-control daemon for integrating-sphere photometry labs. Authorise with "
            "a bearer token from `spherelab token create --role viewer|operator|admin`: "
            "viewer reads, operator also submits and controls runs, admin also manages lamps "
            "and calibrations. Errors are RFC 9457 problem details."
        ),
        docs_url="/docs",
        redoc_url=None,
        openapi_url="/openapi.json",
        lifespan=lifespan,
    )
    app.state.store = store
    app.state.service = service
    app.state.settings = settings
    app.state.hub = hub
    app.state.station = station
    app.state.devices = devices
    app.state.registry = registry
    # what the API front (decision 0018) reports of the requests it answered goes here too
    app.state.http_metrics = (requests_total, latency)
    problems.install(app)

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Last-Event-ID"],
        )
    app.add_middleware(BodyLimit, settings=settings)

    app.add_middleware(_Metrics, requests_total=requests_total, latency=latency)

    for router in ROUTERS:
        app.include_router(router)
    return app


__all__ = [
    "API",
    "INT64_MAX",
    "KIB",
    "MIB",
    "ApiSettings",
    "DeviceProvider",
    "JSONResponse",
    "RunningStationDevices",
    "StationDevices",
    "create_app",
]
