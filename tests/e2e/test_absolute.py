"""The second scenario (``small``: a 0.5 m sphere with an external reference source through a
precision aperture) through the absolute method (3.10)–(3.13), over REST against ``spherelab
sim --scenario small``; every DUT against ``spherelab sim truth --scenario small``.

Nothing of the reference flux is typed: Ev is measured with the reference photometer (its own
picoammeter; the operator places its head at the aperture and takes it away), A, ka and β come
from the uploaded ``external_aperture`` record, F_ref and F_DUT by (3.8) from the source's
spectrum measured with the spectroradiometer and the ``reference_photometer`` certificate."""

from __future__ import annotations

import subprocess
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from e2ekit import SPHERELAB, CalibrationOperator, LabDaemon, SseFollower, submit, wait_state

# typed inputs the absolute method no longer takes: each is measured or on record now
NOT_TYPED = ("reference_illuminance_lx", "aperture_area_m2", "ka", "beta", "F_ref",
             "reference_temperature_k", "ka_beta_u_rel", "flux_ref_u_rel")

FLUX_REL = 5e-4
EFFICACY_REL = 1e-3
# CCT: the spectrum is measured in the sphere with the DUT in it and corrected with the empty
# sphere's T_rel; the twin's spectral throughput depends on the load and the distribution
# (led_spot's is 0.54 % higher at 400 nm), a bias of up to 4.1 K that no correction of the
# product removes yet (a spectral self-absorption correction would), plus ~1 K of noise
CCT_K = 7.0


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabDaemon]:
    daemon = LabDaemon(tmp_path_factory.mktemp("e2e-small"), scenario="small")
    try:
        daemon.upload_calibrations()
        yield daemon
    finally:
        daemon.close()


@pytest.fixture(scope="module")
def operator(lab: LabDaemon) -> Iterator[CalibrationOperator]:
    op = CalibrationOperator(lab)
    yield op
    op.close()


@pytest.fixture(scope="module")
def absolute_run(lab: LabDaemon, operator: CalibrationOperator) -> dict[str, Any]:
    truth = lab.truth()
    duts = [n for n, lamp in truth["lamps"].items() if lamp["kind"] == "dut"]
    scen = tomllib.loads(Path(lab.station_doc["simulator"]["scenario_file"]).read_text())
    ext = scen["lamps"]["reference"]
    # what the lab types: its DUTs and where its beam first hits the wall (the set-up's
    # geometry); Ev, A, ka, β and F_ref are measured or on record
    params = {"duts": duts, "first_hit_theta_deg": ext["first_hit_theta_deg"],
              "first_hit_phi_deg": ext["first_hit_phi_deg"]}  # the shipped protocol defaults
    refused = lab.api.post("/protocols/validate", {"protocol": "absolute", "parameters": {
        **params, "reference_illuminance_lx": 2000.0}}, expect=200)
    # the sphere's T_rel measured (with the standard lamp's certificate and the
    # spectroradiometer's): the reference source's measured spectrum is divided by it
    std = next(n for n, lamp in truth["lamps"].items() if lamp["kind"] == "standard")
    t_rel_run = submit(lab.api, "spectral_throughput", {"standard_lamp": std})
    t_rel_state = wait_state(lab.api, t_rel_run, timeout_s=400)
    assert t_rel_state["state"] == "completed", t_rel_state["failure_reason"]
    report = lab.api.post("/protocols/validate", {"protocol": "absolute",
                                                   "parameters": params}, expect=200)
    run_id = submit(lab.api, "absolute", params)
    sse = SseFollower(lab.api, run_id)
    run = wait_state(lab.api, run_id, timeout_s=400)
    sse.wait(30)
    sse.close()
    return {"truth": truth, "duts": duts, "run": run, "report": report, "sse": sse,
            "result": lab.api.get(f"/runs/{run_id}/result") if run["state"] == "completed"
            else None, "scenario": scen, "refused": refused, "prompts": list(operator.prompts),
            "t_rel_run": t_rel_run}


def test_absolute_run_completes(absolute_run: dict[str, Any]) -> None:
    assert absolute_run["report"]["valid"], absolute_run["report"]["problems"]
    assert absolute_run["run"]["state"] == "completed", absolute_run["run"]["failure_reason"]
    states = absolute_run["sse"].states()
    assert states[0] == "queued" and states[-1] == "completed"


