"""Upload validation of the absolute method's two record kinds: ``external_aperture`` (the
aperture's area, ka and β with their uncertainties) and ``reference_photometer`` (the reference
illuminance head's certificate)."""

from __future__ import annotations

import numpy as np
import pytest

from spherelab.daemon.api.calibrations import CalibrationInvalid, validate_payload
from spherelab.daemon.config import CALIBRATION_KINDS as CONFIG_KINDS
from spherelab.daemon.storage import CALIBRATION_KINDS
from spherelab.daemon.storage._calibrations import record_slot

WL = np.arange(360.0, 831.0, 1.0)
APERTURE = {"area_m2": 1e-3, "u_area_m2": 1e-7, "ka": 0.9995, "u_ka": 1e-4, "beta": 1.0008,
            "u_beta": 2e-4}
HEAD = {"responsivity_a_per_lx": 1e-9, "u_responsivity_rel": 0.002,
        "calibration_source": "CIE illuminant A", "instrument": "reference_photometer",
        "wavelength_nm": WL.tolist(),
        "s_rel": np.exp(-(((WL - 560.0) / 45.0) ** 2)).tolist()}


def test_both_kinds_are_store_and_station_kinds_with_one_slot_each():
    for kind in ("external_aperture", "reference_photometer"):
        assert kind in CALIBRATION_KINDS and kind in CONFIG_KINDS
        assert record_slot(kind, "any-name", None) == kind


def test_valid_records_pass_with_a_summary():
    s = validate_payload("external_aperture", APERTURE)
    assert (s["area_m2"], s["ka"], s["beta"]) == (1e-3, 0.9995, 1.0008)
    h = validate_payload("reference_photometer", HEAD)
    assert h["responsivity_a_per_lx"] == 1e-9 and h["instrument"] == "reference_photometer"


def test_the_aperture_record_may_state_the_beams_geometry():
    geometry = {"port_theta_deg": 90.0, "port_phi_deg": -135.0, "source_distance_m": 0.5,
                "u_source_distance_m": 0.002, "source_radius_m": 0.003}
    s = validate_payload("external_aperture", {**APERTURE, **geometry})
    assert {k: s[k] for k in geometry} == geometry
    assert "source_distance_m" not in validate_payload("external_aperture", APERTURE)


@pytest.mark.parametrize(("change", "field"), [
    ({"source_distance_m": 0.0}, "payload.source_distance_m"),
    ({"port_theta_deg": 270.0}, "payload.port_theta_deg"),
    ({"beam_half_angle_deg": 60.0}, "payload.beam_half_angle_deg"),
    ({"u_source_distance_m": -0.1}, "payload.u_source_distance_m"),
    ({"area_m2": 1000.0}, "payload.area_m2"),            # mm², not m²
    ({"ka": 99.95}, "payload.ka"),                       # a percentage
    ({"beta": None}, "payload.beta"),
    ({"u_ka": None}, "payload.u_ka"),                    # an uncertainty must be stated
    ({"u_beta": -1e-4}, "payload.u_beta"),
    ({"u_area_m2": 1e-4}, "payload.u_area_m2"),          # 10 % of the area
])
def test_a_bad_aperture_record_is_refused_naming_the_field(change, field):
    payload = {k: v for k, v in {**APERTURE, **change}.items() if v is not None}
    with pytest.raises(CalibrationInvalid) as exc:
        validate_payload("external_aperture", payload)
    assert field in [name for name, _ in exc.value.problems], exc.value.problems


@pytest.mark.parametrize(("change", "field"), [
    ({"responsivity_a_per_lx": 1.0}, "payload.responsivity_a_per_lx"),  # nA/lx typed as A/lx
    ({"u_responsivity_rel": 0.2}, "payload.u_responsivity_rel"),         # 20 %: a percentage?
    ({"calibration_source": "LED-B3"}, "payload.calibration_source"),
    ({"s_rel": (2 * np.asarray(HEAD["s_rel"])).tolist()}, "payload.s_rel"),  # not peak 1
    ({"instrument": ""}, "payload.instrument"),
])
def test_a_bad_head_certificate_is_refused_naming_the_field(change, field):
    with pytest.raises(CalibrationInvalid) as exc:
        validate_payload("reference_photometer", {**HEAD, **change})
    assert field in [name for name, _ in exc.value.problems], exc.value.problems
