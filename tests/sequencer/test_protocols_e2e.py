"""The other shipped protocols end to end on the virtual lab, the dry run, and the ways a run
fails or is interrupted — each with its reason, every lamp ramped down."""

from __future__ import annotations

import datetime as dt
import itertools
import json
import time

import pytest

from spherelab.daemon.sequencer import Sequencer, wait_for
from spherelab.daemon.storage import open_store
from spherelab.protocols.catalogue import ValidationProblem

FAST = {"readings_n": 20, "readings_bursts": 2}
DONE = ("completed", "failed", "aborted", "interrupted")


def all_off(lab):
    return all(not lab.supply_state(c).output_on for c in lab.supply_channels)


def test_dry_run_reports_problems_and_duration(default_lab):
    seq = default_lab.sequencer
    ok = seq.validate("substitution", {"standard_lamp": "std_1", "duts": ["led_spot"]})
    assert ok.valid and ok.problems == []
    two = seq.validate("substitution", {"standard_lamp": "std_1",
                                        "duts": ["led_spot", "led_omni"]})
    assert two.estimated_lab_duration_s > ok.estimated_lab_duration_s > 3600
    bad = seq.validate("substitution", {"standard_lamp": "std_9", "duts": ["led_x"]})
    assert not bad.valid and bad.estimated_lab_duration_s is None
    messages = " ".join(p.message for p in bad.problems)
    assert "'std_9'" in messages and "'led_x'" in messages
    assert seq.validate("nope", {}).problems[0].parameter == "protocol"
    assert seq.validate("dark", {"readings_n": "many"}).problems == [
        ValidationProblem("readings_n", "must be an integer")]
    cal = default_lab.rig.station.calibrations
    saved = cal.pop("srdf")
    try:
        missing = seq.validate("substitution", {"standard_lamp": "std_1", "duts": ["led_spot"]})
    finally:
        cal["srdf"] = saved
    assert ValidationProblem("calibrations", "no 'srdf' record; add it to the station's "
                             "[calibrations] or upload it") in missing.problems
    lamps = default_lab.rig.station.lamps
    lamps["std_1"]["burn_hours"] = 55.0
    try:
        worn = seq.validate("standard_lamp", {"standard_lamp": "std_1"})
    finally:
        lamps["std_1"].pop("burn_hours")
    assert "past its certificate's limit" in worn.problems[0].message


def test_unknown_protocol_and_bad_parameters_fail_the_run(default_lab):
    store = default_lab.store
    rid = default_lab.submit("no_such_protocol")
    assert "unknown protocol" in wait_for(store, rid, DONE, 30)["failure_reason"]
    rid = default_lab.submit("dark", readings_n="many")
    run = wait_for(store, rid, DONE, 30)
    assert run["state"] == "failed" and "readings_n: must be an integer" in run[
        "failure_reason"]


def test_open_filament_fails_the_run_with_the_lamp_down(default_lab):
    store, lab = default_lab.store, default_lab.rig.lab
    lab.add_fault({"instrument": "supply_std", "kind": "burnout", "params": {"lamp": "std_1"}})
    try:
        rid = default_lab.submit("standard_lamp", standard_lamp="std_1", **FAST)
        run = wait_for(store, rid, DONE, 60)
    finally:
        lab.repair_lamp("std_1")
    assert run["state"] == "failed"
    assert "OpenFilament" in run["failure_reason"] and "replace the lamp" in run[
        "failure_reason"]
    failed = [e for e in store.step_events(rid) if e["status"] == "failed"]
    assert failed[0]["step"] == "003-light[std_1]"
    assert all_off(lab)


def test_self_absorption_protocol(default_lab):
    store = default_lab.store
    rid = default_lab.submit("self_absorption", reference="std_1", dut="led_spot", **FAST)
    run = wait_for(store, rid, DONE, 120)
    assert run["state"] == "completed", run["failure_reason"]
    alpha = store.get_result(rid)["duts"]["led_spot"]["alpha_v"]
    truth = default_lab.rig.truth["duts"]["led_spot"]["vs"]["std_1"]["alpha_v"]
    assert alpha == pytest.approx(truth, rel=5e-4)
    assert all_off(default_lab.rig.lab)


def test_unattended_variant_mounts_by_itself(default_lab):
    store, lab = default_lab.store, default_lab.rig.lab
    default_lab.auto_confirm = False
    default_lab.sequencer.mounter = lab.mount
    try:
        rid = default_lab.submit("dut", standard_lamp="std_1", dut="led_spot",
                                 unattended=True, **FAST)
        run = wait_for(store, rid, DONE, 240)
    finally:
        default_lab.sequencer.mounter = None
        default_lab.auto_confirm = True
    assert run["state"] == "completed", run["failure_reason"]
    states = [e["data"]["to"] for e in store.events_after(0, limit=100000)
              if e["type"] == "run_state" and e["run_id"] == rid]
    assert "awaiting_operator" not in states
    mounts = [r["extra"]["object"] for r in store.readings(rid, quantity="mounted")]
    assert mounts == ["std_1", "led_spot"]
    flux = store.get_result(rid)["duts"]["led_spot"]["flux_lm"]
    assert flux == pytest.approx(default_lab.rig.truth["lamps"]["led_spot"]["flux_lm"],
                                 rel=2e-3)


