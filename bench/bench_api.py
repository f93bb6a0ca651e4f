"""GET /api/v1/runs/{id} latency under ~200 requests/s from a second process, against a real
uvicorn, with a background writer journaling readings (a stand-in for a running sequence)
versus idle; and the writer's cadence lateness with and without that API load.

    python bench/bench_api.py [--seconds 10] [--rate 200] [--writer-hz 100] [--window 1]
                              [--settle 0.2] [--in-process] [--realtime-priority 10]

The process layout is the daemon's (decision 0017): this process is the daemon (the writer
thread journaling as the sequencer does, the full application on uvicorn on an internal Unix
socket) and the API front is its own process, forked from this one as ``spherelab serve``
forks it (``daemon.front.Front``), serving GET /runs/{id} from the database; the HTTP client is
a third process.  ``--in-process``: the layout before decision 0017, uvicorn with the API in
this process beside the writer (compare the two, interleaved, on a shared machine).
Three conditions:
  A  writer alone          -> writer lateness baseline
  B  API load alone        -> latency baseline
  C  API load + writer     -> latency and lateness under both
They alternate in windows of ``--window`` s (A, B, C, A, B, C, ...) until each has had
``--seconds``: the machine is shared, and a busy moment of it then falls on every condition
alike instead of on whichever phase it happened to meet.  The client and the writer follow one
schedule on the system-wide monotonic clock (``time.perf_counter``).  The first ``--settle`` s of
each window load and write but are not counted: a client or writer that was idle in the window
before is slow for its first calls, which would favour whichever condition follows a busy one.
Prints p50/p99 for each and the ratios C/B (latency) and C/A (lateness); the lateness ratio
also cycle by cycle (each C window against the A window before it), whose median a burst in one
window cannot move.  The interpreter's switch interval is the daemon's (the sequencer sets it
when it starts; ``--switch-interval`` to compare).  A server that cannot keep up with ``--rate``
skips the slots it is late for, and its achieved rate is
printed.  Not a test: the numbers depend on the machine; the ratios are what to watch.

The writer samples as the sequencer's sampling steps do (decision 0019): under the daemon's
own real-time mechanism (``daemon.realtime.RealTime``, started as the sequencer starts it,
each window one section, each append through ``RealTime.writing``), at ``--realtime-priority``
(default the station file's default, 10; 0 = the normal scheduler).  If the process may not
use SCHED_FIFO it says so, as the daemon does, and samples normally; the printout says which.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import uvicorn

from spherelab.daemon import tokens
from spherelab.daemon.api import ApiSettings, create_app
from spherelab.daemon.config import DEFAULT_REALTIME_PRIORITY
from spherelab.daemon.front import UPSTREAM_KEEPALIVE_S, Front, bind_public
from spherelab.daemon.realtime import RealTime
from spherelab.daemon.sequencer.executor import SWITCH_INTERVAL_S
from spherelab.daemon.storage import open_store

# the windows of one cycle: (name, API load on, writer on)
CYCLE = (("A", False, True), ("B", True, False), ("C", True, True))

CLIENT = r"""
import json, sys, time, httpx
url, token, rate, t0, window, cycles, settle = sys.argv[1:8]
rate, t0, window, cycles = float(rate), float(t0), float(window), int(cycles)
settle = float(settle)
loaded = json.loads(sys.argv[8])  # the cycle's windows: is the API loaded in each?
lat = {}
with httpx.Client(headers={"Authorization": "Bearer " + token}, timeout=10) as c:
    c.get(url)  # connect, warm up
    for k in range(cycles):
        for j, on in enumerate(loaded):
            if not on:
                continue
            start = t0 + (k * len(loaded) + j) * window
            n = int(rate * window)
            for i in range(n):
                target = start + i / rate
                now = time.perf_counter()
                if now > start + window:  # behind: the window is over
                    break
                if target > now:
                    time.sleep(target - now)
                elif now - target > 1 / rate:  # late for this slot: skip to the current one
                    continue
                s = time.perf_counter()
                r = c.get(url)
                if s >= start + settle:  # the window's lead-in is load, not measurement
                    lat.setdefault(str(j), []).append(time.perf_counter() - s)
                assert r.status_code == 200, r.text
