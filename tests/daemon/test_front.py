"""The API front (daemon/front.py, decision 0018): its own process serves GET /runs and
GET /runs/{id} from the database and forwards everything else to the daemon's socket.  What a
client gets through it must be what the daemon's application gives: status, headers (but the
date), body — for the runs it reads (the live one's progress included) and for what it
forwards (an event stream included)."""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import socket
import tempfile
import threading
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from spherelab.daemon import tokens
from spherelab.daemon.api import ApiSettings, StorageRunService, create_app
from spherelab.daemon.front import Front, FrontApp, LiveProgress, bind_public, live_summary
from spherelab.daemon.sequencer import Sequencer
from spherelab.daemon.sequencer import progress as run_progress
from spherelab.daemon.storage import Store
from spherelab.drivers.clock import StationClock
from spherelab.protocols.catalogue import Catalogue
from spherelab.protocols.loader import load_definitions

API = "/api/v1"
PARAMS = {"standard_lamp": "std", "duts": ["a"]}


class Served:
    """An ASGI app on uvicorn in a thread: on a Unix socket (``uds``) or on TCP."""

    def __init__(self, app: Any, uds: str | None = None):
        if uds is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
            self.sock.bind(("127.0.0.1", 0))
        else:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            self.sock.bind(uds)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on",
                                                    timeout_graceful_shutdown=2))
        self.thread = threading.Thread(target=self.server.run,
                                       kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> Served:
        self.thread.start()
        for _ in range(1000):  # a bounded wait for startup, not a timed assertion
            if self.server.started:
                return self
            time.sleep(0.01)
        raise RuntimeError("uvicorn did not start")

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}"


class Clock:
    def __init__(self, now: float) -> None:
        self.t = now

    def now(self) -> float:
        return self.t


def _sequencer_progress(entries: dict[str, tuple[Any, ...]], clock: Any) -> Any:
    """The real ``Sequencer.progress`` on these live entries (what the daemon answers)."""
    fake = types.SimpleNamespace(_progress=entries, station=types.SimpleNamespace(clock=clock))
    return types.SimpleNamespace(progress=lambda run_id: Sequencer.progress(fake, run_id),
                                 attach=lambda store: None, alive=lambda: True)


@dataclasses.dataclass
class Lab:
    store: Store
    catalogue: Catalogue
    daemon: Served  # the daemon's full application, on its Unix socket
    direct: Served  # the same application on TCP: what a client got before the front
    front: Served  # the front, on TCP
    tokens: dict[str, str]
    runs: dict[str, str]
    entries: dict[str, tuple[Any, ...]]
    live: LiveProgress
    clock: Clock


@pytest.fixture
def lab(sqlite_store: Store) -> Iterator[Lab]:
    store = sqlite_store
    catalogue = Catalogue(load_definitions())
    clock = Clock(1000.0)
    calls = catalogue["substitution"].expand(PARAMS)
    estimates = run_progress.step_estimates(calls)
    k = max(range(len(calls)), key=estimates.__getitem__)  # the longest step runs
    assert estimates[k] > 20.0
    runs = {}
    for name, state in (("queued", None), ("live", "running"), ("paused", "paused"),
                        ("done", "completed")):
        rid = store.create_run("substitution", PARAMS, submitted_by="t")["id"]
        if state in ("running", "paused", "completed"):
            store.transition(rid, "running")
            store.step_started(rid, k, calls[k].id, lab_time_s=990.0, detail={},
                               progress=run_progress.progress(calls, estimates, k))
        if state in ("paused", "completed"):
            store.transition(rid, state)
        runs[name] = rid
    # the live run is 10 lab seconds into step k (of the daemon's sequencer)
    entries: dict[str, tuple[Any, ...]] = {runs["live"]: (calls, estimates, k, 990.0)}
    executor = _sequencer_progress(entries, clock)
    service = StorageRunService(store, None, executor=executor, protocols=catalogue)
    app = create_app(store, None, run_service=service)
    toks = {role: tokens.create_token(store, role, role)[0]
            for role in ("viewer", "operator")}
    toks["revoked"], rec = tokens.create_token(store, "viewer", "gone")
    store.revoke_token(rec["id"])
    toks["elsewhere"] = tokens.create_token(store, "viewer", "b", station="other")[0]
    toks["expired"], rec = tokens.create_token(store, "viewer", "old", expires_in_days=1)
    with store._write() as s:  # its day is over
        from spherelab.daemon.storage.models import Token

        s.get(Token, rec["id"]).expires_at = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=1)
    where = Path(tempfile.mkdtemp(prefix="front-test-"))
    uds = str(where / "api.sock")
    live = LiveProgress(clock)
    live.runs = {rid: live_summary(e) for rid, e in entries.items()}
    local_service = StorageRunService(store, None, executor=live, protocols=catalogue)
    local = create_app(store, None, run_service=local_service)
    with Served(app, uds) as daemon, Served(app) as direct, \
            Served(FrontApp(local, uds)) as front:
        yield Lab(store, catalogue, daemon, direct, front, toks, runs, entries, live, clock)


