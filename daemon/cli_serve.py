"""Verbs ``serve``, ``token`` and ``check-config`` of the ``spherelab`` command.

``serve`` runs the daemon on uvicorn.  Under systemd (``Type=notify``) it sends ``READY=1``
once the socket listens and ``WATCHDOG=1`` from a task on the application's event loop, and only
while the run service (the sequencer) says it is alive, so a wedged loop or a dead sequencer
stops the pings and systemd restarts the service.

SIGTERM or SIGINT: stop taking work (new submissions get 503), end the event streams, and wake
the sequencer at once: the run's waits and ramps end, every lit lamp ramps down at its station
file rate, the run is left ``interrupted`` with the reason.  Only when the lamps are dark (and
any supply still on has been ramped down too) are the drivers and their worker threads closed;
then exit 0.  Further signals during the ramp-down are logged and ignored — a lamp is never
left lit because someone pressed Ctrl-C twice.  While lamps ramp (at stop, and at start-up
reconciliation before ``READY=1``) the daemon sends ``EXTEND_TIMEOUT_USEC`` so systemd's
TimeoutStopSec / TimeoutStartSec does not run out under a slow ramp.

``serve`` hands the sequencer (``Sequencer`` on the connected station) and the catalogue of
the definitions it runs to the run service.

The public port is served by the API front, a process of its own (daemon/front.py, decision
0018): ``serve`` binds the port, forks the front before any thread runs, and serves the
application on a Unix socket in a private temporary directory; the front answers GET /runs
and GET /runs/{id} from the database (with the sequencer's live progress, pushed to it) and
forwards the rest there.  The sequencer's sampling thus never waits for the API's
interpreter.  ``READY=1`` waits for the front; a stop signal stops it first thing (the port
closes as it always did); the front dies with the daemon and is started again if it dies alone.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import errno
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470
# how long the API front (its own process, decision 0018) may take to serve
FRONT_START_S = 120.0
# a port the daemon just lost to a kill -9 is held by its front for a moment more
BIND_RETRY_S = 3.0
log = logging.getLogger("spherelab.serve")


# ----------------------------------------------------------------------------- sd_notify
class SdNotify:
    """The sd_notify(3) datagram protocol, without libsystemd."""

    def __init__(self, env: dict[str, str] | None = None):
        env = dict(os.environ if env is None else env)
        self.address = env.get("NOTIFY_SOCKET") or None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        self.watchdog_s: float | None = None
        if usec and (not pid or pid == str(os.getpid())):
            with contextlib.suppress(ValueError):
                self.watchdog_s = int(usec) / 1e6

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, message: str) -> bool:
        if not self.address:
            return False
        addr = self.address
        if addr.startswith("@"):  # abstract namespace
            addr = "\0" + addr[1:]
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(addr)
                s.sendall(message.encode())
            return True
        except OSError as exc:
            log.warning("sd_notify %r failed: %s", message, exc)
            return False


class StopSignals:
    """SIGTERM/SIGINT for the whole life of ``serve`` — before uvicorn runs (reconciliation may
    be ramping a lamp), while it runs (uvicorn's handler calls :meth:`request`) and after it
    (the ramp-down).  The first signal asks the sequencer to stop; the ones after it are only
    logged: the ramp-down is never cut short and Python's KeyboardInterrupt never fires."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, notify: SdNotify) -> None:
        self.notify = notify
        self.received: list[str] = []
        self.executor: Any = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    @property
    def requested(self) -> bool:
        return bool(self.received)

    def reason(self) -> str:
        return f"the daemon shut down ({self.received[0]})" if self.received else \
            "the daemon shut down"

    def _handle(self, sig: int, frame: Any) -> None:
        self.request(sig)

    def request(self, sig: int) -> None:
        name = signal.Signals(sig).name
        self.received.append(name)
        if len(self.received) == 1:
            log.info("%s: stopping — no new work; lamps ramp down before the drivers close",
                     name)
            self.notify.send(f"STOPPING=1\nSTATUS=stopping ({name}): ramping lamps down")
            self.wake_sequencer()
        else:
            log.warning("%s again: the stop is under way and waits for every lamp to be dark "
                        "(a lamp is never left lit); the daemon exits when they are", name)

    def wake_sequencer(self) -> None:
        begin = getattr(self.executor, "begin_shutdown", None)
        if begin is not None and self.received:
            # on its own thread: a signal handler interrupts the main thread anywhere, maybe
            # inside the sequencer's queue lock, which begin_shutdown takes too
            threading.Thread(target=begin, args=(self.reason(),), name="stop-sequencer",
                             daemon=True).start()


def _make_server(config: Any, service: Any, app: Any, notify: SdNotify,
                 stops: StopSignals | None = None, front: Any = None,
                 clock: list[float] | None = None) -> Any:
    """The daemon's uvicorn server.  With ``front`` (:class:`~.front.Front`) it serves on its
    internal socket, lets the front serve once that listens, and is ready (``READY=1``) when
    the front is; a stop signal stops the front at once (the port stops taking connections)."""
    import uvicorn

    stops = stops if stops is not None else StopSignals(notify)

    class DaemonServer(uvicorn.Server):
        watchdog_task: asyncio.Task[None] | None = None

        def handle_exit(self, sig: int, frame: Any) -> None:
            # uvicorn would re-raise the signal after shutdown (exit status 143); we ramp the
            # lamps down and finish the journal after the loop ends and exit 0, which is what
            # systemd expects of SIGTERM.  The sequencer is woken now, so its lamps start down
            # while uvicorn drains its connections.
            first = not stops.requested
            stops.request(sig)
            if front is not None:
                front.stop()
            if not first and sig == signal.SIGINT:
                self.force_exit = True  # stop waiting for HTTP clients; the ramp still runs
            self.should_exit = True

        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets=sockets)
            if stops.requested:
                # a signal after start-up's last check and before uvicorn took the signals
                # over reached only our handler: uvicorn would serve on, the sequencer stopped
                self.should_exit = True
            if self.should_exit:
                return
            if front is not None:
                front.serve(clock or [1.0, 0.0])
                if not await asyncio.to_thread(front.wait_ready, FRONT_START_S):
                    if not stops.requested:
                        log.error("the API front did not come up within %g s%s; stopping",
                                  FRONT_START_S, f" ({front.failed})" if front.failed else "")
                    self.should_exit = True
                    return
            notify.send("READY=1\nSTATUS=serving")
            if notify.watchdog_s:
                self.watchdog_task = asyncio.create_task(self._watchdog(notify.watchdog_s / 2))

        async def _watchdog(self, interval_s: float) -> None:
            # runs on the app's loop: if the loop is stuck, no ping goes out
            while not self.should_exit:
                if front is not None and not front.alive():
                    log.warning("the API front is not running; withholding watchdog ping")
                elif service.alive():
                    notify.send("WATCHDOG=1")
                else:
                    log.error("run service reports not alive; withholding watchdog ping")
                await asyncio.sleep(interval_s)

        async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
            if not stops.requested:  # stopped without a signal (uvicorn's own exit)
                notify.send("STOPPING=1\nSTATUS=stopping: ramping lamps down")
            service.stop_accepting()  # new submissions get 503 while we drain
            if front is not None:
                front.stop()
            app.state.hub.close()  # SSE streams end, so draining does not wait for them
            if self.watchdog_task is not None:
                self.watchdog_task.cancel()
            await super().shutdown(sockets=sockets)

    return DaemonServer(config)


