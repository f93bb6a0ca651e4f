"""The sequencer samples real-time and computes normally (decision 0019), on the virtual lab
through the real drivers and transports: during a ``readings`` step the run thread journals
under SCHED_FIFO and the photometer's worker takes the burst under it too; during a compute
step, and around the sequencer's own bookkeeping, the run thread is SCHED_OTHER.  The policy is
read from the kernel (``sched_getscheduler`` on the thread's native id) at the moment each
call is made.  Needs a process allowed to use SCHED_FIFO (root here)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from labkit import Lab

from spherelab.daemon import realtime
from spherelab.daemon.realtime import policy_of
from spherelab.daemon.sequencer.executor import wait_for
from spherelab.protocols import compute
from spherelab.protocols.loader import parse_definition

PROBE = parse_definition("""
[protocol]
name = "rt_probe"
description = "dark, two readings, a compute step"

[[steps]]
step = "dark"
n = 3
spectrum_scans = 1

[[steps]]
step = "readings"
key = "first"
n = 3
bursts = 2

[[steps]]
step = "readings"
key = "last"
n = 3
bursts = 1

[[steps]]
step = "calibration_check"
first = "first"
last = "last"
limit_rel = 1.0
""", "rt_probe")


def _may_fifo() -> bool:
    return realtime.fifo_refused(1) is None


pytestmark = pytest.mark.requires(None if _may_fifo() else
                                  "this process may not use SCHED_FIFO (root or LimitRTPRIO=)")


def _observe(lab: Lab, monkeypatch: pytest.MonkeyPatch) -> dict[str, list]:
    """Wrap the journal append, the photometer driver's burst and the compute step's analysis
    with a look at the calling thread's kernel policy; nothing they return is changed."""
    seen: dict[str, list] = {"append": [], "burst": [], "compute": []}
    store = lab.store
    append = store.append_reading

    def observed_append(run_id, **kw):  # type: ignore[no-untyped-def]
        me = threading.get_native_id()
        if threading.current_thread().name == "sequencer":
            seen["append"].append((kw.get("step"), kw.get("quantity"), policy_of(me)))
        return append(run_id, **kw)

    monkeypatch.setattr(store, "append_reading", observed_append)
    driver = lab.rig.station.instruments["photometer"].driver
    burst = driver.read_burst

    def observed_burst(*a, **kw):  # type: ignore[no-untyped-def]
        seen["burst"].append((threading.current_thread().name,
                              policy_of(threading.get_native_id())))
        return burst(*a, **kw)

    monkeypatch.setattr(driver, "read_burst", observed_burst)
    corrected = compute.dark_corrected

    def observed_corrected(*a, **kw):  # type: ignore[no-untyped-def]
        if threading.current_thread().name == "sequencer":
            seen["compute"].append(policy_of(threading.get_native_id()))
        return corrected(*a, **kw)

    monkeypatch.setattr(compute, "dark_corrected", observed_corrected)
    return seen


def test_readings_are_taken_and_journaled_real_time_and_compute_is_normal(
        tmp_path, monkeypatch) -> None:
    lab = Lab(tmp_path, definitions={"rt_probe": PROBE}, realtime_priority=9)
    try:
        assert lab.sequencer.realtime.available, lab.sequencer.realtime.problem
        seen = _observe(lab, monkeypatch)
        run_id = lab.submit("rt_probe")
        run = wait_for(lab.store, run_id, ("completed", "failed"), timeout_s=300)
        assert run["state"] == "completed", run
        fifo, other = os.SCHED_FIFO, os.SCHED_OTHER
        readings = [p for _, q, p in seen["append"]
                    if q.startswith(("photocurrent.", "dark_photocurrent", "dark_spectrum"))]
        assert len(readings) >= 4 and set(readings) == {fifo}, seen["append"]
        # the photometer's worker took each burst at the sampling's priority
        assert len(seen["burst"]) >= 4
        assert all(name.startswith("instrument-") and p == fifo
                   for name, p in seen["burst"]), seen["burst"]
        # the compute step's analysis and its journal row: the normal scheduler
        assert seen["compute"] and set(seen["compute"]) == {other}, seen["compute"]
        computed = [p for step, q, p in seen["append"] if q == "calibration_check"]
        assert computed == [other]
        # the sequencer's bookkeeping between steps (checkpoints) is normal too
        checkpoints = [p for _, q, p in seen["append"] if q == "checkpoint"]
        assert len(checkpoints) == 4 and set(checkpoints) == {other}
        # and after the run the thread is back to normal
        assert policy_of(lab.sequencer._thread.native_id) == other
    finally:
        lab.close()


def test_realtime_priority_zero_samples_under_the_normal_scheduler(tmp_path,
                                                                   monkeypatch) -> None:
    lab = Lab(tmp_path, definitions={"rt_probe": PROBE}, realtime_priority=0)
    try:
        seen = _observe(lab, monkeypatch)
        run = wait_for(lab.store, lab.submit("rt_probe"), ("completed", "failed"),
                       timeout_s=300)
        assert run["state"] == "completed", run
        assert seen["append"] and {p for *_, p in seen["append"]} == {os.SCHED_OTHER}
        assert seen["burst"] and {p for _, p in seen["burst"]} == {os.SCHED_OTHER}
    finally:
        lab.close()


# the sequencer in a child without CAP_SYS_NICE (root's dropped from its bounding set by
# setpriv, as the unit's empty CapabilityBoundingSet= does) and with RLIMIT_RTPRIO 0, as under a
# unit without LimitRTPRIO=: it asks for priority 10
_UNPRIVILEGED = textwrap.dedent("""
    import logging, resource, sys
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    sys.path.insert(0, sys.argv[2])
    from pathlib import Path
    from labkit import Lab
    from test_realtime_sampling import PROBE
    from spherelab.daemon.sequencer.executor import wait_for
    lab = Lab(Path(sys.argv[1]), definitions={"rt_probe": PROBE}, realtime_priority=10)
    try:
        run = wait_for(lab.store, lab.submit("rt_probe"), ("completed", "failed"),
                       timeout_s=300)
        print("RESULT", run["state"], lab.sequencer.realtime.available, flush=True)
    finally:
        lab.close()
""")
SETPRIV = shutil.which("setpriv")


@pytest.mark.requires(None if os.geteuid() != 0 or SETPRIV else
                      "no setpriv (util-linux) to drop root's CAP_SYS_NICE")
def test_a_daemon_that_may_not_use_real_time_warns_once_and_runs(tmp_path) -> None:
    drop = ([SETPRIV, "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]
            if os.geteuid() == 0 else [])
    r = subprocess.run([*drop, sys.executable, "-c", _UNPRIVILEGED, str(tmp_path),
                        str(Path(__file__).parent)],
                       capture_output=True, text=True, timeout=600, cwd=str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "RESULT completed False" in r.stdout, r.stdout + r.stderr
    warned = [ln for ln in r.stderr.splitlines() if "real-time sampling is off" in ln]
    assert len(warned) == 1 and warned[0].startswith("WARNING"), r.stderr
    assert "RLIMIT_RTPRIO is 0" in warned[0] and "LimitRTPRIO=10" in warned[0]
