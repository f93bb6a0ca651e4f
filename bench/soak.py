"""Soak: N lab days of overnight queues against ``spherelab serve`` on SQLite, with random
transient faults on every instrument, watching what grows in the daemon.

    .venv/bin/python bench/soak.py [--lab-days 7] [--time-scale 600] [--seed 1] [--heap]

The processes are the production ones, started as the e2e suite starts them
(``tests/e2e/e2ekit.py``): ``spherelab sim --time-scale N --station-out …`` and ``spherelab
serve --db sqlite:///…``; everything goes over HTTP (the daemon's REST API and SSE stream, the
simulator's control endpoint).  Each lab day the lab software submits the day's queue, one
run after another: a substitution of the default scenario's four DUTs, a dark run, a stability
run of one DUT (cycling through them day by day) measured every lab hour, and a closing dark
run; then it waits for the lab day to end.  Meanwhile a seeded schedule of transient faults
(delay, timeout, garbage, short disconnect, error reply; one exchange each) is injected on
every instrument through ``POST /faults`` at random lab times.

Per lab day it prints: runs completed / failed safely (a failed run must leave every lamp at
0 A in the simulator's ``GET /lamps``), readings journaled (rows of the ``journal`` table,
read from the SQLite file) against readings acknowledged (every ``reading`` event of one SSE
stream opened at the start, and ``GET /runs/{id}/readings`` at each run's end), the daemon's
RSS, open fds and threads (``/proc/PID``), and the database size against the number of
readings.  At the end it prints PASS/FAIL for:

- every run completes or fails safely;
- no reading lost (every acknowledged reading is a journal row; no seq gap), and the SSE
  stream delivered every journal row the daemon publishes (all but its resume checkpoints);
- RSS growth after the first lab day < 10 % (the ratio last day / day 1 is printed);
- fds and threads flat after day 1 (max - min of the end-of-day values <= 4 and <= 2);
- database size linear in readings (bytes per reading of each day within 20 %);

and exits 1 if any is FAIL.  Not a test (it takes minutes to hours); ``make soak`` runs it,
``bench/run_all.py soak`` too (it is not in the default ``make bench``).

"Lab-s per wall-s": the simulator's clock runs at --time-scale by construction; what the
daemon sustains is printed as the runs' lab duration against the dry-run estimate
(``POST /protocols/validate``): a ratio near 1 means it kept up, a ratio of 3 that its own
work (journal commits, instrument exchanges) took the lab clock three times as long.
The default 600x is the e2e suite's: at 6000x each stabilisation burst (20 photometer
readings, tens of wall ms each) outlasts the LM-79 window in lab time and substitutions fail
"not stable"; at 600x a lab day takes ~150 wall s (the queue's own work, not the clock).

Faults per run therefore depend on the time scale (they are drawn per lab hour but spaced by
COOLDOWN_S wall seconds per instrument, so that each stays a one-exchange transient).

``--heap`` runs tracemalloc inside the daemon (a sitecustomize on its PYTHONPATH, nothing in
the product) and prints, at the end, RSS before/after ``malloc_trim`` per day and the
allocation sites and object types that grew: it tells a Python-level leak from memory the C
allocator keeps.  ``--env KEY=VALUE`` sets the processes' environment (e.g. glibc's
``MALLOC_MMAP_THRESHOLD_``) to try allocator settings against the same schedule.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import random
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "e2e"))

from e2ekit import DEFAULT_DUTS, TERMINAL, LabDaemon, Operator, SseFollower  # noqa: E402

DAY_S = 86400.0
CHECKPOINT = "checkpoint"  # the sequencer's resume notes (not published on SSE)
INSTRUMENTS = ("photometer", "supply_std", "supply_aux", "supply_dut", "spectroradiometer",
               "relay", "climate", "fisheye")
TRANSIENT = ("delay", "timeout", "garbage", "disconnect", "error")
# as tests/e2e/faultmatrix.py: a 0.5 wall-s cut is inside every driver's reconnect window
DISCONNECT_S = 0.5
DELAY_S = (0.05, 0.3)
COOLDOWN_S = 12.0
LAMP_OFF_A = 1e-6
# flatness after day 1 (end-of-day values, the daemon idle)
FD_SLACK = 4
THREAD_SLACK = 2
RSS_GROWTH = 0.10
BYTES_PER_READING_SPREAD = 0.20
HEAP_SITE_MIN_B = 100 * 1024

SUBSTITUTION = {"standard_lamp": "std_1", "duts": DEFAULT_DUTS, "unattended": True,
                "stabilise_limit_rel": 0.001, "stabilise_window_s": 900.0}
STABILITY = {"standard_lamp": "std_1", "interval_s": 3600.0, "duration_s": 8 * 3600.0,
             "unattended": True, "stabilise_limit_rel": 0.001, "readings_n": 20,
             "readings_bursts": 2}


def day_queue(day: int) -> list[tuple[str, dict[str, Any]]]:
    """The runs of lab day ``day`` (0-based), in order."""
    dut = DEFAULT_DUTS[day % len(DEFAULT_DUTS)]
    return [("substitution", SUBSTITUTION), ("dark", {}),
            ("stability", {**STABILITY, "dut": dut}), ("dark", {})]


# ----------------------------------------------------------------------------- measurements
def proc_stats(pid: int) -> dict[str, int]:
    """RSS (kB), threads and open fds of ``pid``."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return {"rss_kb": int(fields["VmRSS"].split()[0]), "threads": int(fields["Threads"]),
            "fds": len(os.listdir(f"/proc/{pid}/fd"))}


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            out += [int(c) for c in (task / "children").read_text().split()]
    return out