def _load_sequencer(station: Any, realtime_priority: int | None = None
                    ) -> tuple[Any, Any, Any]:
    """The sequencer as executor on the station ``build_station`` connects, the catalogue of
    the definitions it runs (what the API describes and validates against), and that running
    station.  An instrument that does not answer raises (the caller says which).  Its
    sampling runs SCHED_FIFO at ``realtime_priority`` (default ``[station]
    realtime_priority``; 0 off) when the process may (decision 0019)."""
    from spherelab.protocols.catalogue import Catalogue

    from .instruments import build_station
    from .sequencer import Sequencer

    running = build_station(station.path, connect=True)
    if realtime_priority is None:
        realtime_priority = station.realtime_priority
    sequencer = Sequencer(running, lamp_busy=station.lamp_busy,
                          realtime_priority=realtime_priority)
    return sequencer, Catalogue(sequencer.definitions), running


def cmd_serve(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    from .redact import install_log_redaction

    install_log_redaction()  # no database password or token reaches the journal
    notify = SdNotify()
    stops = StopSignals(notify)
    stops.install()  # from here on a signal never cuts a ramp short (see StopSignals)
    try:
        return _serve(args, notify, stops)
    finally:
        stops.restore()


def _extend_timeout(notify: SdNotify) -> Any:
    def extend(wall_s: float) -> None:
        # systemd: the start (before READY=1) or stop timeout runs from now for this long
        notify.send(f"EXTEND_TIMEOUT_USEC={int(max(wall_s, 1.0) * 1e6)}\n"
                    "STATUS=ramping lamps down")

    return extend


def _bind_public(host: str, port: int) -> list[socket.socket]:
    from .front import bind_public

    end = time.monotonic() + BIND_RETRY_S
    while True:
        try:
            return bind_public(host, port)
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE or time.monotonic() > end:
                raise
            time.sleep(0.1)


def _observe(metrics: dict[str, Any], batch: list[list[Any]]) -> None:
    """The requests the API front answered, into the daemon's request metrics."""
    app = metrics.get("app")
    if app is None:
        return
    requests_total, latency = app.state.http_metrics
    for method, route, status, seconds in batch:
        requests_total.labels(method, route, status).inc()
        latency.labels(route).observe(seconds)


def _front_failed(metrics: dict[str, Any]) -> None:
    # the API is unreachable: stop as on SIGTERM (lamps ramp down), exit 1 so systemd restarts
    metrics["front_failed"] = True
    server = metrics.get("server")
    if server is not None:
        server.should_exit = True


def _serve(args: argparse.Namespace, notify: SdNotify, stops: StopSignals) -> int:
    # what the API front runs is imported before it is forked (it then imports nothing)
    import uvicorn  # noqa: F401
    from sqlalchemy.exc import SQLAlchemyError

    from .api import create_app  # noqa: F401
    from .config import StationConfigError, check_station
    from .front import Front
    from .redact import mask_secrets
    from .storage import InvalidValue, open_store

    station, problems = check_station(args.station)
    if problems or station is None:
        for p in problems:
            print(p.format(args.station), file=sys.stderr)
        print(
            "spherelab serve: fix the station file (spherelab check-config --station "
            f"{args.station})",
            file=sys.stderr,
        )
        return 2
    try:
        station_id = station.station_id(args.db)
    except StationConfigError as exc:
        print(f"spherelab serve: {exc}", file=sys.stderr)
        return 2
    try:
        store = open_store(args.db, args.state_dir, station=station_id)
    except InvalidValue as exc:
        print(f"spherelab serve: {mask_secrets(str(exc))}", file=sys.stderr)
        return 2
    except SQLAlchemyError as exc:  # unreachable server, wrong password: say so, masked
        print(f"spherelab serve: cannot open the database: {mask_secrets(str(exc))}",
              file=sys.stderr)
        return 1
    # the public port, bound here and served by the API front, a process of its own (decision
    # 0018): forked now, with the application imported and before any thread runs
    try:
        listeners = _bind_public(args.host, args.port)
    except OSError as exc:
        print(f"spherelab serve: cannot listen on {args.host}:{args.port}: {exc}",
              file=sys.stderr)
        store.engine.dispose()
        return 1
    metrics: dict[str, Any] = {}
    front = Front(listeners, observe=lambda batch: _observe(metrics, batch),
                  on_failed=lambda why: _front_failed(metrics))
    front.fork()
    try:
        return _serve_with_front(args, notify, stops, station, station_id, store, front,
                                 metrics)
    finally:
        front.join()


def _serve_with_front(args: argparse.Namespace, notify: SdNotify, stops: StopSignals,
                      station: Any, station_id: str, store: Any, front: Any,
                      metrics: dict[str, Any]) -> int:
    import uvicorn

    from .api import ApiSettings, StorageRunService, create_app
    from .api.app import RunningStationDevices
    from .front import UPSTREAM_KEEPALIVE_S
    from .redact import install_log_redaction, mask_secrets
    from .storage import StationInUse
    from .storage.repository import StationLease

    # the lease before anything touches a run: reconciliation interrupts this station's runs
    holder: dict[str, Any] = {}
    lease = StationLease(store, heartbeat_s=station.heartbeat_s,
                         running=lambda: getattr(holder.get("executor"), "current", None))
    try:
        lease.start()
    except StationInUse as exc:
        print(f"spherelab serve: {exc}", file=sys.stderr)
        store.engine.dispose()
        return 1
    log.info("station %r: lease taken (heartbeat every %g s)", station_id, station.heartbeat_s)
    internal = Path(tempfile.mkdtemp(prefix="spherelab-api-"))  # mode 0700: ours alone
    settings = ApiSettings.from_station(station)
    front.start({
        "db_url": store.engine.url.render_as_string(hide_password=False),
        "files_dir": str(store.files.root),
        "station_id": store.station,
        "settings": dataclasses.asdict(settings),
        "upstream": str(internal / "api.sock"),
        "host": args.host,
        "port": args.port,
    })
    try:
        executor, catalogue, running = _load_sequencer(
            station, getattr(args, "realtime_priority", None))
    except Exception as exc:  # an instrument that does not answer: say which, let systemd retry
        print(f"spherelab serve: cannot start the sequencer: {mask_secrets(str(exc))}",
              file=sys.stderr)
        front.join()
        shutil.rmtree(internal, ignore_errors=True)
        lease.stop()
        store.engine.dispose()
        return 1
    holder["executor"] = executor
    executor.on_progress = front.publish  # the live progress GET /runs/{id} shows, there
    executor.on_ramp = _extend_timeout(notify)  # reconciliation and stop ramps
    stops.executor = executor
    # the sequencer's reconcile (on attach) settles runs left in flight: it may keep a
    # resumable lamp lit
    service = StorageRunService(store, station, executor=executor, protocols=catalogue)
    stops.wake_sequencer()  # a signal during reconciliation: stop before the first run
    devices = RunningStationDevices(station, running)
    app = create_app(
        store,
        station,
        run_service=service,
        devices=devices,
        settings=settings,
    )
    metrics["app"] = app
    config = uvicorn.Config(
        app,
        uds=front.config["upstream"],
        timeout_keep_alive=UPSTREAM_KEEPALIVE_S,  # the front closes idle connections first
        log_level="info",
        lifespan="on",
        timeout_graceful_shutdown=10,
        access_log=False,
        proxy_headers=False,
    )
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):  # uvicorn's own handlers
        install_log_redaction(logging.getLogger(name))
    clock = getattr(running, "clock", None)
    server = _make_server(config, service, app, notify, stops, front,
                          [float(getattr(clock, "time_scale", 1.0)),
                           float(getattr(clock, "epoch_unix", 0.0))])
    metrics["server"] = server
    if stops.requested:
        log.info("stopped during start-up (%s); not serving", stops.received[0])
        started = True
    else:
        print(
            f"spherelab: API on http://{args.host}:{args.port}/api/v1, docs at "
            f"http://{args.host}:{args.port}/docs",
            file=sys.stderr,
            flush=True,
        )
        server.run()
        started = bool(server.started) and not metrics.get("front_failed")
    front.stop()  # stopped without a signal: the port goes with the loop, as it always did
    # the loop is gone: the sequencer ramps every lit lamp down (as long as that takes) and
    # finishes the journal; only then are the drivers and their workers closed
    service.shutdown(timeout_s=30.0)
    front.join()
    shutil.rmtree(internal, ignore_errors=True)
    if running is not None:
        # closing drivers talks to the instruments; one that is gone may retry for long, and
        # systemd's TimeoutStopSec must not be spent on it: bounded, the journal is done
        closer = threading.Thread(target=running.close, name="close-instruments", daemon=True)
        closer.start()
        closer.join(15.0)
        if closer.is_alive():
            log.warning("instruments did not close within 15 s; exiting anyway")
    lease.stop()  # a clean stop frees the station id at once
    store.engine.dispose()
    return 0 if started else 1