def test_stability_run_repeats_on_schedule_with_calibration_checks(default_lab):
    store = default_lab.store
    rid = default_lab.submit("stability", standard_lamp="std_1", dut="led_spot",
                             interval_s=600.0, duration_s=1200.0, **FAST)
    run = wait_for(store, rid, DONE, 300)
    assert run["state"] == "completed", run["failure_reason"]
    result = store.get_result(rid)
    series = result["series"]["led_spot"]
    assert len(series) == 3
    gaps = [b["lab_time_s"] - a["lab_time_s"] for a, b in itertools.pairwise(series)]
    assert all(gap == pytest.approx(600.0, abs=60.0) for gap in gaps)
    truth = default_lab.rig.truth["lamps"]["led_spot"]["flux_lm"]
    assert all(abs(s["flux_lm"] / truth - 1) < 2e-3 for s in series)
    assert result["calibration_check"]["within"]


def test_srdf_import_protocol(default_lab, tmp_path):
    srdf = default_lab.rig.station.calibrations["srdf"]
    # the map arrives as an uploaded calibration record (POST /calibrations/srdf), never as a
    # path on the daemon's host
    cal = default_lab.store.add_calibration(
        "srdf", "srdf-upload",
        payload=json.dumps({k: srdf[k] for k in ("theta_deg", "phi_deg", "srdf")}).encode(),
        provenance={"source": "test upload"},
        valid_from=dt.datetime(2026, 1, 1, tzinfo=dt.UTC))
    rid = default_lab.submit("srdf_import", record=cal["id"])
    run = wait_for(default_lab.store, rid, DONE, 60)
    assert run["state"] == "completed", run["failure_reason"]
    imported = default_lab.store.get_result(rid)["srdf_import"]
    truth = default_lab.rig.truth["sphere"]
    mean = sum(map(sum, srdf["srdf"])) / (len(srdf["srdf"]) * len(srdf["srdf"][0]))
    assert imported["max"] == pytest.approx(truth["srdf_max"] / mean, rel=1e-6)


def start_standard_warm_up(default_lab, store, seq):
    """A standard_lamp run with a warm-up that never ends, confirmed; its id."""
    rid = store.create_run("standard_lamp", {"standard_lamp": "std_1",
                                             "standard_warmup_s": 1e7})["id"]
    seq.submitted(rid)
    run = wait_for(store, rid, ("awaiting_operator",), 60)
    default_lab.rig.lab.mount(run["awaiting"]["mount"])
    store.transition(rid, "running", expected_from=("awaiting_operator",), reason="confirmed")
    seq.control(rid, "confirm", store.get_run(rid))
    return rid


def test_shutdown_leaves_the_run_interrupted_and_lamps_down(default_lab, tmp_path):
    """Stopped while the standard lamp burns in its warm-up (a lamp really lit, not a mount
    step with every lamp off): the lamp ramps down at its rate, the run is interrupted."""
    store = open_store(f"sqlite:///{tmp_path}/db.sqlite", tmp_path / "state")
    lab = default_lab.rig.lab
    seq = Sequencer(default_lab.rig.station)
    seq.attach(store)
    rid = start_standard_warm_up(default_lab, store, seq)
    try:
        end = time.monotonic() + 120
        while not any(e["step"].endswith("warm_up") for e in store.step_events(rid)):
            assert time.monotonic() < end and store.get_run(rid)["state"] == "running"
            time.sleep(0.01)
        assert lab.supply_state("supply_std").output_on
        assert lab.lamp_states()["std_1"]["current_a"] > 2.8  # lit, at its certified current
        t_lit = lab.clock.now()
        seq.shutdown(10)
    finally:
        lab.mount(None)
    run = store.get_run(rid)
    assert run["state"] == "interrupted"
    assert "shut down" in run["failure_reason"]
    assert "resume to continue" in run["failure_reason"]
    assert not seq.alive()
    assert all_off(lab)
    down = [s for s in lab.setpoints() if s["channel"] == "supply_std" and s["t_s"] >= t_lit]
    steps = [a["current_set_a"] - b["current_set_a"] for a, b in itertools.pairwise(down)]
    assert down and max(steps) <= 0.05 + 1e-3  # a ramp at 0.1 A/s, not a cut
    ramps = store.readings(rid, quantity="lamp_ramp")
    assert ramps[-1]["extra"]["phase"] == "down"


def test_a_stop_between_a_waits_pause_point_and_its_cancel_check_interrupts(default_lab,
                                                                            tmp_path):
    """The stop sets the sequencer's stop flag, then every run's cancel. A wait that passed
    its pause point just before the flag was set meets the cancel next, which alone reads as
    an abort: the run must still end interrupted (resumable), not stay "running" with an
    "aborted" note (a CI run caught it, the test's stop landing in that window under load).
    Here the stop is made to land in the window every time."""
    store = open_store(f"sqlite:///{tmp_path}/db.sqlite", tmp_path / "state")
    seq = Sequencer(default_lab.rig.station)
    real = seq._pause_point
    stopped = []

    def pause_point(run_id):
        real(run_id)
        ctx = seq._contexts.get(run_id)
        if not stopped and ctx is not None and ctx.step_name.endswith("warm_up"):
            stopped.append(run_id)
            seq.begin_shutdown("the daemon is shutting down")  # after the check, before cancel's

    seq._pause_point = pause_point
    seq.attach(store)
    try:
        rid = start_standard_warm_up(default_lab, store, seq)
        end = time.monotonic() + 120
        while not stopped and time.monotonic() < end:
            time.sleep(0.01)
        assert stopped, "the warm-up's wait never reached its pause point"
        seq.shutdown(10)
    finally:
        default_lab.rig.lab.mount(None)
    run = store.get_run(rid)
    assert run["state"] == "interrupted", run
    assert "resume to continue" in run["failure_reason"]
    assert not store.readings(rid, quantity="aborted")
    assert all_off(default_lab.rig.lab)
