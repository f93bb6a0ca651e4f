"""Traceable results from a blank calibration store, over REST only: ``spherelab sim
--calibrations certificates`` gives the station only what a lab receives from outside (the
standard lamp's certificate, the photometer's s_rel, the spectroradiometer's responsivity, the
sphere's drawing); the substitution's dry run is refused naming the records it lacks; the lab
measures them with ``srdf_scan``, ``fisheye_calibration`` and ``spectral_throughput`` (their
shipped defaults, unattended where the protocol allows it — the fisheye's geometric half needs
an operator to show the checkerboard, which :class:`CalibrationOperator` does at the simulator's
control side); then the substitution of the four DUTs is judged against the twin's truth, which
only this test reads (``GET /truth`` on the simulator's control endpoint), and every result
names the records those runs produced."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest
from e2ekit import (
    DEFAULT_DUTS,
    CalibrationOperator,
    LabDaemon,
    run_attended,
)

FLUX_REL = 5e-4
KS_REL = 5e-4
F_ABS = 1e-4
# what the calibration runs produce, by protocol: (the kind GET /calibrations/{kind} lists)
PRODUCES = {"srdf_scan": ["srdf"], "fisheye_calibration": ["camera_intrinsics", "flat_field"],
            "spectral_throughput": ["sphere_t_rel"]}
SUBSTITUTION = {"standard_lamp": "std_1", "duts": DEFAULT_DUTS, "unattended": True}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabDaemon]:
    daemon = LabDaemon(tmp_path_factory.mktemp("e2e-blank"), calibrations="certificates")
    try:
        yield daemon
    finally:
        daemon.close()


@pytest.fixture(scope="module")
def operator(lab: LabDaemon) -> Iterator[CalibrationOperator]:
    op = CalibrationOperator(lab)
    yield op
    op.close()


@pytest.fixture(scope="module")
def blank(lab: LabDaemon, operator: CalibrationOperator) -> dict[str, Any]:
    """The whole sequence once per module: the refused dry run, the three calibration runs,
    the substitution, and the truth before and after."""
    t0 = time.monotonic()
    out: dict[str, Any] = {"truth_before": lab.control.get("/truth"),
                           "refused": lab.api.post("/protocols/validate", {
                               "protocol": "substitution", "parameters": SUBSTITUTION},
                               expect=200),
                           "calibrations": {}}
    for protocol, params, timeout_s in (
            ("srdf_scan", {"unattended": True}, 1500),
            ("fisheye_calibration", {}, 900),
            ("spectral_throughput", {"standard_lamp": "std_1", "unattended": True}, 600)):
        got = run_attended(lab, operator, protocol, params, timeout_s)
        out["calibrations"][protocol] = got
        assert got["run"]["state"] == "completed", (protocol, got["run"]["failure_reason"])
    out["substitution"] = sub = run_attended(lab, operator, "substitution", SUBSTITUTION, 900)
    out["result"] = (lab.api.get(f"/runs/{sub['id']}/result")
                     if sub["run"]["state"] == "completed" else None)
    # the standard lamp ages while it burns: its present flux says how far its certificate is
    out["truth_after"] = lab.control.get("/truth")
    out["wall_s"] = time.monotonic() - t0
    print(f"\nblank-store sequence: {out['wall_s']:.0f} s wall; " + "; ".join(
        f"{p} {g['wall_s']:.0f} s wall / {g['lab_s'] / 3600:.2f} lab-h"
        for p, g in [*out["calibrations"].items(), ("substitution", sub)]))
    return out


def test_the_station_holds_only_certificates(lab: LabDaemon) -> None:
    kinds = {str(k).split(".")[0] for k in lab.station_doc.get("calibrations", {})}
    assert not kinds & {"srdf", "sphere_t_rel", "camera_intrinsics", "flat_field"}, kinds
    for kind in ("srdf", "sphere_t_rel", "camera_intrinsics", "flat_field"):
        assert lab.api.get(f"/calibrations/{kind}") == [], kind
    # what the station file does hold is listed, as the record a run starting now uses
    (s_rel,) = lab.api.get("/calibrations/photometer_s_rel")
    assert s_rel["source"] == "station" and s_rel["id"] is None, s_rel
    assert s_rel["current"] and s_rel["superseded_by"] is None and not s_rel["expired"]
    assert s_rel["slot"] == "photometer_s_rel" and len(s_rel["payload_sha256"]) == 64


def test_the_dry_run_is_refused_naming_the_missing_records(blank: dict[str, Any]) -> None:
    report = blank["refused"]
    assert not report["valid"]
    named = [p["message"] for p in report["problems"] if p["parameter"] == "calibrations"]
    for kind in ("srdf", "sphere_t_rel"):  # one problem per missing record, naming its kind
        assert sum(bool(re.search(rf"\b{kind}\b", m)) for m in named) == 1, (kind, named)
    assert not any("photometer_s_rel" in m for m in named), named  # its certificate is on file
    # and it says how to get each: the protocol that measures it (GET /protocols declares it)
    for kind, protocol in (("srdf", "srdf_scan"), ("sphere_t_rel", "spectral_throughput")):
        assert any(kind in m and protocol in m for m in named), (kind, named)


@pytest.mark.parametrize("protocol", list(PRODUCES))
def test_each_calibration_run_stores_its_records_with_its_id(
        lab: LabDaemon, blank: dict[str, Any], protocol: str) -> None:
    got = blank["calibrations"][protocol]
    assert got["run"]["state"] == "completed", got["run"]["failure_reason"]
    assert got["sse"].states()[-1] == "completed"
    for kind in PRODUCES[protocol]:
        mine = [c for c in lab.api.get(f"/calibrations/{kind}")
                if (c.get("provenance") or {}).get("run") == got["id"]]
        assert len(mine) == 1, (kind, lab.api.get(f"/calibrations/{kind}"))


def _produced(lab: LabDaemon, blank: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {}
    for protocol, kinds in PRODUCES.items():
        rid = blank["calibrations"][protocol]["id"]
        for kind in kinds:
            out[kind] = next(c for c in lab.api.get(f"/calibrations/{kind}")
                             if (c.get("provenance") or {}).get("run") == rid)
    return out


def test_substitution_completes(blank: dict[str, Any]) -> None:
    run = blank["substitution"]["run"]
    assert run["state"] == "completed", run["failure_reason"]


@pytest.mark.parametrize("dut", DEFAULT_DUTS)
def test_dut_against_truth_with_measured_records(lab: LabDaemon, blank: dict[str, Any],
                                                 dut: str) -> None:
    assert blank["result"] is not None, blank["substitution"]["run"]["failure_reason"]
    got = blank["result"]["duts"][dut]
    before, after = blank["truth_before"], blank["truth_after"]
    # what a substitution against the certificate reads when the standard has aged
    aged = before["lamps"]["std_1"]["flux_lm"] / after["lamps"]["std_1"]["flux_lm"]
    flux_true = after["lamps"][dut]["flux_lm"] * aged
    vs = after["duts"][dut]["vs"]["std_1"]
    err = got["flux_lm"] / flux_true - 1
    print(f"\n{dut}: flux {got['flux_lm']:.3f} lm ({100 * err:+.4f} %), ks {got['ks']:.6f} "
          f"(truth {vs['ks']:.6f}, {100 * (got['ks'] / vs['ks'] - 1):+.4f} %, "
          f"{got['ks_source']}), F {got['F']:.6f} (truth {vs['F']:.6f}, "
          f"{got['F'] - vs['F']:+.2e})")
    assert abs(err) < FLUX_REL
    assert abs(got["ks"] / vs["ks"] - 1) < KS_REL
    assert abs(got["F"] - vs["F"]) < F_ABS
    # the result names the records the calibration runs produced, by id
    used = got["provenance"]["calibrations"]
    for kind, rec in _produced(lab, blank).items():
        assert used[kind]["id"] == rec["id"], (kind, used.get(kind))
        assert used[kind]["source"] == f"run:{rec['provenance']['run']}"
        assert used[kind]["payload_sha256"] == rec["payload_sha256"]
    assert used["photometer_s_rel"]["source"] == "station"
    assert not any(m.get("label") == "virtual-lab-truth" for m in used.values()), used