# ----------------------------------------------------------------------------- tokens
def cmd_token_create(args: argparse.Namespace) -> int:
    from .storage import InvalidValue, open_store
    from .tokens import create_token

    store = open_store(args.db, args.state_dir)
    try:
        token, rec = create_token(
            store, args.role, args.name or "", expires_in_days=args.expires_in,
            station=args.station_id,
        )
    except InvalidValue as exc:
        print(f"spherelab token create: {exc}", file=sys.stderr)
        return 2
    print(token)
    scope = f"station {rec.station!r}" if rec.station else "every station"
    print(
        f"created {rec['role']} token id {rec['id']} {rec['name']!r} for {scope}, expires "
        f"{rec['expires_at']}; it is shown only now, only its hash is stored",
        file=sys.stderr,
    )
    return 0


def cmd_token_list(args: argparse.Namespace) -> int:
    from .storage import open_store

    for t in open_store(args.db, args.state_dir).list_tokens():
        state = f"revoked {t['revoked_at']}" if t["revoked_at"] else "active"
        expires = f"expires {t['expires_at']}" if t["expires_at"] else "never expires"
        print(f"{t['id']:>4}  {t['role']:<8}  {state:<30}  {expires:<38}  {t['name']}")
    return 0


def cmd_token_revoke(args: argparse.Namespace) -> int:
    from .storage import NotFound, open_store

    try:
        open_store(args.db, args.state_dir).revoke_token(args.id)
    except NotFound as exc:
        print(f"spherelab token revoke: {exc}", file=sys.stderr)
        return 1
    print(f"token {args.id} revoked", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- check-config
def cmd_check_config(args: argparse.Namespace) -> int:
    from .config import check_station

    station, problems = check_station(args.station)
    for p in problems:
        print(p.format(args.station))
    if problems or station is None:
        print(f"{len(problems)} problem(s) in {args.station}")
        return 1
    print(
        f"{args.station}: OK — station {station.name!r}, {len(station.instruments)} "
        f"instrument(s), {len(station.calibrations)} calibration record(s)"
    )
    from .lamp_limits import shutdown_ramp_budget, systemd_stop_dropin

    budget = shutdown_ramp_budget(station.lamps)
    print(
        f"stop: ramping every lamp down can take {budget['total_s']:.0f} s at time scale 1 "
        f"({len(budget['channels'])} channel(s), ramps {budget['ramps_s']:.0f} s): "
        f"systemd TimeoutStopSec >= {budget['timeout_stop_s']}"
    )
    if args.systemd_dropin:
        path = Path(args.systemd_dropin)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(systemd_stop_dropin(budget, str(args.station)))
        except OSError as exc:
            print(f"spherelab check-config: cannot write {path}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {path} (then: systemctl daemon-reload)")
    return 0


def _db_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--db",
        metavar="URL",
        default=os.environ.get("SPHERELAB_DB"),
        help="database URL (default: SQLite under the state directory)",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        type=Path,
        default=None,
        help="state directory (default: $STATE_DIRECTORY or ~/.local/state/spherelab)",
    )