def _answer(base: str, method: str, path: str, **kw: Any) -> tuple[int, list[Any], bytes]:
    r = httpx.request(method, base + path, timeout=30, **kw)
    # the Host the client used is the daemon's as ever (a redirect names it)
    headers = sorted((k, v.replace(base, "BASE")) for k, v in r.headers.multi_items()
                     if k != "date")
    return r.status_code, headers, r.content


def _both(lab: Lab, method: str, path: str, **kw: Any) -> tuple[int, list[Any], bytes]:
    want = _answer(lab.direct.url, method, path, **kw)
    got = _answer(lab.front.url, method, path, **kw)
    assert got == want, (method, path)
    return got


def test_reads_of_runs_are_what_the_daemon_answers(lab: Lab) -> None:
    auth = {"Authorization": f"Bearer {lab.tokens['viewer']}"}
    for name, rid in lab.runs.items():
        status, _, _ = _both(lab, "GET", f"{API}/runs/{rid}", headers=auth)
        assert status == 200, name
    # the live run's figures are the sequencer's, 10 lab seconds into its running step
    live = json.loads(_both(lab, "GET", f"{API}/runs/{lab.runs['live']}", headers=auth)[2])
    want = run_progress.progress(*lab.entries[lab.runs["live"]][:3], 10.0)
    assert live["estimated_remaining_lab_s"] == want["estimated_remaining_lab_s"]
    # it keeps counting down with the lab clock, in the front as in the daemon
    lab.clock.t += 5.0
    later = json.loads(_both(lab, "GET", f"{API}/runs/{lab.runs['live']}", headers=auth)[2])
    assert later["estimated_remaining_lab_s"] < live["estimated_remaining_lab_s"]
    for query in ("", "?limit=2", "?limit=2&offset=1", "?state=paused", "?station=all",
                  "?state=bogus", "?limit=0", "?offset=-1", "?station=a%20b"):
        _both(lab, "GET", f"{API}/runs{query}", headers=auth)
    for path in ("/runs/no-such-run", "/runs/bad%20id", "/runs/" + "x" * 65):
        assert _both(lab, "GET", API + path, headers=auth)[0] in (404, 422)


def test_token_refusals_are_the_daemons(lab: Lab) -> None:
    path = f"{API}/runs/{lab.runs['queued']}"
    for who in ("revoked", "elsewhere", "expired"):
        assert _both(lab, "GET", path,
                     headers={"Authorization": f"Bearer {lab.tokens[who]}"})[0] == 401
    assert _both(lab, "GET", path)[0] == 401
    assert _both(lab, "GET", path, headers={"Authorization": "Bearer nonsense"})[0] == 401
    assert _both(lab, "GET", path, headers={"Authorization": "Basic eDp5"})[0] == 401


