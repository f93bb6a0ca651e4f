"""Stopping the daemon the way a lab does: the virtual lab at time scale 1 (lab seconds are wall
seconds, as with real instruments), ``spherelab serve`` stopped by a signal while the standard
lamp burns through its warm-up.

At 600x a lab minute is a tenth of a second, so a wait that does not wake on stop, or a ramp
cut off by a closed driver, goes unnoticed; here it leaves the lamp lit.  After SIGTERM,
SIGINT, or a second SIGTERM during the ramp-down, every lamp must be at 0 A within the ramp-down
time plus 5 s, the run must be ``interrupted`` with its reason, and the daemon must exit 0.

The sim's control endpoint (``GET /lamps``) is the test's view of the lamps: what really flows
through each filament, never what the daemon believes.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from e2ekit import SPHERELAB, LabDaemon, Operator, submit, wait_state

pytestmark = pytest.mark.slow

RAMP_A_PER_S = 0.2  # std_1 at 2.9 A: 15 s up, 15 s down at time scale 1 (its safe rate is 0.24)
STD_CURRENT_A = 2.9
RAMP_DOWN_S = STD_CURRENT_A / RAMP_A_PER_S
# lamp ramps can stretch by a step interval or so; the bound the brief sets is ramp time + 5 s
LAMPS_DOWN_WITHIN_S = RAMP_DOWN_S + 5.0


@pytest.fixture(scope="module")
def rt_lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabDaemon]:
    daemon = LabDaemon(tmp_path_factory.mktemp("realtime"), time_scale=1.0,
                       lamp_overrides={"std_1": {"ramp_rate_a_per_s": RAMP_A_PER_S}})
    try:
        daemon.upload_calibrations()
        yield daemon
    finally:
        daemon.close()


@pytest.fixture
def running(rt_lab: LabDaemon) -> Iterator[LabDaemon]:
    """The daemon (re)started under a notify socket, as systemd runs it (``Type=notify``)."""
    rt_lab.stop_serve()
    where = Path(tempfile.mkdtemp(prefix="sd-"))
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(where / "notify"))
    rt_lab.start_serve(env={"NOTIFY_SOCKET": str(where / "notify")})
    rt_lab.notify = sock  # type: ignore[attr-defined]
    rt_lab.notify_path = str(where / "notify")  # type: ignore[attr-defined]
    op = Operator(rt_lab)
    try:
        yield rt_lab
    finally:
        op.close()
        sock.close()
        shutil.rmtree(where, ignore_errors=True)


def notifications(lab: LabDaemon) -> list[str]:
    sock: socket.socket = lab.notify  # type: ignore[attr-defined]
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def lamp_currents(lab: LabDaemon) -> dict[str, float]:
    return {n: float(s["current_a"]) for n, s in lab.control.get("/lamps")["lamps"].items()}


def supply_setpoint_a(lab: LabDaemon, channel: str = "supply_std") -> float:
    """The current the supply is set to (what the daemon ramps), whatever reaches the lamp:
    the relay board's watchdog opens the lamp's interlock contact once a daemon dies, so the
    lamp is dark before the next daemon's reconciliation has ramped the supply down."""
    pts = [p for p in lab.control.get("/setpoints")["setpoints"] if p["channel"] == channel]
    return float(pts[-1]["current_set_a"]) if pts else 0.0


def start_a_warm_up(lab: LabDaemon) -> str:
    """Submit a standard-lamp run and wait (wall time) until std_1 really burns at its
    certified current, in the 10-minute warm-up."""
    rid = submit(lab.api, "standard_lamp", {"standard_lamp": "std_1", "readings_n": 5,
                                            "readings_bursts": 1, "standard_warmup_s": 600.0})
    end = time.monotonic() + 120
    while lamp_currents(lab)["std_1"] < STD_CURRENT_A - 0.05:
        run = lab.api.get(f"/runs/{rid}")
        assert run["state"] in ("queued", "running", "awaiting_operator"), run
        assert time.monotonic() < end, f"std_1 never lit: {lamp_currents(lab)}, {run}"
        time.sleep(0.1)
    while "warm_up" not in str(lab.api.get(f"/runs/{rid}")["step"]):
        assert time.monotonic() < end, f"no warm-up: {lab.api.get(f'/runs/{rid}')}"
        time.sleep(0.1)
    time.sleep(1.0)  # well inside the warm-up's wait, not at a step boundary
    return rid


def wait_lamps_dark(lab: LabDaemon, since: float) -> float:
    """Wall seconds from ``since`` until every lamp carries 0 A (fails past the bound)."""
    while True:
        currents = lamp_currents(lab)
        if all(a == 0.0 for a in currents.values()):
            return time.monotonic() - since
        assert time.monotonic() - since < LAMPS_DOWN_WITHIN_S, (
            f"lamps still lit {LAMPS_DOWN_WITHIN_S:g} s after the stop: {currents}\n"
            + lab.serve_log()[-4000:])
        time.sleep(0.1)