class Journal:
    """The daemon's SQLite file, read-only: journal rows and the database's logical size
    (page_count x page_size as a reader sees it, WAL frames included)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=30)

    def rows(self) -> int:
        with contextlib.closing(self._connect()) as c:
            return int(c.execute("SELECT count(*) FROM journal").fetchone()[0])

    def seqs(self, run_id: str) -> set[int]:
        with contextlib.closing(self._connect()) as c:
            return {int(r[0]) for r in
                    c.execute("SELECT seq FROM journal WHERE run_id = ?", (run_id,))}

    def published(self) -> set[tuple[str, int]]:
        """(run, seq) of every row the daemon announces on SSE: all but its resume
        checkpoints, which it journals with ``publish=False``."""
        with contextlib.closing(self._connect()) as c:
            return {(str(r[0]), int(r[1])) for r in
                    c.execute("SELECT run_id, seq FROM journal WHERE NOT (kind = 'note' AND "
                              "quantity = ?)", (CHECKPOINT,))}

    def size(self) -> dict[str, int]:
        with contextlib.closing(self._connect()) as c:
            page = int(c.execute("PRAGMA page_size").fetchone()[0])
            pages = int(c.execute("PRAGMA page_count").fetchone()[0])
            free = int(c.execute("PRAGMA freelist_count").fetchone()[0])
            events = int(c.execute("SELECT count(*) FROM events").fetchone()[0])
        wal = Path(f"{self.path}-wal")
        return {"logical": page * pages, "free": page * free, "events": events,
                "file": self.path.stat().st_size,
                "wal": wal.stat().st_size if wal.exists() else 0}


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# ----------------------------------------------------------------------------- heap
# --heap: a sitecustomize on the daemon's PYTHONPATH that starts tracemalloc in
# ``spherelab serve`` (not in the simulator or the token commands) and, when the soak drops
# ``request.N`` in its directory, writes ``heap.N.snap`` (a tracemalloc snapshot) and
# ``heap.N.json`` (live objects by type, RSS before and after gc + malloc_trim(0)).
SITECUSTOMIZE = r"""
import os, sys
_dir = os.environ.get("SOAK_HEAP_DIR")
if _dir and "serve" in getattr(sys, "orig_argv", ()):
    import collections, ctypes, gc, json, threading, time, tracemalloc
    tracemalloc.start(int(os.environ.get("SOAK_HEAP_FRAMES", "6")))

    def _rss():
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS"):
                    return int(line.split()[1])

    def _watch():
        n = 0
        while True:
            if os.path.exists(os.path.join(_dir, "request.%d" % n)):
                gc.collect()
                tracemalloc.take_snapshot().dump(os.path.join(_dir, "heap.%d.snap" % n))
                types = collections.Counter(type(o).__qualname__ for o in gc.get_objects())
                before = _rss()
                try:
                    ctypes.CDLL("libc.so.6").malloc_trim(0)
                except (OSError, AttributeError):
                    pass
                traced, peak = tracemalloc.get_traced_memory()
                out = {"rss_before_trim_kb": before, "rss_after_trim_kb": _rss(),
                       "traced_b": traced, "traced_peak_b": peak,
                       "threads": sorted(t.name for t in threading.enumerate()),
                       "types": types.most_common(60)}
                tmp = os.path.join(_dir, "heap.%d.json.tmp" % n)
                with open(tmp, "w") as f:
                    json.dump(out, f)
                os.rename(tmp, os.path.join(_dir, "heap.%d.json" % n))
                n += 1
            time.sleep(0.2)

    threading.Thread(target=_watch, name="soak-heap", daemon=True).start()
