"""The absolute method's measured inputs (3.8), (3.10)–(3.11): F_ref from the reference source's
measured spectrum against an independent computation, Ev from the reference photometer's
readings, and the typed errors when the reference photometer or its records are missing."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.integrate import simpson

from spherelab.photometry.cie import v_lambda
from spherelab.protocols import compute, steps
from spherelab.protocols.context import CalibrationMissing, StepFailed

WL = np.arange(360.0, 831.0, 1.0)  # the records' grid
PIXELS = np.linspace(340.0, 1000.0, 2048)  # the spectroradiometer's pixels


def _planck(wl_nm: np.ndarray, t_k: float, c2: float = 1.4388e-2) -> np.ndarray:
    lam = wl_nm * 1e-9
    return 1.0 / (lam**5 * np.expm1(c2 / (lam * t_k)))


def _illuminant_a(wl_nm: np.ndarray) -> np.ndarray:
    """CIE illuminant A by its defining formula (CIE 15): 100 at 560 nm, c2 = 1.435e-2 m·K,
    2848 K — written out here, not photometry.cie's."""
    c = 1.435e7  # nm·K
    return 100.0 * (560.0 / wl_nm) ** 5 * (math.expm1(c / (2848.0 * 560.0))
                                          / np.expm1(c / (2848.0 * wl_nm)))


def _head_s_rel(wl: np.ndarray) -> np.ndarray:
    """A head with a real mismatch: V shifted 4 nm to the red plus a blue leak."""
    s = np.interp(wl - 4.0, wl, v_lambda(wl)) + 0.04 * np.exp(-(((wl - 430.0) / 25.0) ** 2))
    return s / s.max()


def _setup(source_t_k: float = 3100.0) -> tuple[dict, dict]:
    """A run state with the reference source's spectrum measured through the sphere, and the
    records: spectrometer certificate, T_rel, the head's certificate, the aperture's."""
    resp = 0.2 + np.exp(-(((PIXELS - 600.0) / 180.0) ** 2))  # the spectroradiometer's own
    t_rel = 1.0 - 0.04 * np.exp(-((WL - 360.0) / 40.0))  # a sphere losing blue
    rate = (np.interp(PIXELS, WL, t_rel, left=0.0, right=0.0) * resp
            * _planck(PIXELS, source_t_k))
    rate *= 40_000.0 / rate.max()
    t_us = 100_000
    counts = 1500.0 + rate * t_us * 1e-6  # offset + signal, no dark rate
    state = {
        "dark": {"spectrum": {"offset_counts": [1500.0] * PIXELS.size,
                              "rate_counts_per_s": [0.0] * PIXELS.size}},
        "spectra": {"calibration": {"counts": counts.tolist(),
                                    "wavelength_nm": PIXELS.tolist(),
                                    "integration_time_us": t_us, "scans": 20,
                                    "nonlinearity_coefficients": [1.0]}},
        "calibration_source": {"kind": "measured", "lamp": "reference"},
        "reference_illuminance": {
            "instrument": "reference_photometer",
            "dark_a": [5.0e-13, 5.2e-13, 4.8e-13, 5.0e-13],
            "readings_a": [2.0005e-6, 1.9995e-6, 2.0010e-6, 1.9990e-6]},
    }
    records = {
        "spectrometer_certificate.spectroradiometer": {
            "kind": "spectrometer_certificate", "wavelength_nm": PIXELS.tolist(),
            "responsivity_rel": (resp / resp.max()).tolist()},
        "sphere_t_rel": {"kind": "sphere_t_rel", "wavelength_nm": WL.tolist(),
                         "t_rel": t_rel.tolist()},
        "reference_photometer": {
            "kind": "reference_photometer", "wavelength_nm": WL.tolist(),
            "s_rel": _head_s_rel(WL).tolist(), "responsivity_a_per_lx": 1.0e-9,
            "u_responsivity_rel": 0.002, "u_s_rel": 0.003,
            "calibration_source": "CIE illuminant A"},
        "external_aperture": {"kind": "external_aperture", "area_m2": 1e-3, "u_area_m2": 1e-7,
                              "ka": 0.9995, "u_ka": 1e-4, "beta": 1.0008, "u_beta": 2e-4},
    }
    return state, records