print(json.dumps({"latency_s": lat}))
"""


def pct(values: list[float], q: float) -> float:
    xs = sorted(values)
    return xs[min(len(xs) - 1, round(q / 100 * (len(xs) - 1)))]


class Writer(threading.Thread):
    """Journals readings at a fixed cadence, the way a sequence step samples the photometer,
    in the windows of the schedule whose writer is on."""

    def __init__(self, store, run_id: str, hz: float, t0: float, window: float,  # type: ignore[no-untyped-def]
                 cycles: int, settle: float):
        super().__init__(daemon=True)
        self.store, self.run_id, self.period = store, run_id, 1 / hz
        self.t0, self.window, self.cycles, self.settle = t0, window, cycles, settle
        self.realtime = RealTime(0)  # the sequencer's mechanism (off unless given one)
        # condition name -> samples
        self.lateness_s: dict[str, list[float]] = {name: [] for name, _, on in CYCLE if on}
        self.append_s: dict[str, list[float]] = {name: [] for name, _, on in CYCLE if on}
        # (cycle, condition) -> that window's lateness: for the ratio of paired windows
        self.window_lateness_s: dict[tuple[int, str], list[float]] = {}

    def run(self) -> None:
        i = 0
        for k in range(self.cycles):
            for j, (name, _, on) in enumerate(CYCLE):
                if not on:
                    continue
                begin = self.t0 + (k * len(CYCLE) + j) * self.window
                # one window is one sampling step: real-time, as the sequencer runs it
                with self.realtime.section():
                    i = self._window(name, k, begin, begin + self.window, i)

    def _window(self, name: str, k: int, begin: float, end: float, i: int) -> int:
        target = begin
        while target < end:
            now = time.perf_counter()
            if target > now:
                time.sleep(target - now)
            start = time.perf_counter()
            with self.realtime.writing(self.store):  # as the sequencer's journal hook
                self.store.append_reading(
                    self.run_id,
                    quantity="photocurrent_a",
                    value=1e-9 + i,
                    unit="A",
                    instrument="photometer",
                    lab_time_s=i * 0.1,
                )
            done = time.perf_counter()
            # how long the sequence is held by its durable write, and how late the sample
            # was taken against its slot: the sequencer's reading-cadence jitter
            if target >= begin + self.settle:  # the lead-in only writes
                self.append_s[name].append(done - start)
                self.lateness_s[name].append(start - target)
                self.window_lateness_s.setdefault((k, name), []).append(start - target)
            i += 1
            # a late sample does not make the next ones late too: next slot after now
            target += self.period
            if target < done:
                target += self.period * ((done - target) // self.period + 1)
        return i


class CpuMeter(threading.Thread):
    """This process's CPU time (every thread: the writer's, and in ``--in-process`` the API's)
    in each window of the schedule, past its lead-in: what the API costs the sampler's
    interpreter, whatever the rest of the machine does."""

    def __init__(self, t0: float, window: float, cycles: int, settle: float):
        super().__init__(daemon=True)
        self.t0, self.window, self.cycles, self.settle = t0, window, cycles, settle
        self.cpu_s: dict[str, float] = {name: 0.0 for name, _, _ in CYCLE}
        self.wall_s: dict[str, float] = {name: 0.0 for name, _, _ in CYCLE}

    def run(self) -> None:
        for k in range(self.cycles):
            for j, (name, _, _) in enumerate(CYCLE):
                begin = self.t0 + (k * len(CYCLE) + j) * self.window + self.settle
                end = self.t0 + (k * len(CYCLE) + j + 1) * self.window
                now = time.perf_counter()
                if begin > now:
                    time.sleep(begin - now)
                c0, w0 = time.process_time(), time.perf_counter()
                now = time.perf_counter()
                if end > now:
                    time.sleep(end - now)
                self.cpu_s[name] += time.process_time() - c0
                self.wall_s[name] += time.perf_counter() - w0


def process_cpu_s(pid: int) -> float:
    """User + system CPU of another process so far (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0,
                    help="seconds of each condition (A, B, C), in windows")
    ap.add_argument("--window", type=float, default=1.0,
                    help="length of one window of a condition, s")
    ap.add_argument("--settle", type=float, default=0.2,
                    help="lead-in of each window that loads and writes but is not counted, s "
                    "(a client or writer that has just been idle is slow for its first calls)")
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--writer-hz", type=float, default=100.0)
    ap.add_argument("--switch-interval", type=float, default=SWITCH_INTERVAL_S,
                    help="sys.setswitchinterval for this process (the GIL hand-over), s; "
                    "default: what the daemon's sequencer sets, 0.005 is CPython's")
    ap.add_argument("--realtime-priority", type=int, default=DEFAULT_REALTIME_PRIORITY,
                    metavar="N",
                    help="the writer samples under the daemon's real-time mechanism at this "
                    "SCHED_FIFO priority, as the sequencer's sampling steps (needs root or "
                    "RLIMIT_RTPRIO); 0 = the normal scheduler (default "
                    f"{DEFAULT_REALTIME_PRIORITY}, the station file's)")
    ap.add_argument("--client-nice", type=int, default=0,
                    help="niceness of the HTTP client process (a lab's clients are on other "
                         "machines; on this one the client competes with the daemon for a core)")
    ap.add_argument("--in-process", action="store_true",
                    help="the API on uvicorn in the writer's process (before decision 0017) "
                    "instead of the daemon's API front process")
    args = ap.parse_args()
    sys.setswitchinterval(args.switch_interval)
    cycles = max(1, round(args.seconds / args.window))

    tmp = Path(tempfile.mkdtemp(prefix="spherelab-bench-"))
    store = open_store(None, tmp)
    token = tokens.create_token(store, "viewer", "bench")[0]
    run_id = store.create_run("substitution", {"standard_lamp": "std", "duts": ["a"]})["id"]
    store.transition(run_id, "running")
    app = create_app(store, None)
    front = None
    if args.in_process:
        # proto must say TCP: asyncio sets TCP_NODELAY only on sockets whose proto is
        # IPPROTO_TCP, and without it Nagle + delayed ACK add ~40 ms to every response
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
        th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    else:  # as ``spherelab serve`` runs: the front forked before any thread starts
        listeners = bind_public("127.0.0.1", 0)
        port = listeners[0].getsockname()[1]
        front = Front(listeners)
        front.fork()
        uds = str(tmp / "api.sock")
        server = uvicorn.Server(uvicorn.Config(app, uds=uds, log_level="warning",
                                               access_log=False,
                                               timeout_keep_alive=UPSTREAM_KEEPALIVE_S))
        th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        time.sleep(0.01)
    if front is not None:
        front.start({"db_url": store.engine.url.render_as_string(hide_password=False),
                     "files_dir": str(store.files.root), "station_id": store.station,
                     "settings": dataclasses.asdict(ApiSettings()), "upstream": uds,
                     "host": "127.0.0.1", "port": port})
        front.serve([1.0, time.time()])
        if not front.wait_ready(120):
            raise SystemExit(f"the API front did not start: {front.failed}")
    url = f"http://127.0.0.1:{port}/api/v1/runs/{run_id}"
    for _ in range(20):  # warm the writer's path (compiled statements, connection)
        store.append_reading(run_id, quantity="photocurrent_a", value=0.0, unit="A",
                             instrument="photometer", lab_time_s=0.0)

    # the client's interpreter takes a while to start: the schedule begins after that
    t0 = time.perf_counter() + 3.0
    client = subprocess.Popen(
        [sys.executable, "-c", CLIENT, url, token, str(args.rate), repr(t0), str(args.window),
         str(cycles), str(args.settle), json.dumps([load for _, load, _ in CYCLE])],
        stdout=subprocess.PIPE, text=True,
        preexec_fn=(lambda: os.nice(args.client_nice)) if args.client_nice else None,
    )
    w = Writer(store, run_id, args.writer_hz, t0, args.window, cycles, args.settle)
    load_start = os.getloadavg()
    w.realtime = RealTime(args.realtime_priority)
    w.realtime.start()  # as the sequencer starts it: one warning if it may not
    meter = CpuMeter(t0, args.window, cycles, args.settle)
    front_cpu0 = process_cpu_s(front.pid) if front is not None and front.pid else None
    w.start()
    meter.start()
    total = cycles * len(CYCLE) * args.window
    out, _ = client.communicate(timeout=total * 5 + 60)
    if client.returncode:
        raise SystemExit(f"the HTTP client failed (exit {client.returncode})")
    w.join()
    meter.join()
    front_cpu = (process_cpu_s(front.pid) - front_cpu0
                 if front is not None and front.pid and front_cpu0 is not None else None)
    if front is not None:
        front.join()
    server.should_exit = True
    th.join(10)
    lat = {CYCLE[int(j)][0]: xs for j, xs in json.loads(out)["latency_s"].items()}

    def ms(x: float) -> str:
        return f"{x * 1e3:7.2f} ms"

    lb, lc = lat["B"], lat["C"]
    print("layout: " + ("API in the writer's process (--in-process)" if args.in_process
                        else "API front in its own process (the daemon's)"))
    rt = w.realtime
    print("writer: " + (f"SCHED_FIFO {rt.priority} in sections (daemon.realtime)"
                        if rt.available and not rt.tripped else
                        "the normal scheduler" + (f" ({rt.problem})" if rt.problem else "")))
    try:
        print("machine load average (1, 5, 15 min): at the start "
              f"{' '.join(f'{x:.2f}' for x in load_start)}, at the end "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}, on {os.cpu_count()} cores")
    except OSError:
        pass
    print(
        f"GET /api/v1/runs/{{id}} at {args.rate:g} req/s from a second process; conditions "
        f"alternate in {args.window:g} s windows, {cycles * args.window:g} s each; switch "
        f"interval {sys.getswitchinterval() * 1e3:g} ms"
    )
    for label, xs in (("idle (no writer):", lb), (f"writer at {args.writer_hz:g} Hz:", lc)):
        print(
            f"  {label:18} p50 {ms(pct(xs, 50))}  p99 {ms(pct(xs, 99))}  "
            f"achieved {len(xs) / (cycles * args.window):.0f} req/s  n={len(xs)}"
        )
    print(
        f"  ratio running/idle: p50 {pct(lc, 50) / pct(lb, 50):.2f}  "
        f"p99 {pct(lc, 99) / pct(lb, 99):.2f}"
    )
    print(
        f"journal writer at {args.writer_hz:g} Hz (durable commits): sample lateness / "
        "append_reading duration"
    )
    jitter_idle, jitter_busy = w.lateness_s["A"], w.lateness_s["C"]
    append_idle, append_busy = w.append_s["A"], w.append_s["C"]
    for label, jit, app_s in (
        ("without API load", jitter_idle, append_idle),
        ("with API load   ", jitter_busy, append_busy),
    ):
        print(
            f"  {label}: lateness p50 {ms(pct(jit, 50))} p99 {ms(pct(jit, 99))} | "
            f"append p50 {ms(pct(app_s, 50))} p99 {ms(pct(app_s, 99))}  n={len(jit)}"
        )
    print(
        f"  ratio loaded/unloaded: lateness p99 "
        f"{pct(jitter_busy, 99) / max(pct(jitter_idle, 99), 1e-6):.2f}  append p50 "
        f"{pct(append_busy, 50) / pct(append_idle, 50):.2f}  append p99 "
        f"{pct(append_busy, 99) / pct(append_idle, 99):.2f}"
    )
    # the same ratio cycle by cycle (each window of C against the A window just before it):
    # its median is what a burst of the shared machine in one window cannot move
    paired = sorted(
        pct(w.window_lateness_s[(k, "C")], 99)
        / max(pct(w.window_lateness_s[(k, "A")], 99), 1e-6)
        for k in range(cycles)
        if w.window_lateness_s.get((k, "C")) and w.window_lateness_s.get((k, "A"))
    )
    n_api = len(lb) + len(lc)
    cpu = {name: meter.cpu_s[name] / max(meter.wall_s[name], 1e-9) for name in meter.cpu_s}
    print(
        "the writer's process (the daemon's, the sampler's interpreter): CPU per wall second "
        f"writer alone {cpu['A'] * 1e3:.0f} ms, API load alone {cpu['B'] * 1e3:.0f} ms, both "
        f"{cpu['C'] * 1e3:.0f} ms; per API request under load alone "
        f"{meter.cpu_s['B'] / max(len(lb), 1) * 1e3:.2f} ms"
    )
    if front_cpu is not None:
        print(f"  the API front's process: {front_cpu / max(n_api, 1) * 1e3:.2f} ms CPU per "
              f"request (all windows, {n_api} requests counted)")
    if paired:
        print(
            f"  lateness p99 ratio per cycle (C window / A window before it), {len(paired)} "
            f"cycles: median {pct(paired, 50):.2f}, quartiles {pct(paired, 25):.2f}"
            f"–{pct(paired, 75):.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