"""


def heap_setup(tmp: Path) -> Path:
    heap = tmp / "heap"
    heap.mkdir()
    (heap / "sitecustomize.py").write_text(SITECUSTOMIZE, encoding="utf-8")
    os.environ["SOAK_HEAP_DIR"] = str(heap)
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(heap), *filter(None, [os.environ.get("PYTHONPATH")])])
    return heap


def heap_dump(heap: Path, n: int, timeout_s: float = 300.0) -> dict[str, Any] | None:
    (heap / f"request.{n}").touch()
    end = time.monotonic() + timeout_s
    out = heap / f"heap.{n}.json"
    while time.monotonic() < end:
        if out.exists():
            return dict(json.loads(out.read_text(encoding="utf-8")))
        time.sleep(0.2)
    return None


def heap_report(heap: Path, dumps: list[dict[str, Any]]) -> bool:
    print("\nheap (--heap: tracemalloc in the daemon; RSS before / after gc + malloc_trim, "
          "traced Python+numpy bytes):")
    for n, d in enumerate(dumps):
        print(f"  day {n + 1}: RSS {d['rss_before_trim_kb'] / 1024:7.1f} -> "
              f"{d['rss_after_trim_kb'] / 1024:7.1f} MiB after trim, traced "
              f"{d['traced_b'] / 2**20:7.1f} MiB (peak {d['traced_peak_b'] / 2**20:.1f})")
    if len(dumps) < 2:
        return True
    first = tracemalloc.Snapshot.load(str(heap / "heap.0.snap"))
    last = tracemalloc.Snapshot.load(str(heap / f"heap.{len(dumps) - 1}.snap"))
    print(f"  allocation sites grown most, day 1 -> day {len(dumps)}:")
    grown_sites = [st for st in last.compare_to(first, "traceback")[:8]
                   if st.size_diff > HEAP_SITE_MIN_B]
    if not grown_sites:
        print(f"    none by more than {HEAP_SITE_MIN_B / 2**20:.1f} MiB")
    for stat in grown_sites:
        print(f"    {stat.size_diff / 2**20:+8.2f} MiB {stat.count_diff:+7d} blocks")
        for line in stat.traceback.format()[-12:]:
            print(f"        {line}")
    a = dict(dumps[0]["types"])
    b = dict(dumps[-1]["types"])
    grown = sorted(((b[k] - a.get(k, 0), k) for k in b), reverse=True)[:12]
    print("  live objects grown most (gc-tracked, by type): "
          + ", ".join(f"{k} {d:+d}" for d, k in grown if d > 0))
    base = dumps[0]["traced_b"]
    worst = max(d["traced_b"] for d in dumps[1:])
    ok = worst / base - 1 < RSS_GROWTH
    print(f"{'PASS' if ok else 'FAIL'}  traced heap (Python + numpy) growth after day 1 < "
          f"{RSS_GROWTH:.0%}: day 1 {base / 2**20:.1f} MiB, max after {worst / 2**20:.1f} MiB;"
          f" RSS after malloc_trim day 1 {dumps[0]['rss_after_trim_kb'] / 1024:.1f} MiB, "
          f"max after {max(d['rss_after_trim_kb'] for d in dumps[1:]) / 1024:.1f} MiB")
    return ok


# ----------------------------------------------------------------------------- faults
@dataclass
class FaultStats:
    injected: int = 0
    skipped_pending: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


class FaultInjector:
    """A seeded schedule of one-exchange transient faults at random lab times, injected
    through the simulator's ``POST /faults`` when the lab clock reaches them.  A fault falls
    on an instrument only when its previous one has been taken and COOLDOWN_S wall seconds
    have passed since: otherwise the driver's retry of one fault meets the next, which is a
    permanent fault, not a transient one (the camera's reply timeout alone is 5 wall s).
    Faults drawn for an instrument that is not ready are counted as skipped."""

    def __init__(self, lab: LabDaemon, seed: int, per_lab_hour: float) -> None:
        self.lab = lab
        self.rng = random.Random(seed)
        self.rate_per_s = per_lab_hour / 3600.0
        self.stats = FaultStats()
        self.client = httpx.Client(timeout=30.0)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="soak-faults", daemon=True)
        self._thread.start()

    def _fault(self) -> dict[str, Any]:
        kind = self.rng.choice(TRANSIENT)
        params: dict[str, Any] = {}
        if kind == "delay":
            params = {"seconds": round(self.rng.uniform(*DELAY_S), 3)}
        elif kind == "disconnect":
            params = {"seconds": DISCONNECT_S}
        return {"instrument": self.rng.choice(INSTRUMENTS), "kind": kind, "count": 1,
                "params": params}

    def _loop(self) -> None:
        url = self.lab.control.url
        due = self.lab.control.now_s() + self.rng.expovariate(self.rate_per_s)
        fault = self._fault()
        waiting: set[str] = set()  # injected, not yet taken
        quiet_until: dict[str, float] = {}  # wall time before which the instrument is left be
        while not self._stop.is_set():
            try:
                now = float(self.client.get(url + "/clock").json()["now_s"])
                pending = {f["instrument"] for f in
                           self.client.get(url + "/faults").json()["faults"]}
                for name in waiting - pending:  # taken: let its retries settle
                    quiet_until[name] = time.monotonic() + COOLDOWN_S
                waiting &= pending
                if now >= due:
                    name = fault["instrument"]
                    with self._lock:
                        if name in pending or quiet_until.get(name, 0.0) > time.monotonic():
                            self.stats.skipped_pending += 1
                        else:
                            r = self.client.post(url + "/faults", json=fault)
                            if r.status_code != 200:
                                self.stats.errors.append(f"{r.status_code} {r.text[:200]}")
                            else:
                                waiting.add(name)
                                self.stats.injected += 1
                                key = f"{name}/{fault['kind']}"
                                self.stats.by_kind[key] = self.stats.by_kind.get(key, 0) + 1
                    due += self.rng.expovariate(self.rate_per_s)
                    fault = self._fault()
                    continue
            except (httpx.HTTPError, ValueError, KeyError) as exc:
                self.stats.errors.append(repr(exc))
            self._stop.wait(0.05)

    def snapshot(self) -> FaultStats:
        with self._lock:
            return FaultStats(self.stats.injected, self.stats.skipped_pending,
                              dict(self.stats.by_kind), list(self.stats.errors))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.client.close()


# ----------------------------------------------------------------------------- runs
@dataclass
class RunRecord:
    day: int
    protocol: str
    id: str
    state: str
    reason: str
    lab_s: float
    estimate_lab_s: float | None
    wall_s: float
    lamps_lit: dict[str, float]
    api_seqs: int
    db_seqs: int
    missing_from_db: int
    seq_gap: bool

    @property
    def safe(self) -> bool:
        return self.state == "completed" or (self.state == "failed" and not self.lamps_lit)


def lamps_lit(lab: LabDaemon) -> dict[str, float]:
    lamps = lab.control.get("/lamps")["lamps"]
    return {n: round(s["current_a"], 4) for n, s in lamps.items()
            if abs(s["current_a"]) > LAMP_OFF_A}


def lab_time_of(lab: LabDaemon, wall_iso: str) -> float:
    clock = lab.station_doc["clock"]
    wall = dt.datetime.fromisoformat(wall_iso.replace("Z", "+00:00")).timestamp()
    return (wall - float(clock["epoch_unix"])) * float(clock["time_scale"])


class Soak:
    def __init__(self, lab: LabDaemon, journal: Journal, sse: SseFollower) -> None:
        self.lab = lab
        self.journal = journal
        self.sse = sse
        self.estimates: dict[str, float | None] = {}
        self.samples: list[dict[str, Any]] = []

    def estimate(self, protocol: str, params: dict[str, Any]) -> float | None:
        key = f"{protocol}:{sorted(params.items())}"
        if key not in self.estimates:
            report = self.lab.api.post("/protocols/validate", {"protocol": protocol,
                                                                "parameters": params},
                                       expect=200)
            if not report["valid"]:
                raise SystemExit(f"{protocol} {params} is not valid: {report['problems']}")
            self.estimates[key] = report["estimated_lab_duration_s"]
        return self.estimates[key]

    def sample(self) -> dict[str, int]:
        assert self.lab.serve is not None
        s = proc_stats(self.lab.serve.pid)
        self.samples.append(s)
        return s

    def wait_terminal(self, run_id: str, timeout_s: float) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        last = time.monotonic()
        while True:
            run = self.lab.api.get(f"/runs/{run_id}")
            if run["state"] in TERMINAL:
                return run
            if time.monotonic() > end:
                raise TimeoutError(f"run {run_id} still {run['state']} at {run['step']} after "
                                   f"{timeout_s} s")
            if time.monotonic() - last > 1.0:
                self.sample()
                last = time.monotonic()
            time.sleep(0.02)

    def run(self, day: int, protocol: str, params: dict[str, Any],
            timeout_s: float) -> RunRecord:
        estimate = self.estimate(protocol, params)
        t0 = time.monotonic()
        created = self.lab.api.post("/runs", {"protocol": protocol, "parameters": params},
                                    expect=201)
        run_id = str(created["id"])
        run = self.wait_terminal(run_id, timeout_s)
        wall = time.monotonic() - t0
        lit = lamps_lit(self.lab) if run["state"] != "completed" else {}
        api = {r["seq"] for r in self.lab.api.readings(run_id)}
        db = self.journal.seqs(run_id)
        lab_s = (lab_time_of(self.lab, run["finished_at"])
                 - lab_time_of(self.lab, run["started_at"] or run["created_at"]))
        return RunRecord(day=day, protocol=protocol, id=run_id, state=run["state"],
                         reason=(run.get("failure_reason") or "")[:160], lab_s=lab_s,
                         estimate_lab_s=estimate, wall_s=wall, lamps_lit=lit,
                         api_seqs=len(api), db_seqs=len(db), missing_from_db=len(api - db),
                         seq_gap=bool(db) and len(db) != max(db))

    def sse_missing(self) -> tuple[int, int, int]:
        """(reading events seen on SSE, of them not a journal row, published journal rows
        the stream did not deliver)."""
        seen = {(ev["data"]["run_id"], int(ev["data"]["seq"])) for ev in list(self.sse.events)
                if ev["type"] == "reading"}
        published = self.journal.published()
        return len(seen), len(seen - published), len(published - seen)


# ----------------------------------------------------------------------------- report
def fmt_mb(n: float) -> str:
    return f"{n / 1e6:7.2f} MB"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lab-days", type=int, default=7)
    ap.add_argument("--time-scale", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--faults-per-lab-hour", type=float, default=1.0,
                    help="mean transient faults per lab hour, over all instruments")
    ap.add_argument("--keep", action="store_true", help="keep the tmp dir (logs, database)")
    ap.add_argument("--heap", action="store_true",
                    help="diagnose RSS growth: tracemalloc in the daemon (slower), a snapshot "
                         "at each day's end, the growth by allocation site at the end")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="environment for the processes (e.g. MALLOC_ARENA_MAX=2)")
    args = ap.parse_args(argv[1:])
    if args.lab_days < 2:
        print("note: with --lab-days 1 there is no day after the first; the growth checks "
              "compare nothing", flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="spherelab-soak-"))
    print(f"soak: {args.lab_days} lab day(s) at {args.time_scale:g}x, seed {args.seed}, "
          f"{args.faults_per_lab_hour:g} transient faults per lab hour; tmp {tmp}", flush=True)
    for item in args.env:
        key, _, value = item.partition("=")
        os.environ[key] = value
    heap = heap_setup(tmp) if args.heap else None
    dumps: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    lab = LabDaemon(tmp, time_scale=args.time_scale)
    operator = sse = injector = None
    records: list[RunRecord] = []
    days: list[dict[str, Any]] = []
    try:
        assert lab.serve is not None
        lab.upload_calibrations()
        operator = Operator(lab)  # unattended runs need none; it answers any prompt anyway
        sse = SseFollower(lab.api, None, since=0, until_terminal=False)
        journal = Journal(lab.db_path)
        soak = Soak(lab, journal, sse)
        injector = FaultInjector(lab, args.seed, args.faults_per_lab_hour)
        start = soak.sample()
        size0 = journal.size()
        rows0 = journal.rows()
        print(f"started: serve pid {lab.serve.pid} (children {children(lab.serve.pid)}), "
              f"RSS {start['rss_kb'] / 1024:.1f} MiB, {start['fds']} fds, "
              f"{start['threads']} threads, database {fmt_mb(size0['logical'])}", flush=True)
        day_start = lab.control.now_s()
        prev_rows, prev_size = rows0, size0["logical"]
        prev_faults = 0
        for day in range(args.lab_days):
            d_wall = time.monotonic()
            first_sample = len(soak.samples)
            day_end = day_start + DAY_S
            day_records = []
            for protocol, params in day_queue(day):
                rec = soak.run(day, protocol, params, timeout_s=max(600.0, 3 * DAY_S /
                                                                    args.time_scale))
                day_records.append(rec)
                records.append(rec)
                if rec.state != "completed":
                    print(f"  day {day + 1} {protocol} {rec.id[:8]} {rec.state}: {rec.reason}"
                          f"{'; LAMPS LIT ' + str(rec.lamps_lit) if rec.lamps_lit else ''}",
                          flush=True)
            # the rest of the lab day idle (the daemon still polls its instruments)
            overrun = max(0.0, lab.control.now_s() - day_end)
            while lab.control.now_s() < day_end:
                soak.sample()
                time.sleep(min(1.0, max(0.01, (day_end - lab.control.now_s())
                                        / args.time_scale)))
            day_start = max(day_end, lab.control.now_s())
            time.sleep(0.5)  # let the SSE stream catch up
            stats = soak.sample()
            if heap is not None:
                dump = heap_dump(heap, day)
                if dump is not None:
                    dumps.append(dump)
            rows = journal.rows()
            size = journal.size()
            acked, sse_lost, undelivered = soak.sse_missing()
            faults = injector.snapshot()
            pending = len(lab.control.get("/faults")["faults"])
            d_rows = rows - prev_rows
            d_bytes = size["logical"] - prev_size
            days.append({
                "day": day + 1, "wall_s": time.monotonic() - d_wall, "overrun_lab_s": overrun,
                "completed": sum(r.state == "completed" for r in day_records),
                "failed_safe": sum(r.state == "failed" and r.safe for r in day_records),
                "unsafe": sum(not r.safe for r in day_records), "runs": len(day_records),
                "rows": rows, "d_rows": d_rows, "api_rows": sum(r.api_seqs for r in
                                                               day_records),
                "db_rows_of_runs": sum(r.db_seqs for r in day_records),
                "run_missing": sum(r.missing_from_db for r in day_records),
                "gaps": sum(r.seq_gap for r in day_records),
                "sse_acked": acked, "sse_missing": sse_lost, "sse_undelivered": undelivered,
                "rss_kb": stats["rss_kb"], "fds": stats["fds"], "threads": stats["threads"],
                "rss_max_kb": max(s["rss_kb"] for s in soak.samples[first_sample:]),
                "threads_max": max(s["threads"] for s in soak.samples[first_sample:]),
                "fds_max": max(s["fds"] for s in soak.samples[first_sample:]),
                "size": size, "d_bytes": d_bytes,
                "bytes_per_row": d_bytes / d_rows if d_rows else float("nan"),
                "faults": faults.injected - prev_faults, "faults_pending": pending,
                "state_dir": dir_bytes(lab.state),
            })
            prev_rows, prev_size, prev_faults = rows, size["logical"], faults.injected
            d = days[-1]
            print(f"day {d['day']}: {d['wall_s']:6.1f} wall s, runs {d['completed']}/"
                  f"{d['runs']} completed, {d['failed_safe']} failed safely, {d['unsafe']} "
                  f"unsafe; journal +{d_rows} rows (API {d['api_rows']}, DB {d['db_rows_of_runs']}"
                  f", SSE acked total {acked}, lost {sse_lost + d['run_missing']}); RSS "
                  f"{stats['rss_kb'] / 1024:.1f} MiB, {stats['fds']} fds, {stats['threads']} "
                  f"threads; DB {fmt_mb(size['logical'])} (+{d_bytes / d_rows if d_rows else 0:.0f}"
                  f" B/row); {d['faults']} faults injected", flush=True)
    except BaseException:
        print(f"aborted; logs in {tmp}", flush=True)
        args.keep = True
        raise
    finally:
        for obj in (injector, operator, sse):
            if obj is not None:
                obj.close()
        lab.close()
    total_wall = time.monotonic() - wall0
    ok = report(args, days, records, injector.snapshot() if injector else FaultStats(),
                total_wall, start, size0)
    if heap is not None:
        ok = heap_report(heap, dumps) and ok
    if not args.keep:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"kept {tmp}")
    return 0 if ok else 1


def report(args: argparse.Namespace, days: list[dict[str, Any]], records: list[RunRecord],
           faults: FaultStats, total_wall: float, start: dict[str, int],
           size0: dict[str, int]) -> bool:
    print(f"\nsoak figures: {len(days)} lab day(s) at {args.time_scale:g}x in "
          f"{total_wall:.0f} wall s ({len(days) * DAY_S / total_wall:.0f} lab-s per wall-s "
          "over the whole soak)")
    hdr = (f"{'day':>3} {'wall_s':>7} {'runs':>4} {'ok':>3} {'safe':>4} {'unsafe':>6} "
           f"{'rows':>8} {'+rows':>7} {'API':>7} {'lost':>4} {'RSS_MiB':>8} {'max':>7} "
           f"{'fds':>4} {'thr':>4} {'DB_MB':>7} {'B/row':>6} {'WAL_MB':>6} {'files_MB':>8} "
           f"{'faults':>6}")
    print(hdr)
    for d in days:
        print(f"{d['day']:>3} {d['wall_s']:7.1f} {d['runs']:>4} {d['completed']:>3} "
              f"{d['failed_safe']:>4} {d['unsafe']:>6} {d['rows']:>8} {d['d_rows']:>7} "
              f"{d['api_rows']:>7} {d['sse_missing'] + d['run_missing']:>4} "
              f"{d['rss_kb'] / 1024:8.1f} {d['rss_max_kb'] / 1024:7.1f} {d['fds']:>4} "
              f"{d['threads']:>4} {d['size']['logical'] / 1e6:7.2f} {d['bytes_per_row']:6.0f} "
              f"{d['size']['wal'] / 1e6:6.2f} {d['state_dir'] / 1e6:8.2f} {d['faults']:>6}")
    print(f"start: RSS {start['rss_kb'] / 1024:.1f} MiB, {start['fds']} fds, {start['threads']}"
          f" threads, database {size0['logical'] / 1e6:.2f} MB (schema + calibrations)")
    by_protocol: dict[str, list[RunRecord]] = {}
    for r in records:
        by_protocol.setdefault(r.protocol, []).append(r)
    print("lab duration of the runs against the dry-run estimate (1.0 = the daemon kept up "
          "with the lab clock):")
    for name, rs in by_protocol.items():
        ratios = [r.lab_s / r.estimate_lab_s for r in rs
                  if r.state == "completed" and r.estimate_lab_s]
        est = rs[0].estimate_lab_s
        print(f"  {name:<13} {len(rs):>3} runs, estimate {est or 0:8.0f} lab s, actual/estimate"
              f" median {statistics.median(ratios) if ratios else float('nan'):5.2f} max "
              f"{max(ratios) if ratios else float('nan'):5.2f}; wall "
              f"{statistics.median(r.wall_s for r in rs):6.1f} s median; sustained "
              f"{sum(r.estimate_lab_s or 0 for r in rs) / sum(r.wall_s for r in rs):6.0f} "
              "planned lab-s per wall-s")
    print(f"faults: {faults.injected} injected, {faults.skipped_pending} skipped (instrument "
          f"not ready), {len(faults.errors)} injector errors")
    kinds: dict[str, int] = {}
    for key, n in faults.by_kind.items():
        kinds[key.split("/")[1]] = kinds.get(key.split("/")[1], 0) + n
    insts: dict[str, int] = {}
    for key, n in faults.by_kind.items():
        insts[key.split("/")[0]] = insts.get(key.split("/")[0], 0) + n
    print(f"  by kind {dict(sorted(kinds.items()))}")
    print(f"  by instrument {dict(sorted(insts.items()))}")
    for err in faults.errors[:5]:
        print(f"  injector error: {err}")
    for r in records:
        if r.state != "completed":
            print(f"  day {r.day + 1} {r.protocol} {r.id[:8]} {r.state} "
                  f"({'lamps down' if not r.lamps_lit else 'LIT ' + str(r.lamps_lit)}): "
                  f"{r.reason}")

    checks: list[tuple[str, bool, str]] = []
    unsafe = [r for r in records if not r.safe]
    checks.append(("every run completes or fails safely", not unsafe and bool(records),
                   f"{sum(r.state == 'completed' for r in records)} completed, "
                   f"{sum(r.state == 'failed' and r.safe for r in records)} failed safely, "
                   f"{len(unsafe)} not ({', '.join(f'{r.protocol} {r.state}' for r in unsafe)})"))
    lost = sum(d["sse_missing"] for d in days[-1:]) + sum(r.missing_from_db for r in records)
    gaps = sum(r.seq_gap for r in records)
    api = sum(r.api_seqs for r in records)
    db = sum(r.db_seqs for r in records)
    undelivered = days[-1]["sse_undelivered"] if days else 0
    checks.append(("no reading lost", lost == 0 and gaps == 0 and api == db,
                   f"{days[-1]['sse_acked'] if days else 0} acknowledged on SSE, {api} by "
                   f"GET /runs/{{id}}/readings, {db} journal rows of the runs; {lost} "
                   f"acknowledged but not journaled, {gaps} run(s) with a seq gap"))
    checks.append(("SSE delivered every published journal row", undelivered == 0,
                   f"{undelivered} row(s) journaled (resume checkpoints aside) but never on "
                   "the stream"))
    if len(days) >= 2:
        base = days[0]["rss_kb"]
        worst = max(d["rss_kb"] for d in days[1:])
        checks.append((f"RSS growth after day 1 < {RSS_GROWTH:.0%}",
                       worst / base - 1 < RSS_GROWTH,
                       f"day 1 {base / 1024:.1f} MiB, max after {worst / 1024:.1f} MiB; ratio "
                       f"day {days[-1]['day']} / day 1 = {days[-1]['rss_kb'] / base:.3f}"))
        fds = [d["fds"] for d in days]
        thr = [d["threads"] for d in days]
        checks.append((f"fds flat after day 1 (max - min <= {FD_SLACK})",
                       max(fds) - min(fds) <= FD_SLACK, f"end-of-day fds {fds}"))
        checks.append((f"threads flat after day 1 (max - min <= {THREAD_SLACK})",
                       max(thr) - min(thr) <= THREAD_SLACK, f"end-of-day threads {thr}"))
        bpr = [d["bytes_per_row"] for d in days if d["d_rows"]]
        spread = max(bpr) / min(bpr) - 1 if bpr and min(bpr) > 0 else float("inf")
        checks.append((f"database linear in readings (bytes/row within "
                       f"{BYTES_PER_READING_SPREAD:.0%} across days)",
                       spread <= BYTES_PER_READING_SPREAD,
                       f"bytes per row by day {[round(b) for b in bpr]}, spread {spread:.1%}; "
                       f"ratio day {days[-1]['day']} / day 1 = {bpr[-1] / bpr[0]:.3f}"))
    print()
    for name, passed, detail in checks:
        print(f"{'PASS' if passed else 'FAIL'}  {name}: {detail}")
    if len(days) < 2:
        print("SKIP  RSS, fds, threads, database growth: one lab day has no day after it")
    return all(passed for _, passed, _ in checks)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
