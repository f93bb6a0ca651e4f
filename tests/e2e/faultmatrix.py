"""Faults through the simulator's fault control (``POST /faults``), for each instrument and
each fault kind, injected while a short run is in the step that uses the instrument (a lamp
lit where the protocol lights one):

- transient (delay, timeout, garbage, disconnect and return, device error; one exchange):
  the run completes and its result is within tolerance of the truth;
- permanent (every exchange until cleared) and lamp burnout: the run fails safely — the
  failure reason names the device, every supply the daemon can still reach is off at 0 A
  soon after (``GET /setpoints``), every lamp is dark (``GET /lamps``: the lamp of a supply
  that no longer answers is cut off by its interlock contact on the relay board), and every
  reading reported on SSE is stored.

The matrix runs as three modules, each on its own virtual lab so that the suite's workers
share it: ``test_faults_supplies.py`` (the three lamp supplies, with lamp burnout),
``test_faults_readers.py`` (photometer, spectroradiometer, fisheye camera) and
``test_faults_peripherals.py`` (relay board, climate sensor). Each writes a table of case →
outcome to ``<basetemp>/e2e-fault-table-<module>.txt`` and prints it (``pytest -s``)."""

from __future__ import annotations

import datetime as dt
import time
from pathlib import Path
from typing import Any

import pytest
from e2ekit import TERMINAL, LabDaemon, Operator, SseFollower, submit, wait_state

TRANSIENT = ("delay", "timeout", "garbage", "disconnect", "error")
PERMANENT = ("permanent",)
# flux: a transient fault must leave the DUT's result where a faultless run of the same
# protocol puts it (FLUX_REL of each other: a run's noise is about 0.0095 %, so the difference
# of two has σ 0.013 % and FLUX_REL is 3.7σ), and both within FLUX_TRUTH_REL of the truth.
# Against the truth alone the tolerance left 0.02 % for noise: the faultless substitution of
# led_spot sits +0.029 % above the twin's truth (15 cases of the matrix: +0.016 … +0.047 %),
# and one case at +0.0505 % failed a CI run
FLUX_REL = 5e-4
FLUX_TRUTH_REL = 1e-3
# CCT: the spectrum is measured in the sphere with the DUT in it and corrected with the empty
# sphere's T_rel; the twin's spectral throughput depends on the load and the distribution
# (led_spot's is 0.54 % higher at 400 nm), a bias of up to 4.1 K that no correction of the
# product removes yet (a spectral self-absorption correction would), plus ~1 K of noise
CCT_K = 7.0

# the shipped protocol defaults, only what each protocol requires
STD_PARAMS = {"standard_lamp": "std_1"}
SA_PARAMS = {"reference": "std_1", "dut": "led_omni"}
DUT_PARAMS = {"standard_lamp": "std_1", "dut": "led_spot"}

# instrument -> (protocol, parameters, step whose start triggers the injection, or None:
# before submitting). The fault waits in the simulator's book for the instrument's next
# exchange, which comes in or after that step.
PLAN: dict[str, tuple[str, dict[str, Any], str | None]] = {
    "photometer": ("self_absorption", SA_PARAMS, "warm_up"),
    "supply_std": ("standard_lamp", STD_PARAMS, "warm_up"),
    "supply_aux": ("self_absorption", SA_PARAMS, "warm_up"),
    "supply_dut": ("dut", DUT_PARAMS, "stabilise["),
    "spectroradiometer": ("dut", DUT_PARAMS, "readings[duts."),
    "relay": ("dark", {}, None),
    "climate": ("self_absorption", SA_PARAMS, "warm_up"),
    "fisheye": ("dut", DUT_PARAMS, "readings[aux."),
}
# the lamp each supply feeds in its plan's protocol, for burnout
BURNOUT = {"supply_std": "std_1", "supply_aux": "aux", "supply_dut": "led_spot"}
FAULT_PARAMS: dict[str, dict[str, Any]] = {
    "delay": {"seconds": 0.3},
    # 0.5 wall s (300 lab s) is within every driver's reconnect window (the USB driver's is
    # 5 attempts 0.2 s apart); a longer cut is a permanent failure for the USB/HID drivers
    "disconnect": {"seconds": 0.5},
}

