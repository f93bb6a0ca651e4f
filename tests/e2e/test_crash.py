"""kill -9 of ``spherelab serve`` at several points of a single-DUT run (during the standard
lamp's ramp, during the DUT's stabilisation, during a readings burst, during the result
computation); then ``spherelab serve`` again on the same database:

- every reading the daemon had reported on SSE before the kill is still stored;
- ``PRAGMA integrity_check`` of the SQLite database says ok;
- the lamps are reconciled: every supply off at 0 A (``GET /setpoints``);
- the run is ``interrupted``; ``POST /runs/{id}/resume`` completes it with a correct result.

And a power cut: kill -9 of the daemon and the virtual lab together during the DUT's
stabilisation (every instrument loses its state), both started again: the same checks.

A table of crash point → outcome goes to ``<basetemp>/e2e-crash-table.txt``."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from e2ekit import LabDaemon, Operator, SseFollower, submit, wait_state

# a resumed run's flux is judged beside a faultless run's in the same lab (FLUX_REL of each
# other: a run's noise is ~0.01 %), and both against the truth (FLUX_TRUTH_REL): the faultless
# substitution of led_spot sits about +0.03 % above the twin's truth, so 5e-4 from the truth
# alone left a 2σ margin for the noise (the fault matrix failed a CI run on it)
FLUX_REL = 5e-4
FLUX_TRUTH_REL = 1e-3
DUT = "led_spot"
PARAMS = {"standard_lamp": "std_1", "dut": DUT}  # the shipped protocol defaults
TABLE: list[dict[str, Any]] = []


@pytest.fixture(scope="module")
def crash_table(tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = Path(tmp_path_factory.getbasetemp()) / "e2e-crash-table.txt"
    yield path
    lines = [f"{'crash point':<22} {'killed in step':<28} {'after restart':<12} "
             f"{'resumed':<10} detail"]
    for r in TABLE:
        lines.append(f"{r['point']:<22} {r['killed_in']:<28} {r['after']:<12} "
                     f"{r['resumed']:<10} {r['detail']}")
    text = "\n".join(lines) + "\n"
    path.write_text(text, encoding="utf-8")
    print(f"\n\ncrash table ({path}):\n{text}")


@pytest.fixture(scope="module")
def faultless(lab: LabDaemon, operator: Operator, truth_default: dict[str, Any]) -> float:
    """The flux error against the truth of a run that nothing interrupts."""
    run_id = submit(lab.api, "dut", PARAMS)
    run = wait_state(lab.api, run_id, timeout_s=240)
    assert run["state"] == "completed", run["failure_reason"]
    got = lab.api.get(f"/runs/{run_id}/result")["duts"][DUT]
    aged = (truth_default["lamps"]["std_1"]["flux_lm"]
            / lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"])
    err = float(got["flux_lm"] / (truth_default["lamps"][DUT]["flux_lm"] * aged) - 1)
    assert abs(err) < FLUX_TRUTH_REL, f"a faultless run: flux {err * 100:+.4f} % vs truth"
    return err


def judge_flux(err: float, faultless: float, details: list[str]) -> None:
    details.append(f"flux {err * 100:+.4f} % vs truth (a faultless run: {faultless * 100:+.4f} %)")
    assert abs(err) < FLUX_TRUTH_REL and abs(err - faultless) < FLUX_REL, details[-1]


# this module's station ramps the standard lamp at 0.02 A/s (a setting a lab may choose):
# 2.9 A takes 145 lab s, ~240 ms wall at 600x, a window a test can hit
STD_RAMP_A_PER_S = 0.02


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabDaemon]:
    daemon = LabDaemon(tmp_path_factory.mktemp("e2e-crash"),
                       lamp_overrides={"std_1": {"ramp_rate_a_per_s": STD_RAMP_A_PER_S}})
    try:
        daemon.upload_calibrations()
        yield daemon
    finally:
        daemon.close()


def _lamp_current(lab: LabDaemon, lamp: str) -> float:
    return float(lab.control.get("/lamps")["lamps"][lamp]["current_a"])


def _kill_during_ramp(lab: LabDaemon, sse: SseFollower) -> str:
    sse.wait_for(lambda e: e["type"] == "step" and e["data"]["phase"] == "start"
                 and "mount[std_1]" in e["data"]["step"], 60)
    # from the mount on, watch the lamp's current in the simulator; kill once it moves
    end = time.monotonic() + 30
    while time.monotonic() < end and _lamp_current(lab, "std_1") <= 0.05:
        pass
    lab.kill_serve()
    current = _lamp_current(lab, "std_1")
    assert 0 < current < 2.9, f"missed the ramp: std_1 at {current} A when killed"
    return f"std_1 at {current:.3f} A when killed"


def _kill_at_step(name: str, delay_s: float = 0.0):  # type: ignore[no-untyped-def]
    def kill(lab: LabDaemon, sse: SseFollower) -> str:
        sse.wait_for(lambda e: e["type"] == "step" and e["data"]["phase"] == "start"
                     and name in e["data"]["step"], 120)
        if delay_s:
            time.sleep(delay_s)
        lab.kill_serve()
        return ""
    return kill


def _dies_before_a_commit(lab: LabDaemon, sse: SseFollower) -> str:
    """The daemon was started to SIGKILL itself inside its Nth journal write, after the rows
    are written and before the COMMIT (``SPHERELAB_TEST_CRASH_BEFORE_COMMIT``)."""
    assert lab.serve is not None
    code = lab.serve.wait(120)
    assert code == -9, f"the daemon exited {code}, not by SIGKILL"
    return f"SIGKILLed inside journal write #{CRASH_AT_APPEND} before its commit"


CRASH_AT_APPEND = 40  # well inside the run: the DUT's part

POINTS = {
    "ramp": _kill_during_ramp,
    "reading before its commit": _dies_before_a_commit,
    "stabilisation": _kill_at_step("stabilise[", 1.0),
    "readings burst": _kill_at_step("readings[duts."),
    "result computation": _kill_at_step("compute_dut["),
}


@pytest.mark.parametrize("point", POINTS)
def test_kill_restart_resume(lab: LabDaemon, operator: Operator, truth_default: dict[str, Any],
                             crash_table: Path, faultless: float, point: str) -> None:
    row = {"point": point, "killed_in": "?", "after": "?", "resumed": "?", "detail": ""}
    TABLE.append(row)
    details: list[str] = []
    if POINTS[point] is _dies_before_a_commit:
        lab.stop_serve()
        lab.start_serve(env={"SPHERELAB_TEST_CRASH_BEFORE_COMMIT": str(CRASH_AT_APPEND)})
    run_id = submit(lab.api, "dut", PARAMS)
    sse = SseFollower(lab.api, run_id)
    note = POINTS[point](lab, sse)
    if note:
        details.append(note)
    # the daemon is gone and feeds the relay board's watchdog no more: the board opens every
    # contact, and every lamp goes dark through its interlock before anyone restarts anything
    dark_by = time.monotonic() + 30
    while time.monotonic() < dark_by:
        lit = {n: s["current_a"] for n, s in lab.control.get("/lamps")["lamps"].items()
               if s["current_a"] > 0}
        if not lit:
            break
        time.sleep(0.2)
    details.append(f"lit with the daemon dead: {lit}" if lit else "dark by the watchdog")
    assert not lit, f"lamps still lit 30 s after the daemon died: {lit}"
    sse.wait(10)
    sse.close()
    steps = [e["data"]["step"] for e in sse.of_type("step") if e["data"]["phase"] == "start"]
    row["killed_in"] = steps[-1] if steps else "-"
    reported = [e["data"] for e in sse.of_type("reading")]

    lab.start_serve()
    try:
        stored = _survived(lab, run_id, reported, row, details)
        # lamps reconciled: every supply off (the reconciliation runs as the daemon starts)
        end = time.monotonic() + 30
        while True:
            last: dict[str, dict[str, Any]] = {}
            for sp in lab.control.get("/setpoints")["setpoints"]:
                last[sp["channel"]] = sp
            lit = {c: sp["current_set_a"] for c, sp in last.items()
                   if sp["output_on"] or sp["current_set_a"] > 0}
            if not lit or time.monotonic() > end:
                break
            time.sleep(0.1)
        details.append(f"lit after restart: {lit}" if lit else "all supplies off")
        assert not lit, f"supplies still lit after restart: {lit}"
        # resume completes with a correct result
        lab.api.post(f"/runs/{run_id}/resume", None, expect=200)
        done = wait_state(lab.api, run_id, timeout_s=240)
        row["resumed"] = done["state"]
        assert done["state"] == "completed", done["failure_reason"]
        got = lab.api.get(f"/runs/{run_id}/result")["duts"][DUT]
        # the standard lamp ages as it burns; the live truth knows its present flux
        aged = (truth_default["lamps"]["std_1"]["flux_lm"]
                / lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"])
        err = got["flux_lm"] / (truth_default["lamps"][DUT]["flux_lm"] * aged) - 1
        judge_flux(err, faultless, details)
        # the readings from before the crash are still there, and more were added
        after = {r["seq"] for r in lab.api.readings(run_id)}
        assert set(stored) <= after and len(after) > len(stored)
    finally:
        row["detail"] = "; ".join(details)


def test_power_cut_of_daemon_and_lab_together(lab: LabDaemon, operator: Operator,
                                              truth_default: dict[str, Any],
                                              crash_table: Path, faultless: float) -> None:
    row = {"point": "power cut (both)", "killed_in": "?", "after": "?", "resumed": "?",
           "detail": ""}
    TABLE.append(row)
    details: list[str] = []
    run_id = submit(lab.api, "dut", PARAMS)
    sse = SseFollower(lab.api, run_id)
    sse.wait_for(lambda e: e["type"] == "step" and e["data"]["phase"] == "start"
                 and "stabilise[" in e["data"]["step"], 120)
    time.sleep(1.0)
    lit_before = {n: s["current_a"] for n, s in lab.control.get("/lamps")["lamps"].items()
                  if s["current_a"] > 0}
    details.append(f"lit when cut: {sorted(lit_before)}")
    mounted = lab.control.get("/mounted")["mounted"]
    # the standard was measured before the cut, in the lab that is about to die: its aged flux
    # is the reference (the restarted lab's std_1 starts fresh)
    aged = (truth_default["lamps"]["std_1"]["flux_lm"]
            / lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"])
    lab.power_cut()
    sse.wait(10)
    sse.close()
    steps = [e["data"]["step"] for e in sse.of_type("step") if e["data"]["phase"] == "start"]
    row["killed_in"] = steps[-1] if steps else "-"
    reported = [e["data"] for e in sse.of_type("reading")]
    lab.restart_sim()
    # the lamp in the sphere stays where it is through a power cut; the simulator's process
    # forgot it with everything else, so put it back as it physically is
    lab.control.post("/mount", {"object": mounted})
    lab.start_serve()
    try:
        stored = _survived(lab, run_id, reported, row, details)
        # the lab came back with every instrument in its power-up state: all dark, all off
        lit = {n: s["current_a"] for n, s in lab.control.get("/lamps")["lamps"].items()
               if s["current_a"] > 0}
        assert not lit, f"lamps lit after the power came back: {lit}"
        last: dict[str, dict[str, Any]] = {}
        for sp in lab.control.get("/setpoints")["setpoints"]:
            last[sp["channel"]] = sp
        on = {c: sp["current_set_a"] for c, sp in last.items() if sp["output_on"]}
        assert not on, f"supplies on after restart: {on}"
        lab.api.post(f"/runs/{run_id}/resume", None, expect=200)
        done = wait_state(lab.api, run_id, timeout_s=240)
        row["resumed"] = done["state"]
        assert done["state"] == "completed", done["failure_reason"]
        got = lab.api.get(f"/runs/{run_id}/result")["duts"][DUT]
        err = got["flux_lm"] / (truth_default["lamps"][DUT]["flux_lm"] * aged) - 1
        judge_flux(err, faultless, details)
        after = {r["seq"] for r in lab.api.readings(run_id)}
        assert set(stored) <= after and len(after) > len(stored)
    finally:
        row["detail"] = "; ".join(details)


def _survived(lab: Any, run_id: str, reported: list[dict[str, Any]], row: dict[str, Any],
              details: list[str]) -> dict[int, dict[str, Any]]:
    """After the crash and the restart: the database intact, nothing the daemon reported lost,
    the run interrupted (not resumed behind the operator's back).  The stored readings by seq."""
    with sqlite3.connect(f"file:{lab.db_path}?mode=ro", uri=True) as db:
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
    details.append(f"integrity {integrity}")
    assert integrity == "ok"
    stored = {r["seq"]: r for r in lab.api.readings(run_id)}
    lost = [r["seq"] for r in reported if r["seq"] not in stored
            or stored[r["seq"]]["value"] != r["value"]]
    details.append(f"{len(reported)} reported, {len(lost)} lost")
    assert not lost, f"readings lost: {lost}"
    run = lab.api.get(f"/runs/{run_id}")
    row["after"] = run["state"]
    assert run["state"] == "interrupted", run
    return stored
