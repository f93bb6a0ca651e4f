"""The substitution queue as lab software runs it, over HTTP only: upload the scenario's
calibration records, dry-run and submit ``substitution`` with the standard lamp and the four
DUTs of the default lab, follow it on the SSE stream, answer every operator prompt at the
simulated sphere, then compare the result with ``spherelab sim truth``."""

from __future__ import annotations

import itertools
import json
from typing import Any

import pytest
from e2ekit import DEFAULT_DUTS, RECORD_KINDS, LabDaemon, Operator, SseFollower, submit, wait_state

# the shipped protocol defaults: the default stabilisation rule bounds the drift rate as well as
# LM-79's spread, so the LEDs' warm-up drift left at its end is well below the 0.05 % target
# (LM-79's 0.5 % spread alone leaves up to 0.07 % for the panel's τ = 420 s)
PARAMS: dict[str, Any] = {
    "standard_lamp": "std_1",
    "duts": DEFAULT_DUTS,
}
FLUX_REL = 5e-4
EFFICACY_REL = 1e-3
# CCT: the spectrum is measured in the sphere with the DUT in it and corrected with the empty
# sphere's T_rel; the twin's spectral throughput depends on the load and the distribution
# (led_spot's is 0.54 % higher at 400 nm), a bias of up to 4.1 K that no correction of the
# product removes yet (a spectral self-absorption correction would), plus ~1 K of noise
CCT_K = 7.0


@pytest.fixture(scope="module")
def queue(lab: LabDaemon, operator: Operator) -> dict[str, Any]:
    report = lab.api.post("/protocols/validate", {"protocol": "substitution",
                                                   "parameters": PARAMS}, expect=200)
    run_id = submit(lab.api, "substitution", PARAMS)
    sse = SseFollower(lab.api, run_id)
    run = wait_state(lab.api, run_id, timeout_s=400)
    sse.wait(30)
    sse.close()
    # the standard lamp ages while it burns (Φ = Φ_cert·(1 − ageing·(h − h_cert))): the
    # present true flux from the live truth says how far its certificate is off now
    std_now = lab.control.get("/truth")["lamps"]["std_1"]["flux_lm"]
    return {"id": run_id, "run": run, "sse": sse, "report": report, "std_now_lm": std_now,
            "actions": [a for a in operator.actions if a["run"] == run_id],
            "result": lab.api.get(f"/runs/{run_id}/result") if run["state"] == "completed"
            else None,
            "readings": lab.api.readings(run_id)}


def test_calibrations_uploaded_are_listed(lab: LabDaemon) -> None:
    for key, path in lab.calibration_files().items():
        record_kind = json.loads(path.read_text(encoding="utf-8"))["kind"]
        kind = RECORD_KINDS.get(record_kind, record_kind)
        listed = lab.api.get(f"/calibrations/{kind}")
        names = [c["name"] for c in listed]
        assert f"default-{key.replace('.', '-')}" in names, (key, names)
        # the station file's own record of the slot is listed too, after the store's, and
        # marked superseded by the upload (the store's newest valid record wins)
        uploaded = next(c for c in listed if c["name"] == f"default-{key.replace('.', '-')}")
        assert uploaded["source"] == "upload" and uploaded["current"], uploaded
        station = [c for c in listed if c["source"] == "station"
                   and c["slot"] == uploaded["slot"]]
        assert len(station) == 1 and station[0]["id"] is None, (key, listed)
        assert station[0]["superseded_by"] == uploaded["id"] and not station[0]["current"]
        assert listed.index(station[0]) > listed.index(uploaded)


def test_dry_run_is_valid_and_estimates_a_night(queue: dict[str, Any]) -> None:
    report = queue["report"]
    assert report["valid"], report["problems"]
    assert report["estimated_lab_duration_s"] > 3 * 3600


def test_queue_completes(queue: dict[str, Any]) -> None:
    run = queue["run"]
    assert run["state"] == "completed", run["failure_reason"]