def test_everything_else_is_forwarded_unchanged(lab: Lab) -> None:
    op = {"Authorization": f"Bearer {lab.tokens['operator']}"}
    viewer = {"Authorization": f"Bearer {lab.tokens['viewer']}"}
    _both(lab, "GET", f"{API}/health")
    _both(lab, "GET", f"{API}/runs/{lab.runs['live']}/readings?limit=5", headers=viewer)
    _both(lab, "GET", f"{API}/runs/{lab.runs['live']}/readings?format=csv", headers=viewer)
    _both(lab, "GET", f"{API}/protocols", headers=viewer)
    _both(lab, "HEAD", f"{API}/runs/{lab.runs['live']}", headers=viewer)
    _both(lab, "GET", f"{API}/no/such/endpoint", headers=viewer)
    _both(lab, "GET", f"{API}/runs/", headers=viewer)  # the redirect
    assert _both(lab, "POST", f"{API}/runs", headers=op, json={"protocol": 1})[0] == 422
    assert _both(lab, "POST", f"{API}/runs", headers=viewer, json={})[0] == 403
    _both(lab, "POST", f"{API}/runs", headers=op, content=b"{not json",)
    # a body over the limit is refused by the daemon, as ever
    big = b"[" + b"0," * 200_000 + b"0]"
    assert _both(lab, "POST", f"{API}/runs", headers=op | {"Content-Type": "application/json"},
                 content=big)[0] == 413
    # a control request changes the daemon's run, through the front
    r = httpx.post(f"{lab.front.url}{API}/runs/{lab.runs['queued']}/pause", headers=op)
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert lab.store.get_run(lab.runs["queued"])["state"] == "paused"


def test_the_event_stream_streams_through_the_front(lab: Lab) -> None:
    viewer = {"Authorization": f"Bearer {lab.tokens['viewer']}"}
    events: list[dict[str, Any]] = []
    with httpx.Client(base_url=lab.front.url, timeout=30) as client, \
            client.stream("GET", f"{API}/events", headers=viewer) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        # an event committed after the stream opened arrives while it is open
        threading.Timer(0.3, lambda: lab.store.transition(lab.runs["queued"], "aborted",
                                                          reason="t")).start()
        for line in r.iter_lines():
            if line.startswith("data:"):
                events.append(json.loads(line[5:]))
                if any(e["type"] == "run_state" for e in events):
                    break
    assert any(e["data"]["to"] == "aborted" for e in events if e["type"] == "run_state")


def test_live_summary_gives_the_sequencers_figures() -> None:
    calls = load_definitions()["substitution"].expand(PARAMS)
    estimates = run_progress.step_estimates(calls)
    for index in (0, 1, len(calls) - 1, len(calls)):
        for elapsed in (-3.0, 0.0, 0.5, estimates[min(index, len(calls) - 1)] + 1.0):
            clock = Clock(100.0 + elapsed)
            live = LiveProgress(clock)
            live.runs["r"] = json.loads(json.dumps(live_summary((calls, estimates, index,
                                                                 100.0))))
            seq = _sequencer_progress({"r": (calls, estimates, index, 100.0)}, clock)
            assert live.progress("r") == seq.progress("r"), (index, elapsed)