def test_every_dut_against_truth(absolute_run: dict[str, Any]) -> None:
    assert absolute_run["result"] is not None, absolute_run["run"]["failure_reason"]
    truth = absolute_run["truth"]
    for dut in absolute_run["duts"]:
        got = absolute_run["result"]["duts"][dut]
        t = truth["duts"][dut]["absolute"]["reference"]
        lamp = absolute_run["scenario"]["lamps"][dut]
        flux_true = truth["lamps"][dut]["flux_lm"]
        eff_true = flux_true / (lamp["rated_current_a"] * lamp["rated_voltage_v"])
        err = got["flux_lm"] / flux_true - 1
        print(f"\n{dut}: {got['flux_lm']:.4f} lm ({err * 100:+.4f} %), efficacy "
              f"{got.get('efficacy_lm_per_w')} (truth {eff_true:.4f}), CCT {got.get('cct_k')}"
              f" (truth {truth['duts'][dut]['cct_k']:.2f})")
        assert abs(err) < FLUX_REL
        assert abs(got["efficacy_lm_per_w"] / eff_true - 1) < EFFICACY_REL
        assert abs(got["cct_k"] - truth["duts"][dut]["cct_k"]) < CCT_K
        assert abs(got["ks"] / t["ks"] - 1) < FLUX_REL
        assert abs(got["alpha_v"] / t["alpha_v"] - 1) < FLUX_REL
        # measured: Ev by the reference photometer (noise, dark), F_ref and F_DUT by (3.8) from
        # the source's measured spectrum, against the twin's noise-free values
        print(f"  Φ_ref {got['flux_ref_lm']:.6f} lm (twin {t['flux_ref_lm']:.6f}), F_ref "
              f"{got['F_ref']:.6f} (twin {t['F_ref']:.6f}), F {got['F']:.6f} (twin "
              f"{t['F_dut']:.6f}), ka {got['ka']}, β {got['beta']}")
        assert abs(got["flux_ref_lm"] / t["flux_ref_lm"] - 1) < 3e-4
        assert abs(got["F_ref"] / t["F_ref"] - 1) < 2e-4
        assert abs(got["F"] / t["F_dut"] - 1) < 3e-4
        assert (got["ka"], got["beta"]) == (t["ka"], t["beta"])  # the record's


def test_the_budget_takes_each_measured_input(absolute_run: dict[str, Any]) -> None:
    assert absolute_run["result"] is not None, absolute_run["run"]["failure_reason"]
    for dut in absolute_run["duts"]:
        got = absolute_run["result"]["duts"][dut]
        names = {c["name"]: c for c in got["uncertainty"]["components"]}
        for part in ("A (aperture certificate)", "ka (external_aperture record)",
                     "β (external_aperture record)", "F_ref (3.8, reference photometer)"):
            assert names[part]["u_relative"] > 0, (dut, part)
        assert "ka·β·F_ref" not in names
        ev = {s["name"]: s["u_relative"] for s in names["flux_std"]["sources"]}
        assert any(k.startswith("Ev type A") and u > 0 for k, u in ev.items()), ev
        assert ev["Ev: reference photometer responsivity (certificate)"] == 0.002
        src = got["correction_sources"]
        assert {r["record"] for r in src["flux_ref"]["records"]} == {"reference_photometer",
                                                                      "external_aperture"}
        assert src["F"]["calibration_source"]["kind"] == "measured"
        used = got["provenance"]["calibrations"]
        assert used["sphere_t_rel"]["source"] == f"run:{absolute_run['t_rel_run']}"
        for kind in ("reference_photometer", "external_aperture"):
            assert used[kind]["source"] == "upload", used[kind]


def test_the_operator_placed_and_removed_the_reference_head(absolute_run: dict[str, Any]
                                                            ) -> None:
    prompts = absolute_run["prompts"]
    placed = [i for i, p in enumerate(prompts) if p.startswith("place the reference photometer")]
    removed = [i for i, p in enumerate(prompts) if p.startswith("take the reference photometer")]
    assert len(placed) == len(removed) == 1 and placed[0] < removed[0], prompts


def test_typed_reference_inputs_are_refused(absolute_run: dict[str, Any]) -> None:
    # Ev is measured now: a typed reference_illuminance_lx is an unknown parameter
    refused = absolute_run["refused"]
    assert not refused["valid"]
    assert any("reference_illuminance_lx" in str(p) for p in refused["problems"]), refused
    definition = tomllib.loads((Path(__file__).parents[2] / "protocols" / "definitions"
                                / "absolute.toml").read_text())
    assert not set(NOT_TYPED) & set(definition["parameters"])


def test_station_file_of_small_scenario_is_served_as_written(lab: LabDaemon) -> None:
    # the daemon takes the station file `spherelab sim --scenario small` writes, unedited
    # (it once refused its [lamps.reference] kind = "external"; fixed in fe45e86)
    assert lab.station_edits == []
    r = subprocess.run([str(SPHERELAB), "check-config", "--station", str(lab.station)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout
