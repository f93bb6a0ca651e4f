"""The absolute method (3.10)–(3.13) on the ``small`` lab from a blank calibration store, over
REST only: ``spherelab sim --scenario small --calibrations certificates`` gives the station only
what a lab receives from outside (the standard lamp's certificate, the photometer's s_rel, the
spectroradiometer's responsivity, the sphere's drawing, the reference photometer's certificate,
the ``external_aperture`` record: the aperture's area from its certificate, ka and β the lab's
characterisation of its set-up — the twin's values, labelled so per field); the absolute dry run
is refused naming the records it lacks; the lab measures them with ``srdf_scan`` (the beam lamp
on the stage), ``fisheye_calibration`` (checkerboard poses and the flat-field scan, which
:class:`CalibrationOperator` does at the simulator's control side) and ``spectral_throughput``, each
at its shipped defaults; then ``absolute`` of both DUTs, ks from the fisheye (``ks_source =
"auto"``), judged against the twin's truth (``GET /truth`` on the control endpoint, read by this
test only), and every result names the records those runs produced."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from e2ekit import CalibrationOperator, LabDaemon, run_attended

FLUX_REL = 1e-3  # the issue's "within 0.1 % of the truth" from measured records only
PRODUCES = {"srdf_scan": ["srdf"], "fisheye_calibration": ["camera_intrinsics", "flat_field"],
            "spectral_throughput": ["sphere_t_rel"]}


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabDaemon]:
    daemon = LabDaemon(tmp_path_factory.mktemp("e2e-small-blank"), scenario="small",
                       calibrations="certificates")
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
    """The whole sequence once per module: the refused dry run, the three calibration runs, the
    absolute run, and the truth."""
    t0 = time.monotonic()
    truth = lab.control.get("/truth")
    duts = sorted(n for n, lamp in truth["lamps"].items() if lamp["kind"] == "dut")
    std = next(n for n, lamp in truth["lamps"].items() if lamp["kind"] == "standard")
    # what the lab types: its DUTs and where its beam first hits the wall (the set-up's
    # geometry, from the port drawing); fisheye_calibration takes the sphere's radius from the
    # station's sphere_geometry record (its shipped default)
    params = {"duts": duts, "first_hit_theta_deg": 90.0, "first_hit_phi_deg": -45.0}
    out: dict[str, Any] = {"truth": truth, "duts": duts, "calibrations": {},
                           "refused": lab.api.post("/protocols/validate", {
                               "protocol": "absolute", "parameters": params}, expect=200)}
    for protocol, p, timeout_s in (
            ("srdf_scan", {"unattended": True}, 1800),
            ("fisheye_calibration", {}, 900),
            ("spectral_throughput", {"standard_lamp": std, "unattended": True}, 600)):
        got = run_attended(lab, operator, protocol, p, timeout_s)
        out["calibrations"][protocol] = got
        assert got["run"]["state"] == "completed", (protocol, got["run"]["failure_reason"])
    out["absolute"] = ab = run_attended(lab, operator, "absolute", params, 900)
    out["result"] = (lab.api.get(f"/runs/{ab['id']}/result")
                     if ab["run"]["state"] == "completed" else None)
    out["truth_srdf"] = lab.control.get("/truth/srdf")
    out["prompts"] = list(operator.prompts)
    out["wall_s"] = time.monotonic() - t0
    print(f"\nsmall blank-store sequence: {out['wall_s']:.0f} s wall; " + "; ".join(
        f"{p} {g['wall_s']:.0f} s wall / {g['lab_s'] / 3600:.2f} lab-h (estimate "
        f"{(g['report'].get('estimated_lab_duration_s') or 0) / 3600:.2f} lab-h)"
        for p, g in [*out["calibrations"].items(), ("absolute", ab)]))
    return out


def _produced(lab: LabDaemon, blank: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out = {}
    for protocol, kinds in PRODUCES.items():
        rid = blank["calibrations"][protocol]["id"]
        for kind in kinds:
            mine = [c for c in lab.api.get(f"/calibrations/{kind}")
                    if (c.get("provenance") or {}).get("run") == rid]
            assert len(mine) == 1, (kind, protocol, mine)
            out[kind] = mine[0]
    return out


def test_the_station_holds_only_outside_records(lab: LabDaemon) -> None:
    kinds = {str(k).split(".")[0] for k in lab.station_doc.get("calibrations", {})}
    assert kinds == {"photometer_s_rel", "reference_photometer", "external_aperture",
                     "sphere_geometry", "standard_lamps", "spectrometers"}, kinds
    for kind in ("srdf", "sphere_t_rel", "camera_intrinsics", "flat_field"):
        assert lab.api.get(f"/calibrations/{kind}") == [], kind


def test_the_dry_run_is_refused_naming_the_missing_records(blank: dict[str, Any]) -> None:
    report = blank["refused"]
    assert not report["valid"]
    named = [p["message"] for p in report["problems"] if p["parameter"] == "calibrations"]
    for kind, protocol in (("srdf", "srdf_scan"), ("sphere_t_rel", "spectral_throughput")):
        assert sum(bool(re.search(rf"\b{kind}\b", m)) for m in named) == 1, (kind, named)
        assert any(kind in m and protocol in m for m in named), (kind, named)
    for kind in ("photometer_s_rel", "reference_photometer", "external_aperture"):
        assert not any(kind in m for m in named), (kind, named)  # on file


@pytest.mark.parametrize("protocol", list(PRODUCES))
def test_each_calibration_run_completes_and_stores_its_records(
        lab: LabDaemon, blank: dict[str, Any], protocol: str) -> None:
    got = blank["calibrations"][protocol]
    assert got["run"]["state"] == "completed", got["run"]["failure_reason"]
    assert got["sse"].states()[-1] == "completed"
    assert set(_produced(lab, blank)) >= set(PRODUCES[protocol])


def _at(truth: dict[str, Any], theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    th = np.asarray(truth["theta_deg"])
    ph = np.asarray(truth["phi_deg"])
    i = np.searchsorted(th, theta)
    j = np.searchsorted(ph, phi % 360.0)
    assert np.allclose(th[i], theta) and np.allclose(ph[j], phi % 360.0)
    return np.asarray(truth["srdf"])[i, j]


def test_the_measured_srdf_is_the_twins_within_its_stated_uncertainty(
        lab: LabDaemon, blank: dict[str, Any]) -> None:
    rec_id = _produced(lab, blank)["srdf"]["id"]
    rec = lab.api.get(f"/calibrations/srdf/{rec_id}")["payload"]
    truth = blank["truth_srdf"]
    tt, pp = np.meshgrid(rec["theta_deg"], rec["phi_deg"], indexing="ij")
    err = np.asarray(rec["srdf"]) - _at(truth, tt, pp)
    u = np.asarray(rec["u_srdf"])
    scan = rec["scan"]
    ts, ps = np.meshgrid(scan["theta_deg"], scan["phi_deg"], indexing="ij")
    err_s = np.asarray(scan["srdf"]) - _at(truth, ts, ps)
    u_s = np.asarray(scan["u_srdf"])
    one = np.ones(err_s.shape, bool)  # a pole is one wall point, however many φ repeat it
    one[0, 1:] = one[-1, 1:] = False
    err_s, u_s = err_s[one], u_s[one]
    print(f"\nsrdf_scan on small: scanned cells ≤ u {np.mean(abs(err_s) <= u_s):.3f}, ≤ 2u "
          f"{np.mean(abs(err_s) <= 2 * u_s):.3f} (median u {np.median(u_s):.2e}, rms error "
          f"{np.sqrt(np.mean(err_s ** 2)):.2e}); record grid ≤ 2u "
          f"{np.mean(abs(err) <= 2 * u):.3f}; drift {rec['drift_rel']:+.4f}")
    assert np.mean(abs(err_s) <= 2 * u_s) >= 0.95
    assert np.mean(abs(err) <= 2 * u) >= 0.95
    assert np.median(u_s) <= 2.0 * np.sqrt(np.mean(err_s ** 2))  # not inflated past meaning
    assert rec["coverage_fraction"] == 1.0


def test_absolute_run_completes(blank: dict[str, Any]) -> None:
    run = blank["absolute"]["run"]
    assert run["state"] == "completed", run["failure_reason"]
    prompts = blank["prompts"]
    assert sum(p.startswith("place the reference photometer") for p in prompts) == 1, prompts


@pytest.mark.parametrize("dut", ["led_narrow", "led_small"])
def test_dut_within_0_1_percent_from_measured_records(lab: LabDaemon, blank: dict[str, Any],
                                                     dut: str) -> None:
    assert blank["result"] is not None, blank["absolute"]["run"]["failure_reason"]
    assert dut in blank["duts"]
    got = blank["result"]["duts"][dut]
    truth = blank["truth"]
    flux_true = truth["lamps"][dut]["flux_lm"]
    t = truth["duts"][dut]["absolute"]["reference"]
    err = got["flux_lm"] / flux_true - 1
    ks_method = got["correction_sources"]["ks"]["method"]
    print(f"\n{dut}: flux {got['flux_lm']:.4f} lm (truth {flux_true:.4f}, {100 * err:+.4f} %), "
          f"ks {got['ks']:.6f} (twin {t['ks']:.6f}, {100 * (got['ks'] / t['ks'] - 1):+.4f} %, "
          f"{ks_method}), K_ext {got['srdf_ext']:.6f}, αv {got['alpha_v']:.6f} (twin "
          f"{t['alpha_v']:.6f}), F {got['F']:.6f} (twin {t['F_dut']:.6f}), F_ref "
          f"{got['F_ref']:.6f} (twin {t['F_ref']:.6f})")
    assert abs(err) < FLUX_REL
    assert ks_method == "fisheye"  # ks_source = "auto" with a calibrated camera
    assert got["ks_source"] == "fisheye"  # named at the top, as a substitution result does
    # the result names the records the calibration runs produced, by id
    used = got["provenance"]["calibrations"]
    for kind, rec in _produced(lab, blank).items():
        assert used[kind]["id"] == rec["id"], (kind, used.get(kind))
        assert used[kind]["source"] == f"run:{rec['provenance']['run']}"
        assert used[kind]["payload_sha256"] == rec["payload_sha256"]
    for kind in ("photometer_s_rel", "reference_photometer", "external_aperture"):
        assert used[kind]["source"] == "station", (kind, used[kind])
    # the one record part characterised by the twin says so: ka and β of external_aperture
    labelled = {k for k, m in used.items() if m.get("label") == "virtual-lab-truth"}
    assert labelled <= {"external_aperture"}, used
