"""The daemon's public HTTP front, in a process of its own (decision 0018).

A sequencer thread that wakes for a sample slot waits for the interpreter whenever the API
holds it, and at 200 GET /runs/{id} per second the API held it a third of the time (decision
0015).  So ``spherelab serve`` keeps the sequencer, the instruments and the full application
in its process, served on an internal Unix socket, and this process binds nothing: it is
handed the public listening socket(s) the daemon bound and a control socket.  Here

- ``GET /api/v1/runs`` and ``GET /api/v1/runs/{id}`` are answered from the database by the
  daemon's own application (``create_app``: the same routes, auth, models and problem
  details), with a run service whose live progress is what the daemon's sequencer publishes
  over the control socket whenever its running step changes, and whose clock is the
  station's, so a polled run reads exactly as the daemon would answer;
- every other request (submissions, control, the event stream, uploads, devices, health,
  metrics, docs) is forwarded to the daemon's socket unchanged — method, path, query, headers
  and body — and its answer streamed back as it comes (an event stream included).

The daemon sends the configuration first (never on the command line: the database URL may
carry a password), then ``serve`` once its own socket listens; this process answers
``ready`` once it serves.  Requests it answered go back to the daemon once a second as
metrics observations (``/metrics`` is the daemon's).  It stops on SIGTERM (from the daemon,
which stops it first thing when it stops) like uvicorn does, and at once when the control
socket closes or the daemon dies (``PR_SET_PDEATHSIG``), so a killed daemon never leaves the
port held.

:class:`Front` is the daemon's side: it starts, feeds and supervises this process.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import httpx

log = logging.getLogger("spherelab.front")

API = "/api/v1"
# the requests answered here: GET of the run list and of one run (any single path segment:
# an id the route refuses gets the route's own 422, as from the daemon)
_HOT_PATH = re.compile(r"^/api/v1/runs(?:/[^/]+)?$")
# hop-by-hop headers (RFC 9110 7.6.1) are the connection's, not the message's; ``expect`` was
# answered by this process's server already
_HOP = frozenset({b"connection", b"keep-alive", b"proxy-authenticate", b"proxy-authorization",
                  b"te", b"trailer", b"transfer-encoding", b"upgrade", b"expect"})
# this process's uvicorn sets these on every response, as the daemon's did
_OWN_RESPONSE_HEADERS = frozenset({b"date", b"server"})
METRICS_EVERY_S = 1.0
KEEPALIVE_S = 2.0
# what the daemon's server keeps an idle connection from the front open for (> KEEPALIVE_S)
UPSTREAM_KEEPALIVE_S = 30
PR_SET_PDEATHSIG = 1


def is_hot(scope: dict[str, Any]) -> bool:
    """Answered here, from the database: GET /runs and GET /runs/{id}."""
    return scope["method"] == "GET" and _HOT_PATH.match(scope["path"]) is not None


# ------------------------------------------------------------------ live progress
def live_summary(entry: tuple[Any, ...]) -> list[Any]:
    """What the front needs of the sequencer's live entry (calls, their estimates, running
    index, lab time it started) to compute ``progress.progress`` at any later instant: steps,
    index, the running step's id and estimate, the sum of the estimates after it, the start."""
    calls, estimates, index, started = entry
    total = len(calls)
    index = max(0, min(int(index), total))
    here = float(estimates[index]) if index < total else 0.0
    return [total, index, calls[index].id if index < total else None, here,
            sum(estimates[index + 1:]), float(started)]


class LiveProgress:
    """The run executor of the front's run service: the progress the daemon's sequencer
    publishes (``progress.progress`` of the running step, the same arithmetic at the same
    lab time), and nothing else — runs are executed in the daemon."""

    def __init__(self, clock: Any) -> None:
        self.clock = clock
        self.runs: dict[str, list[Any]] = {}

    # the rest of RunExecutor: nothing of it is asked for on the paths the front serves
    def attach(self, store: Any) -> None:
        pass

    def submitted(self, run_id: str) -> None:
        pass

    def control(self, run_id: str, action: str, run: dict[str, Any]) -> None:
        pass

    def shutdown(self, timeout_s: float) -> None:
        pass

    def alive(self) -> bool:
        return True

    def progress(self, run_id: str) -> dict[str, Any] | None:
        got = self.runs.get(run_id)
        if got is None:
            return None
        total, index, step, estimate, rest, started = got
        elapsed = self.clock.now() - started
        here = max(0.0, estimate - max(0.0, elapsed)) if index < total else 0.0
        return {"steps_total": total, "step_index": index, "step": step,
                "estimated_remaining_lab_s": float(here + rest)}


