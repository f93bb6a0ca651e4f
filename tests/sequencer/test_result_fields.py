"""A DUT's complete result from a real sequencer run (the one-DUT substitution protocol on the
virtual lab): the calibrated spectrum integrates to the reported flux, the colour rendition is
colour-science's on that spectrum, the electrical values are the journaled supply readbacks,
the stabilisation trace satisfies the rule it reports, every correction names its sources —
and the result validates against the API's ``DutResult`` with no undocumented field."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pydantic import BaseModel

from spherelab.daemon.api.models import DutResult, RunResult
from spherelab.daemon.sequencer import wait_for

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import colour

FAST = {"stabilise_limit_rel": 0.0005, "stabilise_interval_s": 60.0,
        "stabilise_window_s": 600.0, "stabilise_n": 20, "readings_n": 20,
        "readings_bursts": 2}


@pytest.fixture(scope="module")
def run(default_lab):
    dut = default_lab.rig.lab.lamps_of_kind("dut")[0]
    rid = default_lab.submit("dut", standard_lamp="std_1", dut=dut, **FAST)
    state = wait_for(default_lab.store, rid, ("completed", "failed", "aborted"), 300)
    assert state["state"] == "completed", state["failure_reason"]
    result = default_lab.store.get_result(rid)
    return rid, dut, result, result["duts"][dut]


def v_lambda(wl):
    sd = colour.colorimetry.SDS_LEFS_PHOTOPIC["CIE 1924 Photopic Standard Observer"]
    return np.interp(wl, sd.wavelengths, sd.values, left=0.0, right=0.0)


def test_spectrum_integrates_to_the_reported_flux(run):
    _, _, _, r = run
    s = r["spectral_radiant_flux"]
    wl = np.asarray(s["wavelength_nm"])
    values = np.asarray(s["values"])
    assert s["unit"] == "W/nm" and s["absolute_scale"] == "scaled_to_flux_lm"
    assert np.allclose(np.diff(wl), 1.0) and wl[0] <= 380 and wl[-1] >= 780
    assert values.min() >= 0 and values.max() > 0
    flux = 683.0 * np.sum((values * v_lambda(wl))[1:] + (values * v_lambda(wl))[:-1]) / 2
    assert flux == pytest.approx(r["flux_lm"], rel=1e-4)
    # the level is W/nm: the radiant flux of a white LED is a few mW per lumen
    assert 1e-3 < np.sum(values) / r["flux_lm"] < 6e-3


def test_colour_rendition_is_colour_science_on_the_result_spectrum(run):
    _, _, _, r = run
    s = r["spectral_radiant_flux"]
    sd = colour.SpectralDistribution(s["values"], s["wavelength_nm"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tm = colour.colour_fidelity_index(sd.copy(), additional_data=True,
                                          method="ANSI/IES TM-30-18")
        cri = colour.colour_rendering_index(sd.copy(), additional_data=True)
    t = r["tm30"]
    assert t["rf"] == pytest.approx(tm.R_f, rel=1e-9)
    assert t["rg"] == pytest.approx(tm.R_g, rel=1e-9)
    assert t["rf_hj"] == pytest.approx(list(tm.R_fs), rel=1e-9)
    assert t["rcs_hj"] == pytest.approx(list(tm.R_cs), rel=1e-9, abs=1e-9)
    assert t["rhs_hj"] == pytest.approx(list(tm.R_hs), rel=1e-9, abs=1e-12)
    assert 50 < t["rf"] <= 100 and 60 < t["rg"] < 140
    assert r["ra"] == pytest.approx(cri.Q_a, rel=1e-9)
    assert r["ri"] == pytest.approx({f"R{i}": cri.Q_as[i].Q_a for i in range(1, 15)},
                                    rel=1e-9, abs=1e-9)
    assert r["r9"] == r["ri"]["R9"]


def test_uv_prime_follows_from_xy(run):
    _, _, _, r = run
    x, y = r["chromaticity_xy"]
    d = -2 * x + 12 * y + 3
    assert r["chromaticity_uv_prime"] == pytest.approx([4 * x / d, 9 * y / d], rel=1e-12)


def test_electrical_values_are_the_journaled_supply_readbacks(default_lab, run):
    rid, dut, _, r = run
    rows = default_lab.store.readings(rid, quantity=f"supply.duts.{dut}", limit=1000)
    assert len(rows) == FAST["readings_bursts"] == len(r["supply_readbacks"])
    for row, rb in zip(rows, r["supply_readbacks"], strict=True):
        assert rb["voltage_v"] == row["extra"]["voltage_v"]
        assert rb["current_a"] == row["extra"]["current_a"]
        assert rb["power_w"] == pytest.approx(row["value"], rel=1e-12)
    assert r["voltage_v"] == pytest.approx(np.mean([row["extra"]["voltage_v"] for row in rows]))
    assert r["current_a"] == pytest.approx(np.mean([row["extra"]["current_a"] for row in rows]))
    assert r["power_w"] == pytest.approx(np.mean([row["value"] for row in rows]))
    assert r["power_w"] == pytest.approx(r["voltage_v"] * r["current_a"], rel=1e-3)


def test_ambient_is_the_climate_reading_of_the_dut_readings(default_lab, run):
    rid, dut, _, r = run
    rows = [row for row in default_lab.store.readings(rid, quantity="ambient_temperature")
            if row["step"].endswith(f"-readings[duts.{dut}]")]
    assert rows, "no ambient reading journaled with the DUT's readings"
    assert r["ambient_temperature_c"] == rows[-1]["value"]


def test_stabilisation_trace_satisfies_the_rule_it_reports(default_lab, run):
    rid, dut, _, r = run
    st = r["stabilisation"]
    rule, trace = st["rule"], st["trace"]
    assert st["stable"] is True
    assert rule["limit_rel"] == FAST["stabilise_limit_rel"]
    assert rule["window_s"] == FAST["stabilise_window_s"]
    t = np.asarray(trace["lab_time_s"])
    light = np.asarray(trace["photocurrent_a"])
    power = np.asarray(trace["power_w"])
    assert len(t) == len(light) == len(power) == st["points"]
    assert np.all(np.diff(t) > 0)
    assert t[-1] - t[0] >= rule["window_s"]
    last = t >= t[-1] - rule["window_s"] - 1e-9
    assert last.sum() >= rule["min_points"]
    spread = np.ptp(light[last]) / abs(light[last].mean())
    p_spread = np.ptp(power[last]) / abs(power[last].mean())
    assert spread <= rule["limit_rel"] and p_spread <= rule["power_limit_rel"]
    assert spread == pytest.approx(st["final_spread_rel"], rel=1e-12)
    assert p_spread == pytest.approx(st["final_power_spread_rel"], rel=1e-12)
    # the trace is what the step journaled: one burst per point
    rows = [row for row in default_lab.store.readings(
        rid, quantity="stabilisation_photocurrent", limit=10000)
        if row["step"].endswith(f"-stabilise[duts.{dut}]")]
    assert len(rows) == len(light)
    assert [np.mean(row["extra"]["readings_a"]) for row in rows] == pytest.approx(
        list(light), rel=1e-12)


def test_every_correction_names_its_sources(run):
    _, dut, _, r = run
    src = r["correction_sources"]

    def names(part):
        return {rec["record"] for rec in src[part]["records"]}

    def keys(part):
        return {m["state_key"] for m in src[part]["measurements"]}

    assert names("flux_std") == {"standard_lamp.std_1"}
    assert src["ks"]["method"] == r["ks_source"] == "distribution record"
    assert names("ks") == {"srdf", "standard_lamp.std_1", f"distribution.{dut}"}
    assert names("F") == {"photometer_s_rel", "sphere_t_rel", "standard_lamp.std_1"}
    assert keys("F") == {"dark.spectrum", "spectra.calibration", f"spectra.dut.{dut}"}
    assert keys("alpha_v") == {"aux.std_1", f"aux.{dut}"}
    assert all(src[p]["applied"] for p in ("ks", "F", "alpha_v"))
    # the records' identifiers travel with them (here: the virtual lab's provenance)
    assert all(rec["provenance"]["source"] for p in ("ks", "F") for rec in src[p]["records"])
    dut_spectrum = next(m for m in src["F"]["measurements"]
                        if m["state_key"] == f"spectra.dut.{dut}")
    assert dut_spectrum["integration_time_us"] > 0 and dut_spectrum["scans"] > 0


def test_the_public_contract_is_unchanged(run):
    _, _, _, r = run
    for key in ("flux_lm", "efficacy_lm_per_w", "ks", "F", "alpha_v", "cv", "cct_k"):
        assert isinstance(r[key], float)
    assert r["cv"] == pytest.approx(r["ks"] * r["F"] * r["alpha_v"])
    assert r["efficacy_lm_per_w"] == pytest.approx(r["flux_lm"] / r["power_w"])
    assert r["uncertainty"]["U_k2_lm"] == pytest.approx(2 * r["uncertainty"]["u_c_lm"])
    u = r["uncertainty"]
    for c in u["components"]:
        assert {"name", "value", "u", "evaluation", "sensitivity", "contribution",
                "share_percent"} <= set(c)
    assert {c["name"] for c in u["components"]} >= {"ks", "F", "alpha_v", "i_dut", "i_std",
                                                     "flux_std"}
    assert isinstance(u["correlations"], list)
    assert {"trials", "interval_95_lm", "U_k2_lm"} <= set(u["monte_carlo"])
    assert u["monte_carlo"]["disagrees"] is False


def undocumented(model: BaseModel, path: str = "") -> list[str]:
    """Every field of a validated tree that its model does not declare."""
    out = [f"{path}.{k}" for k in (model.model_extra or {})]
    for name in type(model).model_fields:
        value = getattr(model, name)
        items = value if isinstance(value, list) else [value]
        for i, item in enumerate(items):
            if isinstance(item, BaseModel):
                out += undocumented(item, f"{path}.{name}" + (f"[{i}]" if items is value
                                                              else ""))
    return out


def test_the_result_validates_strictly_against_dut_result(run):
    rid, dut, result, r = run
    model = DutResult.model_validate(r, strict=True)
    assert undocumented(model) == []
    assert model.tm30 is not None and len(model.tm30.rcs_hj) == 16
    assert model.ri is not None and model.ri.R9 == r["r9"]
    whole = RunResult.model_validate({"id": rid, **result})
    assert whole.duts is not None and undocumented(whole.duts[dut]) == []
    # and the OpenAPI schema documents the new fields
    props = DutResult.model_json_schema()["properties"]
    for key in ("voltage_v", "current_a", "chromaticity_uv_prime", "ri", "tm30",
                "spectral_radiant_flux", "ambient_temperature_c", "stabilisation",
                "correction_sources"):
        assert props[key].get("description") or "$ref" in str(props[key]), key


def test_absolute_method_result_is_complete_too(tmp_path):
    """The absolute method (small scenario, one DUT): the same fields, its own sources."""
    from labkit import Lab

    lab = Lab(tmp_path, scenario="small", seed=3)
    try:
        dut = lab.rig.lab.lamps_of_kind("dut")[0]
        ext = lab.rig.lab.lamp("reference")
        rid = lab.submit(
            "absolute", duts=[dut], first_hit_theta_deg=ext.first_hit_theta_deg,
            first_hit_phi_deg=ext.first_hit_phi_deg, **FAST)
        state = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert state["state"] == "completed", state["failure_reason"]
        r = lab.store.get_result(rid)["duts"][dut]
    finally:
        lab.close()
    model = DutResult.model_validate(r, strict=True)
    assert undocumented(model) == []
    s = r["spectral_radiant_flux"]
    wl, values = np.asarray(s["wavelength_nm"]), np.asarray(s["values"])
    flux = 683.0 * np.sum((values * v_lambda(wl))[1:] + (values * v_lambda(wl))[:-1]) / 2
    assert flux == pytest.approx(r["flux_lm"], rel=1e-4)
    assert r["stabilisation"]["stable"] is True
    assert r["voltage_v"] > 0 and r["current_a"] > 0 and r["ambient_temperature_c"] is not None
    src = r["correction_sources"]
    assert set(src) == {"flux_ref", "i_ref", "ka_beta", "F_ref", "ks", "F", "alpha_v"}
    assert src["F"]["calibration_source"]["kind"] == "measured"
    assert {r["record"] for r in src["flux_ref"]["records"]} == {"reference_photometer",
                                                                  "external_aperture"}
    assert {m["state_key"] for m in src["alpha_v"]["measurements"]} == {"aux.empty",
                                                                          f"aux.{dut}"}
    assert len(r["tm30"]["rf_hj"]) == 16 and set(r["ri"]) == {f"R{i}" for i in range(1, 15)}