# what the product does today against what the fault matrix asks (strict: each must still fail)
KNOWN: dict[tuple[str, str], str] = {
    # every case of the matrix passes now; a regression goes here only with its reason.
    # Found by this matrix and fixed (12 Dec 2026): one SCPI error reply or one Modbus
    # exception reply failed the run (DeviceError never retried), and on supply_std/aux the
    # watcher trip then LEFT THE LAMP LIT on a supply that answered again; a 0.5 s HID
    # disconnect of the relay board or the climate sensor failed the run (3 tries, no wait)
}


def cases(instruments: tuple[str, ...]) -> list[Any]:
    """The matrix's cases for ``instruments`` (every fault kind, and burnout for a supply), as
    parameters of ``("instrument", "kind")``."""
    assert set(instruments) <= set(PLAN), set(instruments) - set(PLAN)
    pairs = [(inst, kind) for inst in instruments for kind in (*TRANSIENT, *PERMANENT)]
    pairs += [(inst, "burnout") for inst in instruments if inst in BURNOUT]
    return [pytest.param(i, k, id=f"{i}-{k}",
                         marks=[pytest.mark.xfail(strict=True, reason=KNOWN[i, k])]
                         if (i, k) in KNOWN else [])
            for i, k in pairs]


@pytest.fixture(scope="module")
def fault_table(request: pytest.FixtureRequest,
                tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The module's rows of case → outcome, written out and printed when the module ends."""
    module = request.module.__name__.rpartition(".")[2]
    path = Path(tmp_path_factory.getbasetemp()) / f"e2e-fault-table-{module}.txt"
    rows: list[dict[str, Any]] = []
    yield rows
    lines = [f"{'instrument':<18} {'fault':<11} {'protocol':<16} {'expected':<10} "
             f"{'outcome':<10} {'wall_s':>6}  detail"]
    for row in rows:
        lines.append(f"{row['instrument']:<18} {row['fault']:<11} {row['protocol']:<16} "
                     f"{row['expected']:<10} {row['outcome']:<10} {row['wall_s']:>6.1f}  "
                     f"{row['detail']}")
    text = "\n".join(lines) + "\n"
    path.write_text(text, encoding="utf-8")
    print(f"\n\nfault table ({path}):\n{text}")


def lab_time_of(lab: LabDaemon, wall_iso: str) -> float:
    """Lab time of a wall timestamp by the station's clock rule (docs/station-file.md)."""
    clock = lab.station_doc["clock"]
    wall = dt.datetime.fromisoformat(wall_iso.replace("Z", "+00:00")).timestamp()
    return (wall - float(clock["epoch_unix"])) * float(clock["time_scale"])


def aged_standard_factor(lab: LabDaemon, truth: dict[str, Any]) -> float:
    """Certified over present true flux of std_1: the lamp ages with every burning hour
    (Φ = Φ_cert·(1 − ageing·(h − h_cert))), and a substitution against its certificate reads
    DUTs high by that ratio — a real lab's error, which the live truth (GET /truth) knows."""
    now = lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"]
    return float(truth["lamps"]["std_1"]["flux_lm"]) / float(now)


def dut_error(lab: LabDaemon, result: dict[str, Any],
              truth: dict[str, Any]) -> tuple[float, float]:
    """led_spot's relative flux error and CCT error (K) against the truth."""
    got = result["duts"]["led_spot"]
    want = truth["lamps"]["led_spot"]["flux_lm"] * aged_standard_factor(lab, truth)
    return got["flux_lm"] / want - 1, got["cct_k"] - truth["duts"]["led_spot"]["cct_k"]


def check_tolerance(lab: LabDaemon, protocol: str, result: dict[str, Any],
                    truth: dict[str, Any], baseline: dict[str, Any] | None) -> str:
    """What is off, or a text starting 'within tolerance' when the result is within tolerance
    of the truth."""
    if protocol == "dut":
        assert baseline is not None
        err, cct = dut_error(lab, result, truth)
        base = baseline["_dut_flux_err"]
        ok = abs(err) < FLUX_TRUTH_REL and abs(err - base) < FLUX_REL and abs(cct) < CCT_K
        seen = (f"flux {err * 100:+.4f} % (a faultless run: {base * 100:+.4f} %), "
                f"CCT {cct:+.2f} K")
        return f"within tolerance: {seen}" if ok else seen
    if protocol == "self_absorption":
        got = result.get("duts", {}).get("led_omni", {}).get("alpha_v")
        if got is None:
            got = next(iter(result.get("self_absorption", {}).values()), {}).get("alpha_v")
        want = truth["duts"]["led_omni"]["vs"]["std_1"]["alpha_v"]
        if got is None:
            return f"no alpha_v in result keys {sorted(result)}"
        err = got / want - 1
        return "" if abs(err) < FLUX_REL else f"alpha_v {err * 100:+.4f} %"
    if protocol == "standard_lamp":
        assert baseline is not None
        got = result["calibration"]["calibration_constant_lm_per_a"]
        ref = baseline["calibration"]["calibration_constant_lm_per_a"]
        u = (result["calibration"]["U_k2_rel"] ** 2 + baseline["calibration"]["U_k2_rel"] ** 2)
        # the constant is Φ_cert / i_std and i_std follows the lamp's true flux, which falls as
        # the lamp ages across the matrix: compare constant × true flux, which ageing leaves alone
        now = lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"]
        err = (got * now) / (ref * baseline["_std_flux_lm"]) - 1
        return "" if abs(err) < 1.5 * u ** 0.5 else f"constant {err * 100:+.4f} % vs baseline"
    if protocol == "dark":
        rows = [r for r in lab.api.readings(result["id"]) if r["quantity"] ==
                "dark_corrected_zero"]
        dark = rows[-1]["value"] if rows else None
        want = truth["photometer"]["dark_current_a"]
        ok = dark is not None and abs(dark - want) < 5e-13
        return "" if ok else f"dark {dark} A vs {want} A"
    return f"no tolerance rule for {protocol}"


def last_setpoints(lab: LabDaemon) -> dict[str, dict[str, Any]]:
    last: dict[str, dict[str, Any]] = {}
    for sp in lab.control.get("/setpoints")["setpoints"]:
        last[sp["channel"]] = sp
    return last


def lit_supplies(lab: LabDaemon) -> dict[str, float]:
    return {c: sp["current_set_a"] for c, sp in last_setpoints(lab).items()
            if sp["output_on"] and sp["current_set_a"] > 0}


def hit_count(lab: LabDaemon, instrument: str, kind: str) -> int:
    """Exchanges of ``instrument`` a ``kind`` fault has affected (``GET /faults/hits``)."""
    return int(lab.control.get("/faults/hits")["hits"].get(instrument, {}).get(kind, 0))


def lit_lamps(lab: LabDaemon) -> dict[str, float]:
    """Lamps carrying current now, whatever their supplies say (the simulator's physics)."""
    return {n: round(s["current_a"], 4) for n, s in lab.control.get("/lamps")["lamps"].items()
            if s["current_a"] > 0}


def safe_state_problems(lab: LabDaemon, run: dict[str, Any], instrument: str) -> list[str]:
    """What is unsafe after a failed run: any lamp still carrying current (a supply that
    does not answer is cut off by its interlock), a supply (other than the failing one, which
    the daemon cannot reach) still on, or a last setpoint more than 10 lab s after the
    failure."""
    failed_at = lab_time_of(lab, run["finished_at"])
    last = last_setpoints(lab)
    out = []
    lamps = lit_lamps(lab)
    if lamps:
        out.append(f"LAMP LIT {lamps}")
    lit = {c: round(sp["current_set_a"], 4) for c, sp in last.items()
           if sp["output_on"] and sp["current_set_a"] > 0}
    if lit:
        out.append(f"LEFT LIT {lit}" + ("" if set(lit) - {instrument} else
                                        " (the failing supply itself)"))
    late = {c: round(sp["t_s"] - failed_at, 1) for c, sp in last.items()
            if sp["t_s"] > failed_at + 10.0}
    if late:
        out.append(f"off-setpoint late by {late} lab s")
    return out


@pytest.fixture(scope="module")
def baseline(lab: LabDaemon, operator: Operator) -> dict[str, Any]:
    run_id = submit(lab.api, "standard_lamp", STD_PARAMS)
    run = wait_state(lab.api, run_id, timeout_s=120)
    assert run["state"] == "completed", run["failure_reason"]
    result = lab.api.get(f"/runs/{run_id}/result")
    # the lamp's true flux when the baseline was taken (it ages as the matrix burns it)
    result["_std_flux_lm"] = lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"]
    return result


@pytest.fixture(scope="module")
def baseline_dut(lab: LabDaemon, operator: Operator,
                 truth_default: dict[str, Any]) -> dict[str, Any]:
    """A faultless run of the DUT plan's protocol, and its flux error against the truth."""
    run_id = submit(lab.api, "dut", DUT_PARAMS)
    run = wait_state(lab.api, run_id, timeout_s=240)
    assert run["state"] == "completed", run["failure_reason"]
    result = lab.api.get(f"/runs/{run_id}/result")
    result["_dut_flux_err"], _ = dut_error(lab, result, truth_default)
    assert abs(result["_dut_flux_err"]) < FLUX_TRUTH_REL, result["_dut_flux_err"]
    return result


def matrix_test(instruments: tuple[str, ...]) -> Any:
    """The test function of a module of the matrix: every case of ``instruments``. The module
    also imports the fixtures it uses (``baseline``, ``baseline_dut``, ``fault_table``)."""

    @pytest.mark.parametrize(("instrument", "kind"), cases(instruments))
    def test_fault(lab: LabDaemon, operator: Operator, truth_default: dict[str, Any],
                   fault_table: list[dict[str, Any]], request: pytest.FixtureRequest,
                   instrument: str, kind: str) -> None:
        run_case(lab, truth_default, fault_table, request, instrument, kind)

    return test_fault


def run_case(lab: LabDaemon, truth_default: dict[str, Any], fault_table: list[dict[str, Any]],
             request: pytest.FixtureRequest, instrument: str, kind: str) -> None:
    """One case of the matrix: inject, run, judge (the module docstring says how)."""
    protocol, params, trigger = PLAN[instrument]
    if kind == "burnout":
        protocol, params, trigger = {
            "supply_std": ("standard_lamp", STD_PARAMS, "warm_up"),
            "supply_aux": ("self_absorption", SA_PARAMS, "warm_up"),
            "supply_dut": ("dut", DUT_PARAMS, "stabilise["),
        }[instrument]
    expected = "completed" if kind in TRANSIENT else "failed"
    # the faultless run a completed DUT case is judged beside, taken before the first one
    reference = None
    if expected == "completed" and protocol in ("dut", "standard_lamp"):
        reference = request.getfixturevalue("baseline_dut" if protocol == "dut" else "baseline")
    fault: dict[str, Any] = {"instrument": instrument, "kind": kind,
                             "count": None if kind == "permanent" else 1,
                             "params": dict(FAULT_PARAMS.get(kind, {}))}
    if kind == "burnout":
        fault["params"] = {}
    lab.control.clear_faults()
    hits_before = hit_count(lab, instrument, kind)
    log_before = len(lab.serve_log())
    t0 = time.monotonic()
    if trigger is None:
        lab.control.post("/faults", fault)
    run_id = submit(lab.api, protocol, params)
    sse = SseFollower(lab.api, run_id)
    row: dict[str, Any] = {"instrument": instrument, "fault": kind, "protocol": protocol,
                           "expected": expected, "outcome": "?", "wall_s": 0.0, "detail": ""}
    fault_table.append(row)
    try:
        if trigger is not None:
            sse.wait_for(lambda e: e["type"] == "step" and e["data"]["phase"] == "start"
                         and trigger in e["data"]["step"], 120)
            lab.control.post("/faults", fault)
        run = wait_state(lab.api, run_id, timeout_s=240)
        sse.wait(30)
    finally:
        pending = lab.control.get("/faults")["faults"]
        lab.control.clear_faults()
        sse.close()
    row["wall_s"] = time.monotonic() - t0
    row["outcome"] = run["state"]
    consumed = not any(f["instrument"] == instrument for f in pending)
    hits = hit_count(lab, instrument, kind) - hits_before
    new_log = lab.serve_log()[log_before:]
    log_lines = [ln for ln in new_log.splitlines() if instrument in ln]
    details = [f"fault hit {hits}x"]
    if kind != "burnout":
        details.append("fault taken" if consumed or kind == "permanent" else
                       "fault NOT taken")
    details.append(f"{len(log_lines)} serve log line(s)")

    # every reading reported on SSE is in storage, whatever the outcome
    stored = {r["seq"]: r for r in lab.api.readings(run_id)}
    alarms = [r["quantity"] for r in stored.values()
              if r["kind"] == "note" and r["quantity"].startswith("alarm")]
    details.append(f"{len(alarms)} alarm note(s) in the journal")
    reported = [e["data"] for e in sse.of_type("reading")]
    missing = [r["seq"] for r in reported if r["seq"] not in stored]

    safety: list[str] = []
    if run["state"] == "failed":
        reason = run["failure_reason"] or ""
        details.append(f"reason: {reason[:100]}")
        safety = safe_state_problems(lab, run, instrument)
        details += safety
    try:
        # the case tested what it says only if the instrument met the fault
        assert hits > 0, f"the {kind} fault on {instrument} was never hit ({pending=})"
        assert not missing, f"readings reported but not stored: {missing}"
        if expected == "completed":
            assert run["state"] == "completed", run["failure_reason"]
            result = lab.api.get(f"/runs/{run_id}/result")
            result["id"] = run_id
            off = check_tolerance(lab, protocol, result, truth_default, reference)
            details.append(off or "within tolerance")
            assert not off or off.startswith("within tolerance"), off
        else:
            assert run["state"] == "failed", f"run {run['state']}"
            reason = run["failure_reason"] or ""
            names = {instrument, BURNOUT.get(instrument, instrument),
                     "spectrometer" if instrument == "spectroradiometer" else instrument,
                     "camera" if instrument == "fisheye" else instrument}
            assert any(n in reason for n in names), f"reason names none of {names}: {reason}"
            # the failing supply itself cannot be commanded while it does not answer, but its
            # lamp is dark all the same: the interlock opened
            assert not [p for p in safety if "(the failing supply itself)" not in p], safety
            if kind == "permanent" and instrument in BURNOUT:
                events = [r for r in stored.values() if r["quantity"] == "alarm.interlock_open"]
                assert events, "no interlock_open alarm in the journal"
                details.append("interlock opened")
    finally:
        row["detail"] = "; ".join(details)
        if kind == "burnout":
            lab.control.post("/repair", {"lamp": BURNOUT[instrument]})
        # leave nothing in flight for the next case
        for r in lab.api.get("/runs", params={"limit": 1000})["items"]:
            if r["state"] not in TERMINAL:
                lab.api.request("POST", f"/runs/{r['id']}/abort", json={"reason": "e2e"})
                wait_state(lab.api, r["id"], timeout_s=60)
        # after a failure: does the daemon work again without a restart (a dark run, which
        # touches photometer, supplies, relay and spectroradiometer)?  A supply left lit or a
        # driver that stays broken poisons every later case: then an operator restarts the
        # daemon, whose start-up reconciliation ramps lit supplies down
        if run["state"] != "completed":
            probe = submit(lab.api, "dark", {})
            probe_run = wait_state(lab.api, probe, timeout_s=120)
            row["detail"] += f"; next dark run {probe_run['state']}"
            if probe_run["state"] != "completed" or lit_supplies(lab):
                row["detail"] += f" ({(probe_run['failure_reason'] or '')[:60]})"
                lab.stop_serve()
                lab.start_serve()
                left = lit_supplies(lab)
                row["detail"] += ("; daemon restarted" +
                                  (f" -> still lit {sorted(left)}" if left else " -> all off"))
