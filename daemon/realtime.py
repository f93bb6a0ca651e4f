"""Real-time sampling: the sequencer's acquisition and journal append under SCHED_FIFO
(decision 0019).

A :class:`RealTime` belongs to one sequencer.  ``section()`` runs the calling thread under
``SCHED_FIFO`` at the configured priority for the block (the sequencer wraps its sampling
steps in it); ``normal()`` runs a block under ``SCHED_OTHER`` again inside a section (the
analysis a sampling step does, file writes, waits on the operator or on another writer of the
database).  An instrument call made from a real-time section runs on the instrument's worker
thread at the same priority for that call (:func:`lent`), since the worker does the
acquisition's I/O.  Outside a section nothing changes: the API, the analysis steps and every
other thread stay on the normal scheduler.

The policy is set per thread (``os.sched_setscheduler`` on the thread's native id) with
``SCHED_RESET_ON_FORK``, so a thread or process started from a real-time section starts
normal.  Whether the process may use the policy (root, ``CAP_SYS_NICE``, or ``RLIMIT_RTPRIO``
— the unit's ``LimitRTPRIO=``) is found out once at start-up (:meth:`RealTime.start`), on a
thread of its own; if not, one warning says what to set and the daemon samples normally.

A runaway is bounded: ``RLIMIT_RTTIME`` (the unit's ``LimitRTTIME=``; set here when nothing
else set it) sends ``SIGXCPU`` once a real-time thread has used that much CPU without
blocking, and the handler puts every real-time thread back on the normal scheduler for the
rest of the process's life (its hard limit, if any, is the kernel's ``SIGKILL``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import resource
import signal
import threading
from collections.abc import Iterator
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_PRIORITY = 10
# RLIMIT_RTTIME soft limit the daemon sets when the service gives none: a sampling section
# blocks (instrument I/O, fsync, sleeps) every few milliseconds; 200 ms of CPU without a
# blocking call is a runaway
DEFAULT_RTTIME_US = 200_000
_FIFO = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
# an unprivileged thread may not clear the reset-on-fork flag once set: it keeps it
_OTHER = os.SCHED_OTHER | os.SCHED_RESET_ON_FORK
_POLICY_MASK = ~os.SCHED_RESET_ON_FORK

_tls = threading.local()  # the calling thread's section state (see _State)


def max_priority() -> int:
    return os.sched_get_priority_max(os.SCHED_FIFO)


def fifo_refused(priority: int) -> OSError | None:
    """Try SCHED_FIFO at ``priority`` on a short-lived probe thread (so no thread of the
    caller's changes policy): None if the kernel allows it, else its refusal."""
    refused: list[OSError] = []

    def probe() -> None:
        me = threading.get_native_id()
        try:
            os.sched_setscheduler(me, _FIFO, os.sched_param(priority))
        except OSError as exc:
            refused.append(exc)
            return
        os.sched_setscheduler(me, _OTHER, os.sched_param(0))

    t = threading.Thread(target=probe, name="realtime-probe")
    t.start()
    t.join()
    return refused[0] if refused else None


def policy_of(native_id: int) -> int:
    """The scheduling policy of a thread (its native id), without the reset-on-fork flag."""
    return os.sched_getscheduler(native_id) & _POLICY_MASK


class _State:
    """One thread's view: the RealTime whose section it is in, how deep, how many ``normal``
    blocks inside, and whether it runs under SCHED_FIFO now."""

    __slots__ = ("depth", "native_id", "normal", "owner", "rt")

    def __init__(self) -> None:
        self.owner: RealTime | None = None
        self.depth = 0
        self.normal = 0
        self.rt = False
        self.native_id = threading.get_native_id()


def _state() -> _State:
    st: _State | None = getattr(_tls, "state", None)
    if st is None:
        st = _tls.state = _State()
    return st


class RealTime:
    """SCHED_FIFO at ``priority`` for the sequencer's sampling sections; 0 is off."""

    def __init__(self, priority: int = 0) -> None:
        priority = int(priority)
        if not 0 <= priority <= max_priority():
            raise ValueError(f"realtime_priority {priority}: give 1…{max_priority()} "
                             "(SCHED_FIFO), or 0 to sample under the normal scheduler")
        self.priority = priority
        self.available = False  # known after start()
        self.problem: str | None = None  # why not, when asked for and refused
        self.tripped = False  # a runaway used up RLIMIT_RTTIME (its threads demoted): off for good
        self._lock = threading.Lock()
        self._running: dict[int, int] = {}  # native id -> sections holding it real-time

    # ------------------------------------------------------------------ start-up
    def start(self) -> bool:
        """Find out (once, on a probe thread) whether this process may run threads under
        SCHED_FIFO at the priority; if not, warn once with what to set.  Bound runaways:
        RLIMIT_RTTIME, and a SIGXCPU handler (from the main thread)."""
        if self.priority == 0:
            log.info("real-time sampling is off (realtime_priority = 0)")
            return False
        refused = fifo_refused(self.priority)
        if refused is not None:
            self.problem = self._why(refused)
            log.warning("real-time sampling is off: %s; the sequencer samples under the normal "
                        "scheduler. To switch it off without this warning: [station] "
                        "realtime_priority = 0 (or serve --realtime-priority 0)", self.problem)
            return False
        self.available = True
        self._bound_runaway()
        log.info("real-time sampling: the sequencer's acquisition and journal append run "
                 "SCHED_FIFO %d (RLIMIT_RTTIME %s)", self.priority, _rttime_text())
        return True

    def _why(self, exc: OSError) -> str:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        asked = f"SCHED_FIFO priority {self.priority} was refused ({os.strerror(exc.errno or 0)})"
        if exc.errno != errno.EPERM:
            return asked
        if soft != resource.RLIM_INFINITY and soft < self.priority:
            return (f"{asked}: RLIMIT_RTPRIO is {soft}; give the service LimitRTPRIO="
                    f"{self.priority} (the shipped systemd unit does), or the user an rtprio "
                    f"of {self.priority} (limits.conf), or lower realtime_priority to {soft}"
                    if soft else
                    f"{asked}: RLIMIT_RTPRIO is 0; give the service LimitRTPRIO="
                    f"{self.priority} (the shipped systemd unit does) or the user an rtprio of "
                    f"{self.priority} (limits.conf)")
        return (f"{asked} although RLIMIT_RTPRIO allows it: the service's RestrictRealtime=yes "
                "or a SystemCallFilter= without sched_setscheduler refuses it (the shipped unit "
                "has neither), or a control group without real-time runtime "
                "(CONFIG_RT_GROUP_SCHED)")

    def _bound_runaway(self) -> None:
        soft, hard = resource.getrlimit(resource.RLIMIT_RTTIME)
        if soft == resource.RLIM_INFINITY:
            new = DEFAULT_RTTIME_US if hard == resource.RLIM_INFINITY else min(
                DEFAULT_RTTIME_US, hard)
            try:
                resource.setrlimit(resource.RLIMIT_RTTIME, (new, hard))
            except (OSError, ValueError) as exc:
                log.warning("real-time sections are not bounded: setting RLIMIT_RTTIME "
                            "failed (%s); give the service LimitRTTIME=", exc)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGXCPU, self._runaway)
        else:
            log.warning("real-time sampling: not started from the main thread, so SIGXCPU "
                        "(RLIMIT_RTTIME) keeps its default action and ends the process")

    def _runaway(self, signum: int, frame: object) -> None:
        """SIGXCPU: a real-time thread ran RLIMIT_RTTIME of CPU without blocking.  Python runs
        this on the main thread, between its bytecodes: the daemon's main thread runs the event
        loop, which wakes on the signal (a main thread asleep in one long wait would delay it;
        the hard limit's SIGKILL is the backstop)."""
        self.available = False  # no section promotes a thread from here on
        with self._lock:
            threads = list(self._running)
        for tid in threads:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, _OTHER, os.sched_param(0))
        # only now: whoever sees ``tripped`` finds every thread back on the normal scheduler
        # (set first, the spinning thread saw it and read its policy before the demotion)
        self.tripped = True
        log.error("a real-time section used RLIMIT_RTTIME (%s) of CPU without blocking: "
                  "thread(s) %s put back on the normal scheduler, and real-time sampling is "
                  "off until the daemon restarts; this is a bug, report it with the log",
                  _rttime_text(), ", ".join(map(str, threads)) or "none")

    # ------------------------------------------------------------------ sections
    @property
    def enabled(self) -> bool:
        return self.available and not self.tripped

    def in_section(self) -> bool:
        """Whether the calling thread runs real-time for this object now."""
        st = _state()
        return st.owner is self and st.rt

    @contextlib.contextmanager
    def section(self) -> Iterator[None]:
        """The calling thread under SCHED_FIFO for the block (nested: the outermost counts)."""
        st = _state()
        if st.owner is not None and st.owner is not self:
            yield  # another sequencer's section on this thread: leave it alone
            return
        st.owner = self
        st.depth += 1
        try:
            self._apply(st)
            yield
        finally:
            st.depth -= 1
            if st.depth == 0:
                self._apply(st)
                st.owner = None

    @contextlib.contextmanager
    def normal(self) -> Iterator[None]:
        """The calling thread under the normal scheduler for the block, inside a section
        (analysis, file writes, waits for a person or another writer); no-op outside one."""
        st = _state()
        if st.owner is not self:
            yield
            return
        st.normal += 1
        try:
            self._apply(st)
            yield
        finally:
            st.normal -= 1
            self._apply(st)

    def _apply(self, st: _State) -> None:
        want = self.enabled and st.depth > 0 and st.normal == 0
        if want == st.rt:
            return
        try:
            if want:
                os.sched_setscheduler(st.native_id, _FIFO, os.sched_param(self.priority))
            else:
                os.sched_setscheduler(st.native_id, _OTHER, os.sched_param(0))
        except OSError as exc:  # a limit lowered since start-up: sample normally from here
            if want:
                self.available = False
                self.problem = self._why(exc)
                log.warning("real-time sampling is off from now: %s", self.problem)
                return
            raise
        st.rt = want
        with self._lock:
            if want:
                self._running[st.native_id] = self._running.get(st.native_id, 0) + 1
            elif self._running.get(st.native_id, 0) <= 1:
                self._running.pop(st.native_id, None)
            else:
                self._running[st.native_id] -= 1

    @contextlib.contextmanager
    def writing(self, store: Any) -> Iterator[None]:
        """Around a journal append: if another writer holds the store's write lock now, the
        append (which waits for it) runs under the normal scheduler, so a real-time thread
        never queues behind a long write; else as it is (real-time in a section)."""
        if self.in_section() and store.write_lock_held():
            with self.normal():
                yield
        else:
            yield

    # ------------------------------------------------------------------ lending
    @contextlib.contextmanager
    def lend(self, native_id: int) -> Iterator[None]:
        """Another thread (an instrument's worker) at this section's priority while the
        calling thread, in a real-time section, waits for it."""
        if native_id == _state().native_id or not (self.in_section() and self.enabled):
            yield
            return
        with self._lock:
            first = native_id not in self._running
            self._running[native_id] = self._running.get(native_id, 0) + 1
        lent = False
        if first:
            try:
                os.sched_setscheduler(native_id, _FIFO, os.sched_param(self.priority))
                lent = True
            except OSError:
                pass
        try:
            yield
        finally:
            with self._lock:
                left = self._running.get(native_id, 1) - 1
                if left <= 0:
                    self._running.pop(native_id, None)
                else:
                    self._running[native_id] = left
            if left <= 0 and (lent or not first):
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(native_id, _OTHER, os.sched_param(0))


def lent(native_id: int | None) -> contextlib.AbstractContextManager[None]:
    """For an instrument call from the calling thread: the worker ``native_id`` runs it at
    the calling thread's real-time priority if that thread is in a real-time section."""
    st: _State | None = getattr(_tls, "state", None)
    if native_id is None or st is None or st.owner is None or not st.rt:
        return contextlib.nullcontext()
    return st.owner.lend(native_id)


def _rttime_text() -> str:
    soft, hard = resource.getrlimit(resource.RLIMIT_RTTIME)

    def one(v: int) -> str:
        return "unlimited" if v == resource.RLIM_INFINITY else f"{v / 1000:g} ms"

    return f"{one(soft)} soft, {one(hard)} hard"


__all__ = ["DEFAULT_PRIORITY", "DEFAULT_RTTIME_US", "RealTime", "lent", "max_priority",
           "policy_of"]
