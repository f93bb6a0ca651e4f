"""K_ext of the absolute method (3.12) over the reference beam's first-reflection area: the
SRDF's solid-angle-weighted mean over a cap about the first hit, against sums written out here
over the same grid cells."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spherelab.protocols.compute import (
    beam_footprint,
    first_hit_radius_deg,
    footprint_radius_deg,
    srdf_at,
    srdf_cap_mean,
    srdf_ext_uncertainty,
)
from spherelab.protocols.context import StepFailed

THETA = np.arange(0.0, 181.0, 1.0)
PHI = np.arange(0.0, 360.0, 1.0)


def _map() -> np.ndarray:
    t, p = np.meshgrid(np.radians(THETA), np.radians(PHI), indexing="ij")
    k = 1.0 + 0.01 * np.cos(t) + 0.004 * np.sin(3 * p)
    # a darker patch of 3° radius at θ = 90°, φ = 315° (the first hit's neighbourhood)
    cos_d = np.sin(t) * np.cos(p - math.radians(315.0))
    return np.where(cos_d >= math.cos(math.radians(3.0)), 0.99 * k, k)


def test_the_cap_mean_is_the_solid_angle_weighted_mean_of_the_cells_inside() -> None:
    k = _map()
    got = srdf_cap_mean(THETA, PHI, k, 90.0, -45.0, 5.0)
    num = den = 0.0
    for i, th in enumerate(THETA):
        for j, ph in enumerate(PHI):
            a, b = math.radians(th), math.radians(ph)
            d = math.degrees(math.acos(max(-1.0, min(1.0, math.sin(a) * math.cos(
                b - math.radians(315.0))))))
            if d <= 5.0:
                num += k[i, j] * math.sin(a)
                den += math.sin(a)
    assert got == pytest.approx(num / den, rel=1e-12)
    # the patch pulls the mean below the surrounding wall, but not down to the patch itself
    point = srdf_at(THETA, PHI, k, 90.0, -45.0)
    assert point * 0.99 < got < point / 0.99 and got < srdf_at(THETA, PHI, k, 90.0, -35.0)


def test_a_uniform_map_and_a_cap_narrower_than_the_grid() -> None:
    assert srdf_cap_mean(THETA, PHI, np.ones((181, 360)), 30.0, 200.0, 10.0) == \
        pytest.approx(1.0, rel=1e-14)
    k = _map()
    # no cell centre within 0.1° of an off-grid direction: the bilinear value there
    assert srdf_cap_mean(THETA, PHI, k, 90.5, 10.5, 0.1) == srdf_at(THETA, PHI, k, 90.5, 10.5)


def test_a_closed_phi_period_is_not_counted_twice() -> None:
    phi = np.arange(0.0, 361.0, 1.0)
    k = np.ones((181, 361))
    k[:, -1] = 2.0  # the repeated 360° column, where φ = 0 holds 1
    assert srdf_cap_mean(THETA, phi, k, 90.0, 0.0, 3.0) == pytest.approx(1.0, rel=1e-14)


def test_the_radius_parameter() -> None:
    # the default (none given, or < 0): from the set-up's geometry; 0: the point value
    assert first_hit_radius_deg({}) is None
    assert first_hit_radius_deg({"first_hit_radius_deg": -1.0}) is None
    assert first_hit_radius_deg({"first_hit_radius_deg": 0.0}) == 0.0
    assert first_hit_radius_deg({"first_hit_radius_deg": 4.1}) == 4.1
    with pytest.raises(StepFailed, match="first_hit_radius_deg"):
        first_hit_radius_deg({"first_hit_radius_deg": 95.0})


# the small sphere's set-up: port and first hit 90° apart on the equator (the chord R·√2, a
# 45° incidence), a 10 cm² aperture, the lamp 0.5 m behind it
RS, AREA, D = 0.25, 1.0e-3, 0.5
APERTURE = {"area_m2": AREA, "u_area_m2": 0.0, "port_theta_deg": 90.0, "port_phi_deg": -135.0,
            "source_distance_m": D, "u_source_distance_m": 0.0}
RECORDS = {"external_aperture": APERTURE, "sphere_geometry": {"radius_m": RS}}


def _closed_form_deg(a: float, tan_alpha: float) -> float:
    """The cap of the footprint ellipse's area: 2πR²(1 − cos ρ) = π·r²/cos 45°."""
    r = a + RS * math.sqrt(2.0) * tan_alpha
    return math.degrees(math.acos(1.0 - r * r / (math.cos(math.radians(45.0)) * 2 * RS * RS)))


