"""The sequencer: a queue of runs executed step by step against the station, with a durable
journal, checkpoints, pause/resume as states, abort, and restart reconciliation (decision 0006).

It implements the API's :class:`~spherelab.daemon.api.service.RunExecutor`: the service stores
every operator transition (pause, resume, abort, confirm) and tells the sequencer, which reads
the stored state at its checkpoints — the database, not memory, is the truth, so a restarted
daemon continues from what was committed.

Durability: every reading, step start/end, computed value and checkpoint goes through
``Store.append_reading`` / ``step_started`` / ``step_finished``, each committed (fsynced on
SQLite) before the next instrument action.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime as dt
import gc
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Any

from sqlalchemy.exc import SQLAlchemyError

from spherelab.drivers.errors import InstrumentError
from spherelab.drivers.lamp_controller import LampController, LampRecord, read_supply_retrying
from spherelab.protocols.catalogue import Catalogue, ValidationReport
from spherelab.protocols.context import (
    DefinitionError,
    RunAborted,
    StepContext,
    StepFailed,
    WatchRules,
)
from spherelab.protocols.loader import ProtocolDefinition, StepCall, load_definitions
from spherelab.protocols.steps import STEPS

from ..lamp_limits import merge_lamp_table
from ..realtime import RealTime
from ..storage import (
    IllegalTransition,
    IntegrityError,
    InvalidValue,
    LampHeld,
    NotFound,
    Store,
)
from . import progress as run_progress
from . import records as calibration_records
from .catalogue import dry_run, station_report

log = logging.getLogger(__name__)


def release_freed_memory() -> None:
    """Give the heap a finished run freed back to the operating system.

    A run peaks at a few hundred MiB (fisheye frames, look-up tables) and frees it all, but
    glibc keeps freed heap for reuse, so over an overnight queue the daemon's RSS ratchets up
    with every peak although nothing leaks (the week-long soak in bench/soak.py showed
    Python's own allocations flat while RSS grew by a third).  ``malloc_trim(0)`` returns it.
    Where there is no glibc this does nothing."""
    gc.collect()
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    trim = getattr(libc, "malloc_trim", None)
    if trim is not None:
        trim(0)

CHECKPOINT = "checkpoint"

# How long a thread may keep the interpreter while another waits for it.  CPython's 5 ms
# default is the floor of a woken sequencer thread's wait whenever the API's threads are busy
# in Python (a sample slot at 100 Hz is 10 ms); 1 ms keeps its samples on their slots at a
# small cost in hand-overs.  bench/bench_api.py measures the lateness.
SWITCH_INTERVAL_S = 0.001


def prefer_timely_threads() -> None:
    """Hand the interpreter over within :data:`SWITCH_INTERVAL_S` (process-wide; never
    lengthens an interval already shorter)."""
    if sys.getswitchinterval() > SWITCH_INTERVAL_S:
        sys.setswitchinterval(SWITCH_INTERVAL_S)


def storage_failed(exc: BaseException) -> bool:
    """A write the store could not make (disk full, database read-only or gone)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, SQLAlchemyError):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


class ShuttingDown(Exception):
    """The daemon is stopping: the run is left interrupted (resumable from its checkpoint)."""


def http_mounter(control_url: str, timeout_s: float = 10.0) -> Callable[[str | None], None]:
    """An unattended rig's mounter that is the virtual lab's control endpoint
    (``POST /mount {"object": NAME}``, what the station file's ``[simulator] control`` names)."""
    import json
    import urllib.error
    import urllib.request

    def mount(name: str | None) -> None:
        req = urllib.request.Request(control_url.rstrip("/") + "/mount",
                                     data=json.dumps({"object": name}).encode(),
                                     headers={"Content-Type": "application/json"},
                                     method="POST")
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as reply:
                got = json.loads(reply.read() or b"{}").get("mounted")
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode("utf-8", "replace")[:300]
            raise StepFailed(f"the mounter at {control_url} refused to mount {name!r} "
                             f"({exc.code}: {detail}); check the object's name") from None
        except OSError as exc:
            raise StepFailed(f"the mounter at {control_url} did not answer ({exc}); check "
                             "[simulator] control in the station file") from None
        if got != name:
            raise StepFailed(f"the mounter at {control_url} mounted {got!r}, not {name!r}")

    return mount