def test_the_front_process_serves_publishes_and_stops(sqlite_store: Store) -> None:
    """The front as the daemon starts it after a crash of the first (a fresh interpreter):
    it serves the port, shows the live progress it is told, reports what it answered, stops
    with the daemon and gives the port back."""
    store = sqlite_store
    catalogue = Catalogue(load_definitions())
    calls = catalogue["substitution"].expand(PARAMS)
    estimates = run_progress.step_estimates(calls)
    rid = store.create_run("substitution", PARAMS)["id"]
    store.transition(rid, "running")
    viewer = {"Authorization": f"Bearer {tokens.create_token(store, 'viewer')[0]}"}
    clock = StationClock(1.0)
    # a step that started an hour ago has spent its estimate: the figure does not move
    entry = (calls, estimates, 1, clock.now() - 3600.0)
    entries: dict[str, tuple[Any, ...]] = {}
    executor = _sequencer_progress(entries, clock)
    app = create_app(store, None,
                     run_service=StorageRunService(store, None, executor=executor,
                                                   protocols=catalogue))
    where = Path(tempfile.mkdtemp(prefix="front-test-"))
    uds = str(where / "api.sock")
    listeners = bind_public("127.0.0.1", 0)
    port = listeners[0].getsockname()[1]
    observed: list[list[Any]] = []
    front = Front(listeners, observe=observed.extend)
    with Served(app, uds):
        front.start({"db_url": store.engine.url.render_as_string(hide_password=False),
                     "files_dir": str(store.files.root), "station_id": store.station,
                     "settings": dataclasses.asdict(ApiSettings()), "upstream": uds,
                     "host": "127.0.0.1", "port": port})
        front.serve([clock.time_scale, clock.epoch_unix])
        try:
            assert front.wait_ready(120), front.failed
            base = f"http://127.0.0.1:{port}{API}"
            stored = httpx.get(f"{base}/runs/{rid}", headers=viewer).json()
            entries[rid] = entry
            front.publish(rid, entry)
            want = run_progress.progress(calls, estimates, 1, 3600.0)
            for _ in range(100):  # the message crosses a socket: a bounded wait
                got = httpx.get(f"{base}/runs/{rid}", headers=viewer).json()
                if got["estimated_remaining_lab_s"] != stored["estimated_remaining_lab_s"]:
                    break
                time.sleep(0.05)
            assert got["estimated_remaining_lab_s"] == want["estimated_remaining_lab_s"]
            assert got == httpx.get(f"http://127.0.0.1:{port}{API}/runs/{rid}",
                                    headers=viewer).json()
            entries.pop(rid)
            front.publish(rid, None)  # the run left the sequencer: the stored figures again
            for _ in range(100):
                got = httpx.get(f"{base}/runs/{rid}", headers=viewer).json()
                if got == stored:
                    break
                time.sleep(0.05)
            assert got == stored
            assert httpx.get(f"{base}/health").status_code == 200  # forwarded
            for _ in range(100):  # the answered requests come back once a second
                if observed:
                    break
                time.sleep(0.05)
            assert ["GET", f"{API}/runs/{{run_id}}", "200"] == observed[0][:3]
        finally:
            front.join()
    assert not front.alive()
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}{API}/health", timeout=5)


DAEMON = r"""
import dataclasses, sys, tempfile, time
from pathlib import Path
from spherelab.daemon.api import ApiSettings
from spherelab.daemon.front import Front, bind_public
from spherelab.daemon.storage import open_store

store = open_store(None, Path(sys.argv[1]))
listeners = bind_public("127.0.0.1", 0)
front = Front(listeners)
front.fork()  # as spherelab serve does: before any thread
front.start({"db_url": store.engine.url.render_as_string(hide_password=False),
             "files_dir": str(store.files.root), "station_id": store.station,
             "settings": dataclasses.asdict(ApiSettings()), "upstream": sys.argv[1] + "/none",
             "host": "127.0.0.1", "port": listeners[0].getsockname()[1]})
front.serve([1.0, time.time()])
assert front.wait_ready(120), front.failed
print(listeners[0].getsockname()[1], front.pid, flush=True)
time.sleep(600)
"""


def test_a_killed_daemon_takes_its_front_and_the_port_with_it(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", DAEMON, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port, front_pid = (int(x) for x in proc.stdout.readline().split())
        # the front answers (a forwarded request to a daemon socket that is not there: 503)
        r = httpx.get(f"http://127.0.0.1:{port}{API}/health", timeout=30)
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    for _ in range(200):  # the kernel kills the front at once; a bounded wait for the exit
        try:
            os.kill(front_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}{API}/health", timeout=5)
