"""Real-time sampling (daemon/realtime.py, decision 0019): sections really switch the thread's
kernel policy, the normal scheduler comes back for analysis, instrument workers are lent the
priority, a process that may not use SCHED_FIFO warns once and runs, and a runaway that uses up
RLIMIT_RTTIME is put back on the normal scheduler instead of killing the daemon.

The checks read the policy from the kernel (``sched_getscheduler`` on the thread's native id,
and ``/proc/self/task/TID/sched``), never from the object's own bookkeeping.  They need a
process allowed to use SCHED_FIFO (root here); the refused case runs a child as an
unprivileged user.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from spherelab.daemon import realtime
from spherelab.daemon.realtime import RealTime, lent, policy_of

ROOT = Path(__file__).resolve().parents[2]


def _may_fifo() -> bool:
    return realtime.fifo_refused(1) is None


needs_rt = pytest.mark.requires(None if _may_fifo() else
                                "this process may not use SCHED_FIFO (root or LimitRTPRIO=)")
needs_root = pytest.mark.requires(None if os.geteuid() == 0 else
                                  "needs root to run a child as an unprivileged user")


def _proc_policy(tid: int) -> int:
    """The policy as /proc shows it (a second witness beside sched_getscheduler)."""
    for line in Path(f"/proc/self/task/{tid}/sched").read_text().splitlines():
        if line.startswith("policy"):
            return int(line.split(":")[1])
    raise AssertionError("no policy line in /proc/self/task/TID/sched")


def _in_thread(fn):  # type: ignore[no-untyped-def]
    """Run fn on a fresh thread (the test's own thread keeps its policy) and return its result."""
    out: list[object] = []
    err: list[BaseException] = []

    def run() -> None:
        try:
            out.append(fn())
        except BaseException as exc:  # handed to the test
            err.append(exc)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if err:
        raise err[0]
    return out[0]


@needs_rt
def test_a_section_is_sched_fifo_and_normal_is_sched_other() -> None:
    rt = RealTime(7)
    assert rt.start()

    def body() -> dict[str, tuple[int, int, int]]:
        me = threading.get_native_id()
        seen = {"before": (policy_of(me), _proc_policy(me), os.sched_getparam(me).sched_priority)}
        with rt.section():
            seen["section"] = (policy_of(me), _proc_policy(me),
                               os.sched_getparam(me).sched_priority)
            with rt.normal():
                seen["computing"] = (policy_of(me), _proc_policy(me),
                                     os.sched_getparam(me).sched_priority)
            seen["section again"] = (policy_of(me), _proc_policy(me),
                                     os.sched_getparam(me).sched_priority)
        seen["after"] = (policy_of(me), _proc_policy(me), os.sched_getparam(me).sched_priority)
        return seen

    seen = _in_thread(body)
    fifo, other = (os.SCHED_FIFO, os.SCHED_FIFO, 7), (os.SCHED_OTHER, os.SCHED_OTHER, 0)
    assert seen == {"before": other, "section": fifo, "computing": other,
                    "section again": fifo, "after": other}


@needs_rt
def test_a_thread_started_from_a_section_starts_normal() -> None:
    rt = RealTime(5)
    assert rt.start()

    def body() -> int:
        with rt.section():
            child: list[int] = []
            t = threading.Thread(target=lambda: child.append(
                policy_of(threading.get_native_id())))
            t.start()
            t.join()
            return child[0]

    assert _in_thread(body) == os.SCHED_OTHER  # SCHED_RESET_ON_FORK


@needs_rt
def test_an_instrument_worker_is_lent_the_priority_for_the_call_only() -> None:
    from spherelab.drivers.worker import InstrumentWorker

    rt = RealTime(6)
    assert rt.start()
    worker = InstrumentWorker("probe")
    try:
        assert worker.native_id is not None

        def on_worker() -> int:
            return policy_of(threading.get_native_id())

        def body() -> list[int]:
            got = []
            with lent(worker.native_id):  # not in a section: nothing lent
                got.append(worker.run(on_worker))
            with rt.section():
                with lent(worker.native_id):
                    got.append(worker.run(on_worker))
                got.append(worker.run(on_worker))  # the call is over: back to normal
                with rt.normal(), lent(worker.native_id):
                    got.append(worker.run(on_worker))  # computing: nothing lent
            return got

        assert _in_thread(body) == [os.SCHED_OTHER, os.SCHED_FIFO, os.SCHED_OTHER,
                                    os.SCHED_OTHER]
    finally:
        worker.shutdown()


def test_priority_zero_is_off_and_changes_nothing() -> None:
    rt = RealTime(0)
    assert not rt.start() and rt.problem is None

    def body() -> int:
        with rt.section():
            return policy_of(threading.get_native_id())

    assert _in_thread(body) == os.SCHED_OTHER


def test_a_priority_out_of_range_is_refused() -> None:
    with pytest.raises(ValueError, match="1…99"):
        RealTime(100)


# a child that imports the daemon, then becomes an unprivileged user (no CAP_SYS_NICE,
# RLIMIT_RTPRIO 0 as a login would have), and runs the sequencer's mechanism
_UNPRIVILEGED = textwrap.dedent("""
    import logging, os, resource, sys, threading
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from spherelab.daemon.realtime import RealTime, policy_of
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    os.setgroups([])
    os.setresgid(65534, 65534, 65534)
    os.setresuid(65534, 65534, 65534)
    rt = RealTime(10)
    started = rt.start()
    with rt.section():  # the sampling goes on, normally
        policy = policy_of(threading.get_native_id())
    print("RESULT", started, policy, flush=True)
""")


@needs_root
def test_without_permission_it_warns_once_at_start_up_and_samples_normally() -> None:
    r = subprocess.run([sys.executable, "-c", _UNPRIVILEGED], capture_output=True, text=True,
                       timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr
    assert f"RESULT False {os.SCHED_OTHER}" in r.stdout
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("WARNING")]
    assert len(warnings) == 1, r.stderr
    assert "real-time sampling is off" in warnings[0]
    assert "RLIMIT_RTPRIO is 0" in warnings[0] and "LimitRTPRIO=10" in warnings[0]
    assert "realtime_priority = 0" in warnings[0]  # how to switch it off


# a child whose real-time section spins in C (hashing releases the interpreter, so nothing
# blocks): RLIMIT_RTTIME's SIGXCPU must put it back on the normal scheduler, not end the process
_RUNAWAY = textwrap.dedent("""
    import hashlib, logging, os, resource, sys, threading
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from spherelab.daemon.realtime import RealTime, policy_of
    resource.setrlimit(resource.RLIMIT_RTTIME, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    rt = RealTime(3)
    assert rt.start()
    soft = resource.getrlimit(resource.RLIMIT_RTTIME)[0]
    resource.setrlimit(resource.RLIMIT_RTTIME, (20_000, resource.RLIM_INFINITY))  # 20 ms
    data = b"x" * (8 << 20)
    seen = []

    def spin():
        me = threading.get_native_id()
        with rt.section():
            seen.append(policy_of(me))
            for _ in range(2000):  # far more than 20 ms of CPU; stops once demoted
                hashlib.sha256(data).digest()
                if rt.tripped:
                    break
            seen.append(policy_of(me))

    t = threading.Thread(target=spin)
    t.start()
    # Python runs signal handlers on the main thread between bytecodes: like the daemon's
    # (its event loop), this one keeps running instead of sleeping in one join
    while t.is_alive():
        t.join(0.01)
    print("RESULT", soft, rt.tripped, seen, flush=True)
""")


@needs_rt
def test_a_runaway_section_is_put_back_on_the_normal_scheduler() -> None:
    r = subprocess.run([sys.executable, "-c", _RUNAWAY], capture_output=True, text=True,
                       timeout=300, cwd="/")
    assert r.returncode == 0, r.stderr  # SIGXCPU's default action would have ended it
    # start() bounded an unbounded RLIMIT_RTTIME itself (the unit's LimitRTTIME= otherwise)
    assert f"RESULT 200000 True [{os.SCHED_FIFO}, {os.SCHED_OTHER}]" in r.stdout, r.stdout
    assert "used RLIMIT_RTTIME" in r.stderr


@needs_rt
def test_a_journal_append_behind_another_writer_waits_under_the_normal_scheduler(
        tmp_path: Path) -> None:
    from spherelab.daemon.storage import open_store

    store = open_store(None, tmp_path)
    rt = RealTime(4)
    assert rt.start()
    held = threading.Event()
    release = threading.Event()

    def other_writer() -> None:  # a write in progress holds the store's write lock
        with store._write_lock:
            held.set()
            release.wait(60)

    def body() -> list[int]:
        me = threading.get_native_id()
        got = []
        with rt.section():
            with rt.writing(store):  # nobody writes: the append stays real-time
                got.append(policy_of(me))
            t = threading.Thread(target=other_writer)
            t.start()
            held.wait(60)
            try:
                assert store.write_lock_held()
                with rt.writing(store):  # it would queue behind that write
                    got.append(policy_of(me))
            finally:
                release.set()
                t.join()
            got.append(policy_of(me))  # still in the sampling section
        return got

    try:
        assert _in_thread(body) == [os.SCHED_FIFO, os.SCHED_OTHER, os.SCHED_FIFO]
    finally:
        store.engine.dispose()


def test_the_station_file_sets_the_priority_and_checks_it(tmp_path: Path,
                                                          station_file: Path) -> None:
    from spherelab.daemon.config import DEFAULT_REALTIME_PRIORITY, check_station, load_station

    assert load_station(station_file).realtime_priority == DEFAULT_REALTIME_PRIORITY == 10
    text = station_file.read_text()
    for value, expected in (("0", 0), ("25", 25)):
        station_file.write_text(text.replace('name = "test-sphere"',
                                             f'name = "test-sphere"\nrealtime_priority = {value}'))
        assert load_station(station_file).realtime_priority == expected
    for bad in ("100", "-1", "true", '"high"', "5.5"):
        station_file.write_text(text.replace('name = "test-sphere"',
                                             f'name = "test-sphere"\nrealtime_priority = {bad}'))
        _, problems = check_station(station_file)
        assert [p.key for p in problems] == ["station.realtime_priority"], (bad, problems)
        assert "LimitRTPRIO" in problems[0].message and "0 to sample" in problems[0].message


def test_serve_takes_the_priority_from_its_option_over_the_station_file() -> None:
    import argparse

    from spherelab.daemon.cli_serve import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--station", "s.toml"])
    assert args.realtime_priority is None  # the station file's
    args = parser.parse_args(["serve", "--station", "s.toml", "--realtime-priority", "0"])
    assert args.realtime_priority == 0
    with pytest.raises(SystemExit):
        parser.parse_args(["serve", "--station", "s.toml", "--realtime-priority", "120"])