def test_every_state_change_on_sse_in_order(queue: dict[str, Any]) -> None:
    sse: SseFollower = queue["sse"]
    assert not sse.errors
    changes = sse.of_type("run_state")
    ids = [e["id"] for e in sse.events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert changes[0]["data"]["to"] == "queued" and changes[-1]["data"]["to"] == "completed"
    # a chain: every change starts where the previous one ended
    for prev, nxt in itertools.pairwise(changes):
        assert nxt["data"]["from"] == prev["data"]["to"], (prev["data"], nxt["data"])
    # one operator prompt per mounted object: the standard lamp, then each DUT in order
    prompts = [e["data"]["run"]["awaiting"]["mount"] for e in changes
               if e["data"]["to"] == "awaiting_operator"]
    assert prompts == ["std_1", *DEFAULT_DUTS]
    assert [a["mount"] for a in queue["actions"]] == prompts
    assert all(a["confirm"] == 200 and a["mounted"] == a["mount"] for a in queue["actions"])


def test_every_step_started_and_ended_in_order(queue: dict[str, Any]) -> None:
    steps = queue["sse"].of_type("step")
    starts = [e["data"]["step_index"] for e in steps if e["data"]["phase"] == "start"]
    assert starts == list(range(len(starts))) and starts
    assert queue["run"]["step_index"] == starts[-1]


def test_every_reading_reported_on_sse_is_stored(queue: dict[str, Any]) -> None:
    stored = {r["seq"]: r for r in queue["readings"]}
    reported = [e["data"] for e in queue["sse"].of_type("reading")]
    assert len(reported) > 100
    for r in reported:
        row = stored.get(r["seq"])
        assert row is not None, f"reading seq {r['seq']} ({r['quantity']}) is not stored"
        for key in ("quantity", "value", "unit", "instrument", "kind", "step", "lab_time_s"):
            assert row[key] == r[key], (key, row[key], r[key])
    # and the run's counter agrees with storage
    assert queue["run"]["readings"] <= len(stored)


@pytest.mark.parametrize("dut", DEFAULT_DUTS)
def test_dut_against_truth(queue: dict[str, Any], truth_default: dict[str, Any],
                           lab: LabDaemon, dut: str) -> None:
    assert queue["result"] is not None, queue["run"]["failure_reason"]
    got = queue["result"]["duts"][dut]
    # what a substitution against the certificate reads when the standard has aged
    aged = truth_default["lamps"]["std_1"]["flux_lm"] / queue["std_now_lm"]
    flux_true = truth_default["lamps"][dut]["flux_lm"] * aged
    power_w = lab.rated_power_w()[dut]
    efficacy_true = flux_true / power_w
    vs = truth_default["duts"][dut]["vs"]["std_1"]
    eff_err = (got["efficacy_lm_per_w"] / efficacy_true - 1) * 100
    print(f"\n{dut}: flux {got['flux_lm']:.3f} lm (truth {flux_true}, "
          f"{(got['flux_lm'] / flux_true - 1) * 100:+.4f} %), efficacy "
          f"{got['efficacy_lm_per_w']:.4f} lm/W ({eff_err:+.4f} %), CCT {got['cct_k']:.2f} K "
          f"(truth {truth_default['duts'][dut]['cct_k']:.2f}), ks {got['ks']:.6f} "
          f"({vs['ks']:.6f}, {got['ks_source']}); standard aged by {(aged - 1) * 100:+.4f} %")
    assert abs(got["flux_lm"] / flux_true - 1) < FLUX_REL
    assert abs(got["efficacy_lm_per_w"] / efficacy_true - 1) < EFFICACY_REL
    assert abs(got["cct_k"] - truth_default["duts"][dut]["cct_k"]) < CCT_K
    for factor in ("ks", "F", "alpha_v", "cv"):
        assert abs(got[factor] / vs[factor] - 1) < FLUX_REL, factor
    # the stated expanded uncertainty covers the error to truth
    u = got["uncertainty"]
    assert 0 < u["U_k2_lm"] and abs(got["flux_lm"] - flux_true) < u["U_k2_lm"]


def test_readings_as_csv_match_json(lab: LabDaemon, queue: dict[str, Any]) -> None:
    import csv
    import io

    r = lab.api.request("GET", f"/runs/{queue['id']}/readings",
                        params={"limit": 10000}, headers={"Accept": "text/csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    csv.field_size_limit(2**31 - 1)  # spectra and checkpoints ride in the extra column
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [int(x["seq"]) for x in rows] == [x["seq"] for x in queue["readings"]]
    for x, y in zip(rows, queue["readings"], strict=True):
        if y["value"] is not None:
            assert float(x["value"]) == y["value"]
        assert json.loads(x["extra"]) == y["extra"]