def check_stopped(lab: LabDaemon, rid: str) -> None:
    assert lab.serve is not None
    rc = lab.serve.wait(60)
    log = lab.serve_log()
    assert rc == 0, log[-4000:]
    assert "cannot schedule new futures" not in log, log[-4000:]
    msgs = notifications(lab)
    assert any(m.startswith("STOPPING=1") for m in msgs), msgs
    # systemd's stop timeout is extended by at least the ramp that was ahead
    lines = [ln for m in msgs for ln in m.splitlines()]
    extended = [int(ln.split("=", 1)[1]) for ln in lines
                if ln.startswith("EXTEND_TIMEOUT_USEC=")]
    assert extended and max(extended) >= 5e6, msgs
    lab.start_serve()  # read the run back through the API, as lab software would
    run = wait_state(lab.api, rid, timeout_s=30)
    assert run["state"] == "interrupted", run
    assert "shut down" in run["failure_reason"], run
    assert all(a == 0.0 for a in lamp_currents(lab).values())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_ramps_the_lit_lamp_down_and_interrupts_the_run(
        running: LabDaemon, sig: signal.Signals) -> None:
    rid = start_a_warm_up(running)
    assert running.serve is not None
    t0 = time.monotonic()
    running.serve.send_signal(sig)
    wait_lamps_dark(running, t0)
    check_stopped(running, rid)


def test_a_second_sigterm_during_the_ramp_down_does_not_cut_it_short(
        running: LabDaemon) -> None:
    rid = start_a_warm_up(running)
    assert running.serve is not None
    t0 = time.monotonic()
    running.serve.send_signal(signal.SIGTERM)
    end = time.monotonic() + LAMPS_DOWN_WITHIN_S
    while not 0.0 < lamp_currents(running)["std_1"] < STD_CURRENT_A - 0.4:
        assert time.monotonic() < end, f"no ramp-down seen: {lamp_currents(running)}"
        time.sleep(0.05)
    running.serve.send_signal(signal.SIGTERM)  # impatient: systemctl stop, twice
    wait_lamps_dark(running, t0)
    check_stopped(running, rid)


def test_a_stop_during_start_up_reconciliation_lets_its_ramp_down_finish(
        running: LabDaemon) -> None:
    """The daemon dies (SIGKILL) with the lamp lit; the next one ramps it down before it
    serves — and a SIGTERM then (systemd giving up on the start, an operator) must not kill it
    half way with the lamp still lit."""
    rid = start_a_warm_up(running)
    running.kill_serve()
    assert lamp_currents(running)["std_1"] > STD_CURRENT_A - 0.05  # nobody ramped it down
    notifications(running)  # drop what the killed daemon sent
    with (running.tmp / "serve.reconcile.log").open("wb") as log:
        proc = subprocess.Popen(
            [str(SPHERELAB), "serve", "--station", str(running.station), "--port",
             str(running.port), "--db", running.db_url, "--state-dir", str(running.state)],
            env={**os.environ, "NOTIFY_SOCKET": running.notify_path},  # type: ignore[attr-defined]
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        end = time.monotonic() + 90
        # reconciliation ramps the supply (the lamp itself went dark through its interlock
        # when the board's watchdog expired): stop it half way down
        while supply_setpoint_a(running) > STD_CURRENT_A - 0.4:
            assert proc.poll() is None and time.monotonic() < end, running.serve_log()[-3000:]
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)  # in the middle of reconciliation's ramp-down
        wait_lamps_dark(running, time.monotonic())
        while supply_setpoint_a(running) > 0.0:  # the ramp-down runs to its end
            assert proc.poll() is None and time.monotonic() < end, running.serve_log()[-3000:]
            time.sleep(0.05)
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert rc == 0, running.serve_log()[-4000:]
    lines = [ln for m in notifications(running) for ln in m.splitlines()]
    assert any(ln.startswith("EXTEND_TIMEOUT_USEC=") for ln in lines), lines  # before READY
    assert "READY=1" not in lines, lines  # it stopped before serving
    running.serve = None
    running.start_serve()
    run = wait_state(running.api, rid, timeout_s=30)
    assert run["state"] == "interrupted" and run["failure_reason"], run
    assert all(a == 0.0 for a in lamp_currents(running).values())


def test_the_lamp_went_down_as_a_ramp(rt_lab: LabDaemon) -> None:
    """Across the stops above, std_1 never stepped down faster than its rate."""
    pts = [s for s in rt_lab.control.get("/setpoints")["setpoints"]
           if s["channel"] == "supply_std"]
    assert pts, "no setpoints on supply_std"
    prev = None
    for s in pts:
        # a step of the setpoint is a step of the lamp only while current flows: behind an
        # interlock contact the board's watchdog opened, the supply is switched off at once
        # (it feeds nothing), and that is no step for the filament
        if (prev is not None and s["current_set_a"] < prev["current_set_a"]
                and prev["current_a"] > 0.0):
            drop = prev["current_set_a"] - s["current_set_a"]
            assert drop <= RAMP_A_PER_S * 0.5 + 1e-3, (prev, s)
        prev = s