class Sequencer:
    """Runs queued runs one at a time on its own thread.

    ``mounter`` mounts objects on unattended rigs (runs with ``unattended = true``); by default
    the station's ``[simulator] control`` endpoint when it has one.  ``resume_policy`` (default
    the station's ``[watchers] resume_policy``, else "manual") says whether runs interrupted by
    a crash are queued again at start-up.  ``lamp_busy`` (default the station file's
    ``[station] lamp_busy``, else "wait") says what a run does when a standard lamp of the
    shared inventory is checked out by another station's run: wait in ``queued`` until it
    is free, or fail naming the holder ("refuse").  ``realtime_priority`` (``spherelab serve``
    passes ``[station] realtime_priority``, default 10; here 0, off) runs the steps that
    sample (``StepType.samples``) under SCHED_FIFO at that priority when the process may
    (decision 0019, ``daemon/realtime.py``); every other step, and a sampling step's
    ``ctx.computing()`` blocks, under the normal scheduler."""

    def __init__(
        self,
        station: Any,
        *,
        definitions: dict[str, ProtocolDefinition] | None = None,
        mounter: Callable[[str | None], None] | None = None,
        resume_policy: str | None = None,
        poll_s: float = 0.05,
        reconcile_on_attach: bool = True,
        lamp_busy: str | None = None,
        lamp_wait_s: float = 0.5,
        realtime_priority: int = 0,
    ) -> None:
        if resume_policy is None:
            resume_policy = str(
                (getattr(station, "watchers", None) or {}).get("resume_policy", "manual"))
        if mounter is None and getattr(station, "simulator_control", None):
            mounter = http_mounter(station.simulator_control)
        if resume_policy not in ("manual", "auto"):
            raise DefinitionError(
                f"resume_policy={resume_policy!r}; use 'manual' (an operator "
                "resumes interrupted runs) or 'auto'"
            )
        self.station = station
        self.definitions = definitions if definitions is not None else load_definitions()
        self.mounter = mounter
        self.resume_policy = resume_policy
        lamp_busy = lamp_busy or str(getattr(station, "lamp_busy", None) or "wait")
        if lamp_busy not in ("wait", "refuse"):
            raise DefinitionError(f"lamp_busy={lamp_busy!r}; use 'wait' or 'refuse'")
        self.lamp_busy = lamp_busy
        self.lamp_wait_s = lamp_wait_s
        try:
            self.realtime = RealTime(realtime_priority)
        except ValueError as exc:
            raise DefinitionError(str(exc)) from None
        self.poll_s = poll_s
        self.reconcile_on_attach = reconcile_on_attach
        self.store: Store | None = None
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._current: str | None = None
        self._contexts: dict[str, StepContext] = {}
        # run id -> (calls, their estimates, running index, lab time it started)
        self._progress: dict[str, tuple[list[StepCall], list[float], int, float]] = {}
        # told each change of that progress (run id, the entry or None when the run ends): the
        # daemon's API front computes the live figures in its own process (decision 0018)
        self.on_progress: Callable[[str, tuple[Any, ...] | None], None] | None = None
        self._wake = threading.Condition()
        self.reconciled: list[dict[str, Any]] = []
        self.stop_reason = "the daemon shut down"
        # told, in wall seconds, how much lamp ramping lies ahead (reconciliation at start-up,
        # the ramp-down at stop); the daemon extends systemd's start/stop timeout by it
        self.on_ramp: Callable[[float], None] | None = None
        # writes the store refused (disk full): kept in memory, in order, and retried with a
        # growing pause until they land; while any wait, /health says degraded with the reason
        self.storage_problem: str | None = None
        self.storage_retry_s = (0.2, 10.0)
        self._pending: list[tuple[str, Callable[[], Any]]] = []
        self._pending_lock = threading.Lock()
        self._flusher: threading.Thread | None = None
        self._flushed = threading.Condition(self._pending_lock)

    # --- RunExecutor ------------------------------------------------------------------------
    def attach(self, store: Store) -> None:
        self.store = store
        if self.reconcile_on_attach:
            self.reconcile()
        prefer_timely_threads()
        self.realtime.start()  # may it sample real-time? one warning if it may not
        self._thread = threading.Thread(target=self._loop, name="sequencer", daemon=True)
        self._thread.start()
        for run in store.list_runs(state="queued", limit=1000)[::-1]:
            self._queue.put(run["id"])

    def submitted(self, run_id: str) -> None:
        self._queue.put(run_id)

    def control(self, run_id: str, action: str, run: dict[str, Any]) -> None:
        ctx = self._contexts.get(run_id)
        if action == "abort" and ctx is not None:
            ctx.cancel.set()  # a ramp in progress stops and ramps down
        if action == "resume" and run.get("state") == "queued":
            self._queue.put(run_id)  # an interrupted run queued again
        with self._wake:
            self._wake.notify_all()

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def progress(self, run_id: str) -> dict[str, Any] | None:
        """The progress of a run this sequencer is executing (``progress.progress``, the
        running step's estimate less the lab time it has run), else None."""
        got = self._progress.get(run_id)
        if got is None:
            return None
        calls, estimates, index, started = got
        return run_progress.progress(calls, estimates, index,
                                     self.station.clock.now() - started)

    def _told_progress(self, run_id: str) -> None:
        if self.on_progress is not None:
            try:
                self.on_progress(run_id, self._progress.get(run_id))
            except Exception:  # the API's view, never the run's business
                log.exception("on_progress failed for run %s", run_id)

    @property
    def current(self) -> str | None:
        """The id of the run on the run thread (the station's heartbeat names it)."""
        return self._current

    def begin_shutdown(self, reason: str | None = None) -> None:
        """Stop taking work and wake the run: its waits and ramps end at once, its lamps go
        down at their rates and it is left interrupted.  Returns at once (signal handlers)."""
        if reason and not self._stop.is_set():
            self.stop_reason = reason
        self._stop.set()
        for ctx in list(self._contexts.values()):
            ctx.cancel.set()
        self._queue.put(None)
        with self._wake:
            self._wake.notify_all()

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """:meth:`begin_shutdown`, then wait for the run to ramp its lamps down — ``timeout_s``
        plus as long as the lit lamps' ramps take — and ramp down every supply still on (a
        lamp no run owns), so that the drivers can be closed after this returns."""
        self.begin_shutdown()
        start = time.monotonic()
        deadline = start + timeout_s
        # a ramp that makes no progress (a supply gone silent) must not hold the stop forever
        cap = start + timeout_s + 2.0 * self._ramp_ahead_s() + 30.0
        thread = self._thread
        while thread is not None and thread.is_alive():
            ahead = self._ramp_ahead_s()
            if ahead > 0:
                deadline = min(cap, max(deadline, time.monotonic() + ahead + 10.0))
                self._tell_ramp(ahead + 10.0)
            left = deadline - time.monotonic()
            if left <= 0:
                log.error("the run thread is still busy %.0f s into the stop; ramping the "
                          "supplies down from here", time.monotonic() - start)
                break
            thread.join(min(left, 2.0))
        if self.store is not None:
            self.ramp_down_supplies(keep={})
        if not self.wait_storage(min(timeout_s, 10.0)):
            with self._pending_lock:
                lost = [what for what, _ in self._pending]
            log.critical("stopping with %d write(s) the store still refuses, lost with this "
                         "process: %s", len(lost), "; ".join(lost))

    def _ramp_ahead_s(self) -> float:
        """Wall seconds the lit lamps of running runs need to ramp down (one after another)."""
        lab_s = 0.0
        for ctx in list(self._contexts.values()):
            for ctl in list(ctx.controllers.values()):
                if ctl.output_on:
                    lab_s += ctl.current_set_a / ctl.lamp.ramp_rate_a_per_s + ctl.step_interval_s
        return lab_s / float(getattr(self.station.clock, "time_scale", 1.0) or 1.0)

    def _tell_ramp(self, wall_s: float) -> None:
        if self.on_ramp is not None:
            try:
                self.on_ramp(wall_s)
            except Exception:
                log.exception("on_ramp hook failed")

    # --- storage that refuses writes --------------------------------------------------------
    def _durably(self, what: str, write: Callable[[], Any]) -> None:
        """Write now; if the store refuses (disk full), keep the write and retry it later —
        after every write kept before it, so the journal's order holds."""
        with self._pending_lock:
            queued = bool(self._pending)
        if not queued:
            try:
                write()
                return
            except Exception as exc:
                if not storage_failed(exc):
                    raise
                self._defer(what, write, exc)
                return
        self._defer(what, write, None)

    def _defer(self, what: str, write: Callable[[], Any], exc: BaseException | None) -> None:
        with self._pending_lock:
            self._pending.append((what, write))
            if exc is not None or self.storage_problem is None:
                self._note_problem(exc)
            if self._flusher is None or not self._flusher.is_alive():
                self._flusher = threading.Thread(target=self._flush, name="storage-retry",
                                                 daemon=True)
                self._flusher.start()
        log.error("storage refused %s; kept in memory and retried until it lands", what)

    def _note_problem(self, exc: BaseException | None) -> None:
        cause = "" if exc is None else f" ({type(exc).__name__}: {str(exc).splitlines()[0]})"
        first = self.storage_problem is None
        self.storage_problem = (f"storage refuses writes{cause or ''}; {len(self._pending)} "
                                "write(s) kept in memory and retried — free disk space or fix "
                                "the database")
        if first:
            log.critical("%s", self.storage_problem)

    def _flush(self) -> None:
        pause, ceiling = self.storage_retry_s
        while True:
            with self._pending_lock:
                if not self._pending:
                    self.storage_problem = None
                    self._flusher = None
                    self._flushed.notify_all()
                    log.warning("storage takes writes again; every kept write has landed")
                    return
                what, write = self._pending[0]
            try:
                write()
            except (IllegalTransition, NotFound) as exc:
                log.warning("kept write %s no longer applies (%s); dropped", what, exc)
            except Exception as exc:
                with self._pending_lock:
                    self._note_problem(exc if storage_failed(exc) else None)
                time.sleep(pause)
                pause = min(2 * pause, ceiling)
                continue
            with self._pending_lock:
                if self._pending and self._pending[0][1] is write:
                    self._pending.pop(0)

    def wait_storage(self, timeout_s: float) -> bool:
        """Wait until every kept write has landed (True) or ``timeout_s`` passed."""
        end = time.monotonic() + timeout_s
        with self._pending_lock:
            while self._pending:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._flushed.wait(min(left, 0.5))
        return True

    def _storage_alarm(self, run_id: str, exc: BaseException) -> None:
        message = (f"storage refused a write ({type(exc).__name__}: "
                   f"{str(exc).splitlines()[0]}); lamps ramped down, the run's end and the burn "
                   "hours are kept in memory until the store takes them")
        log.critical("run %s: %s", run_id, message)
        assert self.store is not None
        store = self.store
        self._durably(f"the storage alarm of run {run_id}", lambda: store.publish(
            "alarm", {"id": run_id, "kind": "storage", "message": message}, run_id=run_id))

    # --- dry run ------------------------------------------------------------------------------
    def validate(self, protocol: str, parameters: dict[str, Any]) -> ValidationReport:
        """Dry run before queueing: the definition's checks, then the station's (lamp limits
        and wiring, calibration records present, standard-lamp burn hours), and the estimated
        lab duration (``catalogue.dry_run``)."""
        records, expired = self._records_now()
        report = dry_run(Catalogue(self.definitions), self.station, self._lamp_table(), protocol,
                         parameters, calibrations=records)
        self._expired_problems(protocol, parameters, expired, report)
        return report

    def check_station(self, protocol: str, parameters: dict[str, Any]) -> ValidationReport:
        """The station's checks alone, for the run service, which has checked the definition
        (``catalogue.station_report``)."""
        definition = self.definitions.get(protocol)
        if definition is None:
            return Catalogue(self.definitions).check(protocol, parameters)  # unknown here
        records, expired = self._records_now()
        report = station_report(self.station, self._lamp_table(), definition, parameters,
                                calibrations=records)
        self._expired_problems(protocol, parameters, expired, report)
        return report

    def _records_now(self) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
        """The records a run starting now would use (docs/calibrations.md) and the store's
        expired ones, by slot — for the station's checks, which read only the standard lamps'
        certificates (the other slots stand as their kind)."""
        if self.store is None:
            return dict(self.station.calibrations), {}
        records, _, expired = calibration_records.resolve(
            self.store, self.station.calibrations, dt.datetime.now(dt.UTC),
            load=lambda slot: slot.startswith("standard_lamp."))
        return records, expired

    def _expired_problems(self, protocol: str, parameters: dict[str, Any],
                          expired: dict[str, dict[str, Any]], report: ValidationReport) -> None:
        definition = self.definitions.get(protocol)
        if definition is None or not expired or not isinstance(parameters, dict):
            return
        for message in calibration_records.expired_problems(
                expired, calibration_records.needed_slots(definition, parameters)):
            report.problem("calibrations", message)

    def _lamp_table(self) -> dict[str, dict[str, Any]]:
        # the station's [lamps] limits are ceilings an inventory record can only tighten
        inventory = self.store.list_lamps() if self.store is not None else []
        return merge_lamp_table(self.station.lamps, inventory, self.station.calibrations)

    # --- restart reconciliation ---------------------------------------------------------------
    def reconcile(self) -> list[dict[str, Any]]:
        """Start-up: every supply whose output is on (a crash left it so) is ramped down —
        unless ``resume_policy = "auto"`` and an in-flight run's checkpoint had that lamp lit:
        then it stays lit and the resumed run's lamp controller adopts it without a step.
        Runs still in flight become interrupted, and are queued again under "auto"."""
        assert self.store is not None
        keep: dict[str, str] = {}
        if self.resume_policy == "auto":
            for state in ("running", "paused", "awaiting_operator"):
                for run in self.store.list_runs(state=state, limit=1000):
                    lit = (self._last_checkpoint(run["id"]) or {}).get("state", {}).get("lit")
                    for channel in lit or {}:
                        keep[channel] = run["id"]
        done = self.ramp_down_supplies(keep=keep, lit=self._lit_at_checkpoints())
        interrupted = self.store.interrupt_unfinished(
            "the daemon stopped while the run was in flight; its journal keeps every reading")
        for rid in interrupted:
            self.store.append_reading(rid, kind="note", quantity="interrupted", value=None,
                                      extra={"reconciled": done})
            self.store.release_lamps(rid)  # checked out again when it resumes
            if self.resume_policy == "auto":
                self.store.transition(rid, "queued", expected_from=("interrupted",),
                                      reason="resumed automatically after restart")
        self.reconciled = done
        return done

    def ramp_down_supplies(self, keep: dict[str, str],
                           lit: dict[str, str] | None = None) -> list[dict[str, Any]]:
        """Every supply whose output is on, except those in ``keep`` (channel -> run that
        keeps it lit), is adopted where it is and ramped down at the rate of its lamp: the lamp
        a checkpoint says is lit on it (``lit``: channel -> lamp), else the slowest lamp the
        station wires to that channel."""
        clock = self.station.clock
        rates = self._channel_rates()
        scale = float(getattr(clock, "time_scale", 1.0) or 1.0)

        def one(name: str, supply: Any) -> dict[str, Any] | None:
            try:
                r = read_supply_retrying(supply)
            except InstrumentError as exc:
                return {"supply": name, "error": str(exc)}
            if not r.output_on:
                return None
            if name in keep:
                return {"supply": name, "kept_lit_a": r.current_set_a, "run": keep[name]}
            lamp = (lit or {}).get(name)
            rate, lamp = rates.get((name, lamp), rates.get((name, None), (0.1, None)))
            held = max(r.current_set_a, 1e-3)
            self._tell_ramp(held / rate / scale + 10.0)
            log.warning("%s is on at %g A: ramping it down at %g A/s (%s)", name,
                        r.current_set_a, rate, f"lamp {lamp!r}" if lamp else
                        "no lamp in [lamps] is wired to it; the fallback rate")
            record = LampRecord(name=f"{name}-reconcile", kind="dut", operating_current_a=held,
                                max_current_a=held * 1.01, ramp_rate_a_per_s=rate,
                                compliance_voltage_v=max(min(r.voltage_set_v,
                                                             supply.max_voltage_v), 0.1))
            ctl = LampController(supply, record, clock=clock, register_atexit=False)
            try:
                ctl.start()
                ctl.ramp_down()
            except InstrumentError as exc:
                return {"supply": name, "error": str(exc)}
            return {"supply": name, "ramped_down_from_a": r.current_set_a,
                    "ramp_rate_a_per_s": rate, "lamp": lamp}

        # every supply at once (each drives its own worker thread): a supply that does not
        # answer waits out its reconnect window beside the others, not before them, and the
        # lit ones ramp down side by side, each at its own lamp's rate
        supplies = [(name, inst.proxy) for name, inst in self.station.instruments.items()
                    if inst.kind == "supply"]
        if not supplies:
            return []
        with ThreadPoolExecutor(len(supplies), thread_name_prefix="ramp-down") as pool:
            futures = [pool.submit(one, *s) for s in supplies]
            # waited in slices: a stop signal the kernel hands to another thread is only run
            # (by the main thread, between bytecodes) once this thread wakes
            while wait(futures, timeout=0.5).not_done:
                pass
        outcomes = [f.result() for f in futures]
        return [o for o in outcomes if o is not None]

    def _channel_rates(self) -> dict[tuple[str, str | None], tuple[float, str | None]]:
        """(channel, lamp) -> (ramp rate, lamp) for every lamp of the station's [lamps] (and
        the inventory), and (channel, None) -> the slowest lamp wired to that channel.  The
        station's [lamps] is keyed by lamp name; a supply is found by the lamp's channel."""
        ctx = StepContext(instruments=None, clock=self.station.clock, parameters={}, state={},
                          calibrations=self._records_now()[0],
                          lamp_table=self._lamp_table(), journal=lambda *a, **k: 0,
                          operator=lambda p, m: None, pause_point=lambda: None,
                          alarm=lambda k, m, d: None)
        out: dict[tuple[str, str | None], tuple[float, str | None]] = {}
        for lamp in ctx.lamp_table:
            try:
                record, channel = ctx.lamp_record(lamp)
            except (DefinitionError, StepFailed, ValueError, KeyError, TypeError):
                continue  # not a lamp the station can light: no rate to learn from it
            rate = float(record.ramp_rate_a_per_s)
            if not rate > 0:
                continue
            out[(channel, lamp)] = (rate, lamp)
            slowest = out.get((channel, None))
            if slowest is None or rate < slowest[0]:
                out[(channel, None)] = (rate, lamp)
        return out

    def _lit_at_checkpoints(self) -> dict[str, str]:
        """channel -> lamp that the last checkpoint of an in-flight run had lit on it."""
        assert self.store is not None
        lit: dict[str, str] = {}
        for state in ("running", "paused", "awaiting_operator"):
            for run in self.store.list_runs(state=state, limit=1000):
                cp = (self._last_checkpoint(run["id"]) or {}).get("state", {}).get("lit") or {}
                for channel, entry in cp.items():
                    if isinstance(entry, dict) and entry.get("lamp"):
                        lit[channel] = str(entry["lamp"])
        return lit

    def _last_checkpoint(self, run_id: str) -> dict[str, Any] | None:
        assert self.store is not None
        last = None
        after = 0
        while True:
            rows = self.store.readings(run_id, after_seq=after, limit=1000, kind="note",
                                       quantity=CHECKPOINT)
            if not rows:
                return last
            last = rows[-1]["extra"]
            after = rows[-1]["seq"]

    # --- the run thread ---------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            run_id = self._queue.get()
            if run_id is None or self._stop.is_set():
                break
            while not self._stop.is_set() and not self.wait_storage(1.0):
                pass  # the store refuses writes: no new run until the kept ones have landed
            try:
                self._run(run_id)
            except Exception:  # never let one run kill the sequencer
                log.exception("run %s crashed the sequencer loop", run_id)

    def _state_of(self, run_id: str) -> str:
        assert self.store is not None
        return self.store.get_run(run_id)["state"]

    def _hold(self, run_id: str, until: Callable[[str], bool]) -> str:
        """Wait (wall time, polling the stored state) until ``until(state)``; aborted raises.
        Once it has to wait (paused, awaiting the operator) it does so under the normal
        scheduler, even inside a real-time sampling step."""
        with contextlib.ExitStack() as waiting:
            while True:
                if self._stop.is_set():
                    raise ShuttingDown()
                state = self._state_of(run_id)
                if state == "aborted":
                    raise RunAborted()
                if until(state):
                    return state
                if not waiting:
                    waiting.enter_context(self.realtime.normal())
                with self._wake:
                    self._wake.wait(self.poll_s)

    def _restore(self, run_id: str, calls: list[StepCall]) -> tuple[dict[str, Any], int]:
        """The last checkpoint's state and the index to continue from; a lamp lit at the
        checkpoint is dark now, so continue from the step that lit it (re-stabilising)."""
        assert self.store is not None
        last = None
        after = 0
        while True:
            rows = self.store.readings(
                run_id, after_seq=after, limit=1000, kind="note", quantity=CHECKPOINT
            )
            if not rows:
                break
            last = rows[-1]
            after = rows[-1]["seq"]
        if last is None:
            return {}, 0
        state = dict(last["extra"]["state"])
        index = int(last["extra"]["next_index"])
        lit = state.pop("lit", {}) or {}
        ids = {c.id: c.index for c in calls}
        starts = [ids[v["step"]] for v in lit.values() if v.get("step") in ids]
        if starts:
            index = min(index, *starts)
        return state, index

    def _run(self, run_id: str) -> None:
        store = self.store
        assert store is not None
        try:
            run = store.get_run(run_id)
        except NotFound:
            return
        if run["state"] != "queued":
            return
        definition = self.definitions.get(run["protocol"])
        if definition is None:
            store.transition(run_id, "failed", reason=f"unknown protocol {run['protocol']!r}")
            return
        try:
            params = definition.resolve_parameters(run["parameters"])
            calls = definition.expand(params)
        except DefinitionError as exc:
            store.transition(run_id, "failed", reason=str(exc))
            return
        state, start = self._restore(run_id, calls)
        try:
            records, used, fresh = self._run_records(run_id)
        except (NotFound, IntegrityError) as exc:  # a journaled record's bytes are gone
            store.transition(run_id, "failed", reason=str(exc), failure_reason=str(exc))
            return
        ctx = self._context(run_id, params, state, records)
        self._contexts[run_id] = ctx
        if not self._checkout_lamps(run_id, definition, params):
            self._contexts.pop(run_id, None)
            return
        self._current = run_id
        try:
            store.transition(
                run_id,
                "running",
                expected_from=("queued",),
                reason="resumed from checkpoint" if start else "started",
            )
        except IllegalTransition:
            self._contexts.pop(run_id, None)
            self._release_lamps(run_id)
            self._current = None
            return
        if fresh:
            try:
                calibration_records.journal(store, run_id, self.station.calibrations, used,
                                            fresh, self.station.clock.now())
            except InvalidValue as exc:
                self._contexts.pop(run_id, None)
                self._end(run_id, "failed", str(exc), None)
                return
        if start:
            store.append_reading(
                run_id,
                kind="note",
                quantity="resumed",
                value=float(start),
                extra={"from_step": calls[start].id if start < len(calls) else None},
            )
        state.setdefault("run_start_s", self.station.clock.now())
        estimates = run_progress.step_estimates(calls)
        call: StepCall | None = None
        try:
            for call in calls[start:]:
                self._pause_point(run_id)
                ctx.step_name = call.id
                now = self.station.clock.now()
                self._progress[run_id] = (calls, estimates, call.index, now)
                self._told_progress(run_id)
                store.step_started(
                    run_id,
                    call.index,
                    call.id,
                    lab_time_s=now,
                    detail=call.params,
                    progress=run_progress.progress(calls, estimates, call.index),
                )
                # a step that samples does so real-time when the daemon may (decision 0019);
                # the rest of this loop (bookkeeping, checkpoints, results) stays normal
                with (self.realtime.section() if STEPS[call.step].samples
                      else contextlib.nullcontext()):
                    STEPS[call.step].fn(ctx, **self._params(call))
                store.step_finished(
                    run_id, call.index, call.id, lab_time_s=self.station.clock.now()
                )
                self._checkpoint(run_id, ctx, call.index + 1)
            call = None
            self._pause_point(run_id)
            calibration_records.produced(store, run_id, records, ctx.calibrations,
                                         dt.datetime.now(dt.UTC))
            store.put_result(run_id, self._with_provenance(self._result(run, ctx), used, ctx))
            store.transition(run_id, "completed", reason="all steps done")
        except RunAborted:
            self._safe_down(ctx)
            store.append_reading(
                run_id,
                kind="note",
                quantity="aborted",
                value=None,
                extra={"step": call.id if call else None, "lamps": "ramped down"},
            )
        except ShuttingDown:
            self._safe_down(ctx)
            self._end(run_id, "interrupted", f"{self.stop_reason}; resume to continue", call)
        except Exception as exc:  # the run fails, with its reason; lamps always go down
            self._safe_down(ctx)
            if storage_failed(exc):
                # the journal cannot be written: the run stops where its journal ends, to be
                # resumed from its last checkpoint once the store takes writes again
                self._storage_alarm(run_id, exc)
                self._end(run_id, "interrupted", f"storage refused a write "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0]}); lamps ramped "
                          "down — free disk space, then resume to continue", call)
            elif self._stop.is_set() and self._state_of(run_id) != "aborted":
                # a ramp or wait cut short by the stop: the run did not fail, it was stopped
                self._end(run_id, "interrupted", f"{self.stop_reason} ({type(exc).__name__}: "
                          f"{exc}); resume to continue", call)
            elif self._state_of(run_id) == "aborted":
                store.append_reading(
                    run_id,
                    kind="note",
                    quantity="aborted",
                    value=None,
                    extra={"step": call.id if call else None},
                )
            else:
                log.warning("run %s failed: %s", run_id, exc)
                self._end(run_id, "failed", f"{type(exc).__name__}: {exc}", call)
        finally:
            self._contexts.pop(run_id, None)
            if self._progress.pop(run_id, None) is not None:
                self._told_progress(run_id)
            self._release_lamps(run_id)
            self._current = None
            release_freed_memory()

    # --- the shared lamp inventory ------------------------------------------------------------
    @staticmethod
    def _standard_lamps(definition: ProtocolDefinition, params: dict[str, Any]) -> list[str]:
        names = []
        for p in definition.parameters.values():
            value = params.get(p.name)
            if p.lamp_kind == "standard" and isinstance(value, str) and value not in names:
                names.append(value)
        return names

    def _checkout_lamps(self, run_id: str, definition: ProtocolDefinition,
                        params: dict[str, Any]) -> bool:
        """Check the run's standard lamps out of the shared inventory before it starts (a
        lamp only the station file knows is this station's alone).  One another station's run
        has: wait in ``queued`` (journaled, with the holder) until it is free — or, with
        ``lamp_busy = "refuse"``, fail naming the holder.  False: the run does not start."""
        store = self.store
        assert store is not None
        told: set[tuple[str, str | None]] = set()
        for lamp in self._standard_lamps(definition, params):
            while True:
                try:
                    store.checkout_lamp(lamp, run_id)
                    break
                except NotFound:
                    break
                except LampHeld as exc:
                    if self.lamp_busy == "refuse":
                        self._release_lamps(run_id)
                        store.transition(run_id, "failed", reason=str(exc),
                                         failure_reason=str(exc))
                        return False
                    if (lamp, exc.holder_run) not in told:
                        told.add((lamp, exc.holder_run))
                        log.info("run %s waits for lamp %s: %s", run_id, lamp, exc)
                        store.append_reading(
                            run_id, kind="note", quantity="lamp_wait", value=None,
                            extra={"lamp": lamp, "held_by_station": exc.holder_station,
                                   "held_by_run": exc.holder_run, "message": str(exc)})
                if self._stop.is_set() or self._state_of(run_id) != "queued":
                    self._release_lamps(run_id)  # stopped or aborted while waiting
                    return False
                with self._wake:
                    self._wake.wait(self.lamp_wait_s)
        return True

    def _release_lamps(self, run_id: str) -> None:
        store = self.store
        assert store is not None
        try:
            self._durably(f"the lamps of run {run_id} checked in",
                          lambda: store.release_lamps(run_id))
        except Exception:
            log.exception("checking the lamps of run %s in failed (a lapsed lease frees them)",
                          run_id)

    def _end(self, run_id: str, to: str, reason: str, call: StepCall | None) -> None:
        """The run's end state (and its failed step), kept and retried if the store refuses."""
        store = self.store
        assert store is not None
        if call is not None:
            lab_t = self.station.clock.now()

            def step() -> None:
                store.step_finished(run_id, call.index, call.id, status="failed",
                                    lab_time_s=lab_t, detail={"reason": reason})

            try:
                self._durably(f"the failed step of run {run_id}", step)
            except Exception:
                log.exception("could not journal the failed step")

        def end() -> None:
            try:
                store.transition(run_id, to, reason=reason, failure_reason=reason)
            except IllegalTransition:
                pass

        self._durably(f"run {run_id} -> {to}", end)

    def _safe_down(self, ctx: StepContext) -> None:
        ctx.cancel.clear()  # the ramp-down itself must not be cancelled
        for channel in list(ctx.controllers):
            try:
                ctx.extinguish(channel)
            except Exception:
                log.exception("ramping %s down failed", channel)

    @staticmethod
    def _params(call: StepCall) -> dict[str, Any]:
        st = STEPS[call.step]
        out = {k: v for k, v in st.params.items()}
        out.update(call.params)
        return out

    def _pause_point(self, run_id: str) -> None:
        """A checkpoint: hold while paused (lamps as they are), leave when aborted."""
        self._hold(run_id, lambda s: s not in ("paused",))

    def _checkpoint(self, run_id: str, ctx: StepContext, next_index: int) -> None:
        assert self.store is not None
        self.store.append_reading(
            run_id,
            kind="note",
            quantity=CHECKPOINT,
            value=float(next_index),
            lab_time_s=self.station.clock.now(),
            extra={"next_index": next_index, "state": ctx.state},
            publish=False,
        )

    def _run_records(self, run_id: str
                     ) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]],
                                dt.datetime | None]:
        """The run's records by slot, what they are, and the time they were resolved when
        that is now (a first start: journal them) — a resumed run reloads the journaled ones,
        not newer ones uploaded meanwhile."""
        assert self.store is not None
        used = calibration_records.journaled(self.store, run_id)
        if used is not None:
            return calibration_records.reload(self.store, used), used, None
        at = dt.datetime.now(dt.UTC)
        records, used, _ = calibration_records.resolve(self.store, self.station.calibrations,
                                                       at)
        return records, used, at

    @staticmethod
    def _with_provenance(result: dict[str, Any], used: dict[str, dict[str, Any]],
                         ctx: StepContext) -> dict[str, Any]:
        """Each DUT's result names the records it was computed with (``records.provenance``)."""
        for dut, entry in (result.get("duts") or {}).items():
            if isinstance(entry, dict):
                entry["provenance"] = calibration_records.provenance(
                    used, dut, ctx.state, ctx.calibrations, ctx.lamp_table)
        return result

    def _context(self, run_id: str, params: dict[str, Any], state: dict[str, Any],
                 calibrations: dict[str, dict[str, Any]] | None = None) -> StepContext:
        """A run's step context; ``calibrations`` its records (default: those a run starting
        now would use, unjournaled)."""
        store = self.store
        assert store is not None
        if calibrations is None:
            calibrations = calibration_records.resolve(store, self.station.calibrations,
                                                       dt.datetime.now(dt.UTC))[0]
        # the ceilings come from the station file and its own certificates, never a stored
        # record (docs/station-file.md: inventory and records can only tighten)
        lamp_table = merge_lamp_table(self.station.lamps, store.list_lamps(),
                                      self.station.calibrations)
        step_ref: dict[str, StepContext] = {}
        rt = self.realtime

        def journal(quantity: str, value: float | None, **kw: Any) -> int:
            ctx = step_ref["ctx"]

            def append() -> int:
                return store.append_reading(
                    run_id, quantity=quantity, value=value, step=ctx.step_name or None, **kw
                )

            # another writer has the database: wait for it as a normal thread (decision 0019)
            with rt.writing(store):
                return append()

        def operator(prompt: str, mount: str | None) -> None:
            with rt.normal():  # a person's answer is no sample slot
                ask(prompt, mount)

        def ask(prompt: str, mount: str | None) -> None:
            while True:
                self._pause_point(run_id)
                try:
                    store.transition(
                        run_id,
                        "awaiting_operator",
                        expected_from=("running",),
                        awaiting_prompt=prompt,
                        awaiting_mount=mount,
                        reason="operator step",
                    )
                    break
                except IllegalTransition:
                    continue  # paused meanwhile: hold, then ask again
            self._hold(run_id, lambda s: s == "running")

        def alarm(kind: str, message: str, data: dict[str, Any]) -> None:
            step = step_ref["ctx"].step_name or None

            def write() -> None:
                store.publish(
                    "alarm", {"id": run_id, "kind": kind, "message": message, **data},
                    run_id=run_id
                )
                store.append_reading(
                    run_id,
                    kind="note",
                    quantity=f"alarm.{kind}",
                    value=None,
                    step=step,
                    extra={"message": message, **data},
                )

            self._durably(f"alarm {kind} of run {run_id}", write)

        def burn_hours(lamp: str, hours: float) -> None:
            def write() -> None:
                try:
                    store.add_burn_hours(lamp, hours)
                except NotFound:
                    pass  # not in the inventory: the journal still has the lamp_ramp notes

            with rt.normal():
                self._durably(f"{hours:.6f} burn hours of lamp {lamp!r}", write)

        # files (hashed, written, read back) and stored records are no samples either
        def put_file(data: bytes, name: str, media_type: str) -> str:
            with rt.normal():
                return store.attach_file(run_id, data, name=name, media_type=media_type)

        def get_file(sha256: str) -> bytes:
            with rt.normal():
                return store.files.get(sha256)

        def calibration_record(cid: int) -> tuple[Any, bytes]:
            with rt.normal():
                return store.get_calibration(cid), store.calibration_payload(cid)

        rules = WatchRules.from_mapping(
            self.station.watchers, {k: params[k] for k in ("ambient_policy",) if k in params}
        )
        ctx = StepContext(
            instruments=self.station.interfaces(),
            clock=self.station.clock,
            parameters=params,
            state=state,
            calibrations=dict(calibrations),
            lamp_table=lamp_table,
            journal=journal,
            operator=operator,
            pause_point=lambda: self._pause_point(run_id),
            alarm=alarm,
            mounter=self.mounter,
            rules=rules,
            burn_hours=burn_hours,
            put_file=put_file,
            get_file=get_file,
            calibration_record=calibration_record,
            computing=rt.normal,
        )
        step_ref["ctx"] = ctx
        return ctx

    @staticmethod
    def _result(run: dict[str, Any], ctx: StepContext) -> dict[str, Any]:
        state = ctx.state
        out: dict[str, Any] = {"protocol": run["protocol"], "parameters": ctx.parameters}
        results = state.get("results") or {}
        if results:
            out["duts"] = results
        for key in ("calibration", "calibration_check", "series", "srdf_import", "flags"):
            if key in state:
                out[key] = state[key]
        out["finished_lab_time_s"] = ctx.clock.now()
        return out


def wait_for(
    store: Store, run_id: str, states: tuple[str, ...], timeout_s: float = 60.0
) -> dict[str, Any]:
    """Poll until the run reaches one of ``states`` (tests, CLI)."""
    end = time.monotonic() + timeout_s
    while True:
        run = store.get_run(run_id)
        if run["state"] in states:
            return run
        if time.monotonic() > end:
            raise TimeoutError(f"run {run_id} still {run['state']} after {timeout_s} s")
        time.sleep(0.02)