# ------------------------------------------------------------------ the front's ASGI app
class FrontApp:
    """Hot reads to ``local`` (the daemon's application on this process's store), the rest
    to the daemon's socket; ``observed`` collects (method, route, status, seconds) of the
    hot reads for the daemon's metrics."""

    def __init__(self, local: Any, upstream_uds: str) -> None:
        self.local = local
        self.client = httpx.AsyncClient(
            transport=httpx.AsyncHTTPTransport(uds=upstream_uds),
            timeout=httpx.Timeout(None, connect=10.0),  # event streams idle for long
            # an idle connection is dropped here well before the daemon's server would close
            # it (uvicorn's keep-alive timeout, 5 s by default): a request never meets a
            # connection the daemon is closing
            limits=httpx.Limits(max_connections=None, max_keepalive_connections=32,
                                keepalive_expiry=KEEPALIVE_S),
        )
        self.observed: list[list[Any]] = []

    async def __call__(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        if scope["type"] == "lifespan":
            await self._lifespan(receive, send)
        elif scope["type"] == "http":
            if is_hot(scope):
                await self._local(scope, receive, send)
            else:
                await self.forward(scope, receive, send)
        elif scope["type"] == "websocket":  # the API has none
            await send({"type": "websocket.close", "code": 1000})

    async def warm(self, upstream_uds: str) -> None:
        """The first request of a fresh process pays for lazy imports, the first database
        connection and the first connection to the daemon (seconds on a loaded PC): pay them
        before saying ready.  A token check (refused) on the local path, and a connection to
        the daemon's socket that sends no request (nothing reaches its metrics)."""
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
                 "method": "GET", "scheme": "http", "path": f"{API}/runs/warm-up",
                 "raw_path": f"{API}/runs/warm-up".encode(), "query_string": b"",
                 "root_path": "", "headers": [(b"authorization", b"Bearer warm-up")],
                 "client": None, "server": None}
        messages = [{"type": "http.request", "body": b"", "more_body": False}]

        async def receive() -> dict[str, Any]:
            if messages:
                return messages.pop()
            return {"type": "http.disconnect"}

        async def send(message: dict[str, Any]) -> None:
            pass

        await self.local(scope, receive, send)
        with contextlib.suppress(OSError):
            _, writer = await asyncio.open_unix_connection(upstream_uds)
            writer.close()
        import h11  # noqa: F401  the forwarding's parser

    async def _lifespan(self, receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await self.client.aclose()
                await send({"type": "lifespan.shutdown.complete"})
                return

    async def _local(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        t0 = time.perf_counter()
        status = [500]

        async def send_status(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.local(scope, receive, send_status)
        finally:
            # as the daemon's metrics middleware labels it: the matched route's template
            path = getattr(scope.get("route"), "path", None)
            self.observed.append([scope["method"], path if isinstance(path, str)
                                  else "unmatched", str(status[0]), time.perf_counter() - t0])

    async def forward(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:  # type: ignore[type-arg]
        raw_path = scope.get("raw_path") or scope["path"].encode()
        if scope.get("query_string"):
            raw_path += b"?" + scope["query_string"]
        headers = [(k, v) for k, v in scope["headers"] if k not in _HOP]
        has_body = any(k in (b"content-length", b"transfer-encoding") for k, _ in scope["headers"])
        gone = asyncio.Event()

        async def body() -> Any:
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    gone.set()
                    return
                if message.get("body"):
                    yield message["body"]
                if not message.get("more_body", False):
                    return

        request = self.client.build_request(
            scope["method"], httpx.URL("http://spherelab", raw_path=raw_path), headers=headers,
            content=body() if has_body else None)
        started = False
        try:
            try:
                response = await self.client.send(request, stream=True)
            except (httpx.ReadError, httpx.RemoteProtocolError):
                if has_body or scope["method"] not in ("GET", "HEAD"):
                    raise
                # a read on a connection that broke before any answer: once more, on a new
                # one (a safe method only: a control request is never sent twice)
                response = await self.client.send(request, stream=True)
        except httpx.HTTPError as exc:
            if not gone.is_set():
                await self._unavailable(scope, receive, send, exc)
            return
        try:
            await send({
                "type": "http.response.start",
                "status": response.status_code,
                "headers": [(k, v) for k, v in response.headers.raw
                            if k.lower() not in _HOP and k.lower() not in _OWN_RESPONSE_HEADERS],
            })
            started = True
            relay = asyncio.ensure_future(self._relay(response, send))
            # the client going away ends the upstream request too (an event stream)
            watch = asyncio.ensure_future(self._disconnected(receive, gone))
            done, _ = await asyncio.wait({relay, watch}, return_when=asyncio.FIRST_COMPLETED)
            if relay not in done:
                relay.cancel()
            watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await relay
            if not relay.cancelled() and relay.exception() is not None:
                raise relay.exception()  # type: ignore[misc]
        except httpx.HTTPError as exc:  # the daemon went away mid-answer: end this one
            log.warning("front: the daemon's answer to %s %s broke off: %s", scope["method"],
                        scope["path"], exc)
            if not started:
                await self._unavailable(scope, receive, send, exc)
        finally:
            await response.aclose()

    @staticmethod
    async def _relay(response: Any, send: Callable) -> None:  # type: ignore[type-arg]
        async for chunk in response.aiter_raw():
            await send({"type": "http.response.body", "body": chunk, "more_body": True})
        await send({"type": "http.response.body", "body": b"", "more_body": False})

    @staticmethod
    async def _disconnected(receive: Callable, gone: asyncio.Event) -> None:  # type: ignore[type-arg]
        if gone.is_set():
            return
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return

    @staticmethod
    async def _unavailable(scope: dict[str, Any], receive: Callable, send: Callable,  # type: ignore[type-arg]
                           exc: Exception) -> None:
        from .api.problems import Problem, problem_response

        p = Problem(503, "unavailable", "Daemon unavailable",
                    f"the daemon did not answer ({type(exc).__name__}); it may be stopping or "
                    "restarting — retry in a moment", headers={"Retry-After": "5"})
        await problem_response(p)(scope, receive, send)


def build_front_app(config: dict[str, Any], progress: LiveProgress) -> FrontApp:
    """The front's application from the daemon's configuration message."""
    from spherelab.protocols.catalogue import Catalogue
    from spherelab.protocols.loader import load_definitions

    from .api import ApiSettings, StorageRunService, create_app
    from .storage import Store, make_engine
    from .storage.files import FileStore

    # the daemon opened (and migrated) the database already: only connect
    store = Store(make_engine(config["db_url"]), FileStore(config["files_dir"]),
                  station=config["station_id"])
    service = StorageRunService(store, None, executor=progress,
                                protocols=Catalogue(load_definitions()))
    local = create_app(store, None, run_service=service,
                       settings=ApiSettings(**config["settings"]))
    return FrontApp(local, config["upstream"])


# ------------------------------------------------------------------ the front's process
def _die_with_parent(parent: int) -> None:
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # it died before the line above
        os._exit(1)


def front_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spherelab.daemon.front")
    ap.add_argument("--listen-fd", type=int, action="append", required=True)
    ap.add_argument("--control-fd", type=int, required=True)
    ap.add_argument("--parent", type=int, required=True)
    args = ap.parse_args(argv)
    _die_with_parent(args.parent)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .redact import install_log_redaction

    install_log_redaction()
    control = socket.socket(fileno=args.control_fd)
    listeners = [socket.socket(fileno=fd) for fd in args.listen_fd]
    return asyncio.run(_serve(control, listeners))


def _apply(progress: LiveProgress | None, message: dict[str, Any]) -> None:
    if progress is None:
        return
    for run_id, summary in (message.get("progress") or {}).items():
        if summary is None:
            progress.runs.pop(run_id, None)
        else:
            progress.runs[run_id] = summary


async def _serve(control: socket.socket, listeners: list[socket.socket]) -> int:
    import uvicorn

    from spherelab.drivers.clock import StationClock

    from .redact import install_log_redaction

    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per forwarded request
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        install_log_redaction(logging.getLogger(name))
    control.setblocking(False)
    reader, writer = await asyncio.open_connection(sock=control, limit=2**24)
    first = json.loads(await reader.readline() or b"null")
    if not isinstance(first, dict) or "config" not in first:
        log.error("front: the daemon sent no configuration; exiting")
        return 1
    config = first["config"]
    progress = LiveProgress(None)
    app = build_front_app(config, progress)
    # the live progress published before ``serve`` (a restarted front gets the current)
    while True:
        line = await reader.readline()
        if not line:
            return 0  # the daemon is gone before we served
        message = json.loads(line)
        _apply(progress, message)
        if message.get("serve"):
            progress.clock = StationClock(*message["clock"])
            break

    class FrontServer(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets=sockets)
            if not self.should_exit:
                await app.warm(config["upstream"])
                writer.write(b'{"ready": true}\n')

    server = FrontServer(uvicorn.Config(
        app, host=config["host"], port=config["port"], log_level="info", lifespan="on",
        timeout_graceful_shutdown=10, access_log=False, proxy_headers=False,
    ))

    async def from_daemon() -> None:
        while True:
            line = await reader.readline()
            if not line:  # the daemon closed it: it is stopping, or gone
                server.should_exit = True
                server.force_exit = True
                return
            _apply(progress, json.loads(line))

    async def metrics() -> None:
        while True:
            await asyncio.sleep(METRICS_EVERY_S)
            _send_observed(app, writer)

    tasks = [asyncio.ensure_future(from_daemon()), asyncio.ensure_future(metrics())]
    try:
        await server.serve(sockets=listeners)
    finally:
        for t in tasks:
            t.cancel()
        with contextlib.suppress(Exception):
            _send_observed(app, writer)
            await writer.drain()
            writer.close()
    return 0 if server.started else 1


def _send_observed(app: FrontApp, writer: asyncio.StreamWriter) -> None:
    if app.observed:
        batch, app.observed = app.observed, []
        writer.write(json.dumps({"observed": batch}).encode() + b"\n")


# ------------------------------------------------------------------ the daemon's side
def bind_public(host: str, port: int) -> list[socket.socket]:
    """The API's listening sockets, bound as uvicorn binds them (every address ``host``
    resolves to, SO_REUSEADDR) but not yet listening: the front listens once it serves."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    out: list[socket.socket] = []
    seen: set[tuple[Any, ...]] = set()
    try:
        for family, type_, proto, _, addr in infos:
            if (family, addr) in seen or family not in (socket.AF_INET, socket.AF_INET6):
                continue
            seen.add((family, addr))
            # the protocol says TCP: asyncio sets TCP_NODELAY only on such sockets
            s = socket.socket(family, type_, proto or socket.IPPROTO_TCP)
            out.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            s.bind(addr)
    except OSError:
        for s in out:
            s.close()
        raise
    return out


class Front:
    """The front process on the public ``listeners``, from the daemon's side: it is told the
    configuration, then to serve, and the sequencer's live progress (:meth:`publish`, the
    sequencer's ``on_progress``); its metrics observations come back (``observe``); it is
    started again if it dies while the daemon runs, and ``on_failed`` is called (once) when
    it keeps dying before it serves.

    :meth:`fork` makes the first one a fork of the daemon, once the daemon has imported the
    application and before it starts any thread: it then loads nothing (a fresh interpreter
    pays seconds of imports on a busy PC).  A restart is a fresh interpreter
    (``python -m spherelab.daemon.front``): the daemon has threads by then."""

    RESTARTS = 3  # deaths in a row before it serves, then it is given up

    def __init__(self, listeners: list[socket.socket], *,
                 observe: Callable[[list[list[Any]]], None] | None = None,
                 on_failed: Callable[[str], None] | None = None) -> None:
        self.listeners = listeners
        self.config: dict[str, Any] = {}
        self.observe = observe
        self.on_failed = on_failed
        self.ready = threading.Event()
        self.failed: str | None = None
        self.stopping = False
        self.pid: int | None = None
        self._exited = threading.Event()
        self._forked: socket.socket | None = None  # our end of the forked front's control
        self._control: socket.socket | None = None
        self._serving: dict[str, Any] | None = None  # told to serve (a restart is at once)
        self._published: dict[str, list[Any]] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # --- lifecycle
    def fork(self) -> None:
        """Fork the front now (call it before the daemon starts a thread); it waits for its
        configuration (:meth:`start`)."""
        mine, theirs = socket.socketpair()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # the front
            code = 1
            try:
                mine.close()
                for sig in (signal.SIGTERM, signal.SIGINT):  # the daemon's handlers: not ours
                    signal.signal(sig, signal.SIG_DFL)
                _die_with_parent(parent)
                code = asyncio.run(_serve(theirs, self.listeners))
            except BaseException:
                log.exception("the API front failed")
            finally:
                for stream in (sys.stdout, sys.stderr):
                    with contextlib.suppress(Exception):
                        stream.flush()
                os._exit(code)
        theirs.close()
        self.pid, self._forked = pid, mine

    def start(self, config: dict[str, Any]) -> None:
        """Configure the forked front (or start one) and supervise it from now on."""
        self.config = config
        # one long-lived thread starts every later front: the kernel's parent-death signal
        # follows the thread that forked the child
        self._thread = threading.Thread(target=self._supervise, name="front", daemon=True)
        self._thread.start()

    def serve(self, clock: list[float]) -> None:
        """The daemon's socket listens: the front may serve.  ``clock``: the station clock's
        ``[time_scale, epoch_unix]`` (the lab time live progress is reckoned in)."""
        with self._lock:
            self._serving = {"serve": True, "clock": list(clock)}
            self._send_locked(self._serving)

    def wait_ready(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not self.ready.wait(0.1):
            if self.failed or self.stopping or time.monotonic() > end:
                return False
        return True

    def alive(self) -> bool:
        return self.pid is not None and not self._exited.is_set()

    def stop(self) -> None:
        """Stop the front (it stops accepting, finishes what it answers) and the port with it.
        Returns at once (signal handlers)."""
        self.stopping = True
        self._signal(signal.SIGTERM)
        for s in self.listeners:  # our copy: nothing queues on the port any more
            s.close()

    def join(self, timeout_s: float = 15.0) -> None:
        self.stop()
        if self._thread is None:  # forked, never started: nobody else reaps it
            if self._forked is not None:
                self._forked.close()
            if self.pid is not None and not self._exited.is_set():
                self._reap()
            return
        if not self._exited.wait(timeout_s):
            log.warning("the API front did not stop within %g s; killing it", timeout_s)
            self._signal(signal.SIGKILL)
        self._thread.join(5)
        with self._lock:
            if self._control is not None:
                self._control.close()
                self._control = None

    def _signal(self, sig: int) -> None:
        if self.pid is not None and not self._exited.is_set():
            with contextlib.suppress(OSError):
                os.kill(self.pid, sig)

    def _reap(self) -> int:
        assert self.pid is not None
        try:
            _, status = os.waitpid(self.pid, 0)
        except ChildProcessError:
            status = 0
        self._exited.set()
        return os.waitstatus_to_exitcode(status)

    # --- live progress
    def publish(self, run_id: str, entry: tuple[Any, ...] | None) -> None:
        """The sequencer's live progress of ``run_id`` changed (None: it ended)."""
        summary = None if entry is None else live_summary(entry)
        with self._lock:
            if summary is None:
                self._published.pop(run_id, None)
            else:
                self._published[run_id] = summary
            self._send_locked({"progress": {run_id: summary}})

    def _send_locked(self, message: dict[str, Any]) -> None:
        if self._control is None:
            return
        try:
            self._control.sendall(json.dumps(message).encode() + b"\n")
        except OSError:  # the front just died: the next one gets the current state
            pass

    # --- the supervising thread
    def _spawn(self) -> socket.socket:
        if self._forked is not None:
            mine, self._forked = self._forked, None
        else:
            mine, theirs = socket.socketpair()
            fds = [s.fileno() for s in self.listeners]
            cmd = [sys.executable, "-m", "spherelab.daemon.front", "--control-fd",
                   str(theirs.fileno()), "--parent", str(os.getpid())]
            for fd in fds:
                cmd += ["--listen-fd", str(fd)]
            try:
                proc = subprocess.Popen(cmd, pass_fds=(theirs.fileno(), *fds),
                                        stdin=subprocess.DEVNULL)
            except OSError:
                mine.close()
                raise
            finally:
                theirs.close()
            self.pid = proc.pid
            self._exited.clear()
        with self._lock:
            self._control = mine
            self._send_locked({"config": self.config})
            if self._published:
                self._send_locked({"progress": dict(self._published)})
            if self._serving:
                self._send_locked(self._serving)
        return mine

    def _supervise(self) -> None:
        deaths = 0
        while True:
            try:
                control = self._spawn()
            except OSError as exc:
                self._fail(f"cannot start the API front: {exc}")
                return
            served = self._read(control)
            rc = self._reap()
            with self._lock:
                self._control = None
            control.close()
            if self.stopping:
                return
            deaths = 0 if served else deaths + 1
            log.error("the API front exited (status %s); starting it again", rc)
            if deaths >= self.RESTARTS:
                self._fail(f"the API front exited {deaths} times before it served "
                           f"(status {rc}); see the log above")
                return
            time.sleep(1.0)
            if self.stopping:
                return

    def _read(self, control: socket.socket) -> bool:
        served = False
        with control.makefile("rb") as lines:
            for line in lines:
                try:
                    message = json.loads(line)
                except ValueError:
                    continue
                if message.get("ready"):
                    served = True
                    self.ready.set()
                elif "observed" in message and self.observe is not None:
                    try:
                        self.observe(message["observed"])
                    except Exception:
                        log.exception("front: applying its metrics failed")
        return served

    def _fail(self, why: str) -> None:
        self.failed = why
        log.error("%s", why)
        if self.on_failed is not None:
            self.on_failed(why)


if __name__ == "__main__":
    sys.exit(front_main())