def _realtime_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{text!r}: give 1…99 (SCHED_FIFO), or 0 for the "
                                         "normal scheduler")
    return value


def register(subparsers: Any) -> None:
    from .storage import ROLES

    p = subparsers.add_parser("serve", help="run the daemon (REST API)")
    p.add_argument("--station", required=True, metavar="PATH", help="station file (TOML)")
    p.add_argument("--host", default=DEFAULT_HOST, help=f"bind address (default {DEFAULT_HOST})")
    p.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})"
    )
    p.add_argument(
        "--realtime-priority", type=_realtime_priority, default=None, metavar="N",
        help="SCHED_FIFO priority of the sequencer's sampling, 1-99, 0 = the normal scheduler "
        "(default: the station file's [station] realtime_priority, else 10; the service needs "
        "LimitRTPRIO= at least N, decision 0019)",
    )
    _db_args(p)
    p.set_defaults(func=cmd_serve)

    t = subparsers.add_parser("token", help="API tokens")
    tsub = t.add_subparsers(dest="token_command", metavar="ACTION")
    c = tsub.add_parser("create", help="create a token and print it once")
    c.add_argument("--role", required=True, choices=ROLES)
    c.add_argument("--name", default="", help="who or what uses it")
    c.add_argument(
        "--expires-in",
        metavar="DAYS",
        type=int,
        default=90,
        help="lifetime in days; the API refuses it afterwards (default 90)",
    )
    c.add_argument(
        "--station-id",
        metavar="ID",
        default=None,
        help="only the daemon of this station ([station] id) takes it (default: every station)",
    )
    _db_args(c)
    c.set_defaults(func=cmd_token_create)
    ls = tsub.add_parser("list", help="list tokens (never their secrets)")
    _db_args(ls)
    ls.set_defaults(func=cmd_token_list)
    rv = tsub.add_parser("revoke", help="revoke a token by id")
    rv.add_argument("id", type=int)
    _db_args(rv)
    rv.set_defaults(func=cmd_token_revoke)
    t.set_defaults(func=lambda a: (t.print_help(), 2)[1])

    k = subparsers.add_parser("check-config", help="validate a station file, line by line")
    k.add_argument("--station", required=True, metavar="PATH")
    k.add_argument(
        "--systemd-dropin",
        metavar="FILE",
        default=None,
        help="also write a systemd drop-in setting TimeoutStopSec from the station's slowest "
        "stop, e.g. /etc/systemd/system/spherelab.service.d/stop-timeout.conf",
    )
    k.set_defaults(func=cmd_check_config)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (tests, and until daemon/cli.py lists this module)."""
    parser = argparse.ArgumentParser(prog="spherelab")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