def test_f_ref_by_3_8_matches_an_independent_computation():
    state, records = _setup(3100.0)
    got = compute.reference_mismatch(state, records, [], seed=1)
    # independently: the head reads Ev·[∫S s/∫S V]/[∫A s/∫A V] of a source S (its responsivity
    # is for illuminant A); F_ref, as (3.11) divides by it, is that ratio — on a fine grid by
    # Simpson, with Planck's and illuminant A's own formulas
    fine = np.arange(380.0, 780.0 + 1e-9, 0.25)
    s = np.interp(fine, WL, _head_s_rel(WL))
    v = v_lambda(fine)
    src, a = _planck(fine, 3100.0), _illuminant_a(fine)
    expected = ((simpson(src * s, x=fine) / simpson(src * v, x=fine))
                / (simpson(a * s, x=fine) / simpson(a * v, x=fine)))
    assert abs(expected - 1) > 1e-3  # the test can tell F_ref from 1 (and from 1/F_ref)
    assert got.value == pytest.approx(expected, rel=2e-5)
    assert 0 < got.u_relative < 0.01
    # a source of illuminant A's own temperature gives F_ref = 1 (to Planck's c2 difference)
    state_a, records_a = _setup(2848.0 * 1.4388 / 1.435)
    assert compute.reference_mismatch(state_a, records_a, [], seed=1).value == pytest.approx(
        1.0, abs=2e-5)


def test_the_measured_source_spectrum_is_the_rate_over_responsivity_and_t_rel():
    state, records = _setup(3100.0)
    got = compute.measured_source_spectrum(state, records, WL)
    want = _planck(WL, 3100.0)
    inside = (WL >= 380) & (WL <= 780)
    ratio = got[inside] / want[inside]
    # the same shape (relative spectra), to the pixel grid's linear interpolation
    assert np.ptp(ratio) / ratio.mean() < 1e-5


def test_ev_is_the_dark_subtracted_mean_over_the_certified_responsivity():
    state, records = _setup()
    ev = compute.reference_illuminance(state, records)
    light = np.array(state["reference_illuminance"]["readings_a"])
    dark = np.array(state["reference_illuminance"]["dark_a"])
    assert ev["illuminance_lx"] == pytest.approx((light.mean() - dark.mean()) / 1e-9, rel=1e-12)
    u_a = math.hypot(light.std(ddof=1) / 2, dark.std(ddof=1) / 2) / (light.mean() - dark.mean())
    assert ev["u_type_a_rel"] == pytest.approx(u_a, rel=1e-9)
    assert ev["u_responsivity_rel"] == 0.002


@pytest.mark.parametrize("missing", ["reference_photometer", "external_aperture"])
def test_a_missing_record_is_a_typed_error_naming_it(missing):
    state, records = _setup()
    del records[missing]
    with pytest.raises(CalibrationMissing, match=missing):
        if missing == "reference_photometer":
            compute.reference_illuminance(state, records)
        else:
            compute.external_aperture(records, [])


def test_ev_not_measured_says_which_step_is_missing():
    state, records = _setup()
    del state["reference_illuminance"]
    with pytest.raises(StepFailed, match="reference_illuminance"):
        compute.reference_illuminance(state, records)


def test_a_station_without_the_reference_photometer_is_a_typed_error():
    ctx = SimpleNamespace(lamp_names={"supply_ref": "reference"},
                          instruments=SimpleNamespace(extra_photometers={}))
    with pytest.raises(steps.InstrumentMissing,
                       match=r"\[instruments\.reference_photometer\]"):
        steps.reference_illuminance(ctx, lamp="reference", instrument="reference_photometer",
                                    n=5, bursts=1, nplc=1.0)
    assert issubclass(steps.InstrumentMissing, StepFailed)  # the run fails saying so