def test_the_footprint_radius_from_the_geometry_is_the_closed_form() -> None:
    a = math.sqrt(AREA / math.pi)
    got = footprint_radius_deg(RS, (90.0, -135.0), (90.0, -45.0), a,
                               math.degrees(math.atan(a / D)))
    assert got == pytest.approx(_closed_form_deg(a, a / D), rel=1e-12)
    assert 8.0 < got < 8.6  # the small sphere's: 8.3°
    # the records give the same: the lamp's distance, or the beam's half-angle stated directly
    warnings: list[str] = []
    radius, u = beam_footprint(RECORDS, (90.0, -45.0), warnings)
    assert radius == pytest.approx(got, rel=1e-12) and u == 0.0 and not warnings
    alt = {**APERTURE, "beam_half_angle_deg": 1.5}
    del alt["source_distance_m"]
    radius, _ = beam_footprint({**RECORDS, "external_aperture": alt}, (90.0, -45.0), warnings)
    assert radius == pytest.approx(_closed_form_deg(a, math.tan(math.radians(1.5))), rel=1e-12)
    # a farther lamp: a less divergent beam, a smaller spot; never below the aperture's own
    far = {**APERTURE, "source_distance_m": 50.0}
    radius_far, _ = beam_footprint({**RECORDS, "external_aperture": far}, (90.0, -45.0), [])
    assert _closed_form_deg(a, 0.0) < radius_far < radius


def test_the_footprint_radius_uncertainty() -> None:
    a = math.sqrt(AREA / math.pi)
    rec = {**APERTURE, "u_source_distance_m": 0.01}
    radius, u = beam_footprint({**RECORDS, "external_aperture": rec}, (90.0, -45.0), [])
    # dρ/dD by the closed form, against the record's u(D)
    slope = (_closed_form_deg(a, a / (D + 1e-4)) - _closed_form_deg(a, a / (D - 1e-4))) / 2e-4
    assert u == pytest.approx(abs(slope) * 0.01, rel=1e-3)
    # the lamp's size adds its penumbra (rectangular about the edge)
    lamp = {**rec, "source_radius_m": 0.003}
    _, u_lamp = beam_footprint({**RECORDS, "external_aperture": lamp}, (90.0, -45.0), [])
    assert u_lamp > u
    # no u of the distance on record: a stated default, with a warning
    none = {k: v for k, v in APERTURE.items() if k != "u_source_distance_m"}
    warnings: list[str] = []
    _, u_default = beam_footprint({**RECORDS, "external_aperture": none}, (90.0, -45.0),
                                  warnings)
    assert u_default == pytest.approx(0.1 * radius) and "u_source_distance_m" in warnings[0]


def test_without_the_geometry_on_record_k_ext_is_the_point_value_with_a_warning() -> None:
    warnings: list[str] = []
    old = {"external_aperture": {"area_m2": AREA}, "sphere_geometry": {"radius_m": RS}}
    assert beam_footprint(old, (90.0, -45.0), warnings) is None
    assert "port_theta_deg" in warnings[0] and "source_distance_m" in warnings[0]
    assert "first_hit_radius_deg" in warnings[0]
    with pytest.raises(StepFailed, match="port and first hit coincide"):
        beam_footprint({**RECORDS, "external_aperture": {
            **APERTURE, "port_phi_deg": -45.0}}, (90.0, -45.0), [])


def test_k_ext_uncertainty_over_the_cap_and_the_footprints_size() -> None:
    k = _map()
    u = np.full(k.shape, 0.002)
    # a pencil beam: the cell's own u; a cap of many 2° scan cells averages their errors down
    assert srdf_ext_uncertainty(THETA, PHI, k, u, 2.0, 90.0, -45.0, 0.0) == \
        pytest.approx(0.002)
    cap = srdf_ext_uncertainty(THETA, PHI, k, u, 2.0, 90.0, -45.0, 8.0)
    blocks = 2 * math.pi * (1 - math.cos(math.radians(8.0))) / math.radians(2.0) ** 2
    assert cap == pytest.approx(0.002 / math.sqrt(blocks), rel=1e-9)
    # the darker 3° patch makes K_ext depend on the footprint's size: its u adds in
    with_size = srdf_ext_uncertainty(THETA, PHI, k, u, 2.0, 90.0, -45.0, 5.0, 0.5)
    no_size = srdf_ext_uncertainty(THETA, PHI, k, u, 2.0, 90.0, -45.0, 5.0, 0.0)
    slope = (srdf_cap_mean(THETA, PHI, k, 90.0, -45.0, 6.0)
             - srdf_cap_mean(THETA, PHI, k, 90.0, -45.0, 4.0)) / 2.0
    assert with_size == pytest.approx(math.hypot(no_size, slope * 0.5), rel=1e-9)
    assert abs(slope) > 1e-4
