"""The external reference source's beam in the twin: rays from a lamp through the precision
aperture light a real footprint on the far wall, and the flux spreads over the cells it covers.

Closed forms (stated here, not taken from the analysis): a point lamp D behind an aperture of
radius a sends a cone that, a chord L further on, has the radius a·(1 + L/D) square to its
axis; a lamp of radius s blurs that edge by ±s·L/D. For port and first hit 90° apart on the
equator the chord is L = R·√2 and the beam meets the wall at 45°, so the footprint is an
ellipse of semi-axes r (across the plane of incidence) and r/cos 45° (along it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spherelab.simulators.radiosity import (
    Baffle,
    Detector,
    Port,
    Reflectance,
    SphereTwin,
    TwinError,
    Wall,
    aperture_beam_rays,
)
from spherelab.simulators.wall_mesh import WallMesh, directions

R = 0.25
A = 1.0e-3  # the precision aperture's area, m²
APERTURE_R = math.sqrt(A / math.pi)
PORT = (90.0, -135.0)
HIT = (90.0, -45.0)


@pytest.fixture(scope="module")
def twin() -> SphereTwin:
    wall = Wall(Reflectance.neutral(0.97), (Port("detector port", 90.0, 180.0, 4.0),
                                            Port("external-source port", *PORT, 4.1)))
    return SphereTwin(WallMesh.equal_area(800, R), wall, Detector(90.0, 180.0, 85.0),
                      baffles=[Baffle.facing("detector baffle", 90.0, 180.0, 0.16, 0.03, 0.95)])


def _far_wall_points(origins: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Where each ray leaves the sphere (the far root of |o + t·v| = R), solved here."""
    v = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    od = np.sum(origins * v, axis=1)
    t = -od + np.sqrt(od**2 - np.sum(origins**2, axis=1) + R**2)
    return origins + t[:, None] * v


@pytest.mark.parametrize(("distance", "lamp_r"), [(0.5, 0.0), (0.3, 0.0), (0.5, 0.004)])
def test_the_spot_on_the_far_wall_has_the_size_the_geometry_gives(distance, lamp_r) -> None:
    port, hit = R * directions(*PORT), R * directions(*HIT)
    origins, vectors = aperture_beam_rays(port, hit, APERTURE_R, distance, lamp_r)
    p = _far_wall_points(origins, vectors)
    chord = R * math.sqrt(2.0)
    r = APERTURE_R * (1.0 + chord / distance)
    outer = r + lamp_r * chord / distance
    across = np.array([0.0, 0.0, 1.0])  # square to the plane of incidence (the equator)
    along = np.cross(across, hit / R)  # the wall's tangent in the plane of incidence
    x = (p - hit) @ across
    y = (p - hit) @ along
    # across: the cone's edge, to the wall's sag over the spot (r²/2R along a 45° ray)
    assert np.max(np.abs(x)) == pytest.approx(outer, rel=0.02)
    # along: stretched by 1/cos 45° (the wall's curvature makes the two ends a little unequal)
    assert (np.max(y) - np.min(y)) / 2 == pytest.approx(outer * math.sqrt(2.0), rel=0.06)
    # the spot's area: the ellipse's, from the rays' spread (an ellipse's second moments)
    area = 4.0 * math.pi * math.sqrt(np.var(x) * np.var(y))
    assert area == pytest.approx(math.pi * r * r * math.sqrt(2.0),
                                 rel=0.06 if lamp_r == 0 else 0.12)


def test_the_deposited_flux_is_the_beams_and_lands_in_the_footprints_cells(twin) -> None:
    port, hit = R * directions(*PORT), R * directions(*HIT)
    origins, vectors = aperture_beam_rays(port, hit, APERTURE_R, 0.5, 0.003)
    term = twin.rays(origins, vectors, 2.0)
    deposited = term.irradiance * twin.areas_m2
    assert term.flux == 2.0
    assert deposited.sum() == pytest.approx(2.0, rel=1e-12)
    lit = np.flatnonzero(deposited > 0)
    assert lit.size >= 3  # no longer one cell
    assert np.all(lit < twin.mesh.n_cells)  # the wall: no baffle in the beam's way
    # every lit cell is one the footprint reaches: its centre within the spot's outer radius
    # (along the stretched axis) plus a cell's half-width of the first hit
    outer = (APERTURE_R * (1 + R * math.sqrt(2) / 0.5) + 0.003 * R * math.sqrt(2) / 0.5)
    reach = outer * math.sqrt(2.0) / R + math.sqrt(4 * math.pi / 800)
    cos_d = twin.mesh.centres[lit] @ directions(*HIT)
    assert np.all(cos_d >= math.cos(reach))
    # the axis' own cell holds the most flux
    assert int(np.argmax(deposited)) == int(twin.mesh.cell_of(*HIT))


def test_a_pinhole_beam_is_the_pencil_beam(twin) -> None:
    # (off the equator: on this mesh θ = 90° is a ring boundary, where a pencil beam's cell is
    # a matter of rounding)
    port, hit = R * directions(*PORT), R * directions(88.0, -45.0)
    origins, vectors = aperture_beam_rays(port, hit, 1e-7, 10.0, n_aperture=64)
    term = twin.rays(origins, vectors, 1.0)
    pencil = twin.beam(port, hit - port, 1.0)
    assert np.allclose(term.irradiance, pencil.irradiance, rtol=1e-12, atol=0.0)


def test_a_beam_that_misses_the_sphere_is_refused(twin) -> None:
    port = R * directions(*PORT)
    outward = port * 2.0  # aimed away from the sphere
    origins, vectors = aperture_beam_rays(port, outward, APERTURE_R, 0.5)
    with pytest.raises(TwinError, match="misses the sphere"):
        twin.rays(origins + 0.3 * port / R, vectors, 1.0)
    with pytest.raises(TwinError, match="aperture radius"):
        aperture_beam_rays(port, -port, 0.0, 0.5)


def test_the_labs_truth_takes_k_ext_over_the_footprint() -> None:
    """The small lab's external source (its lamp 0.5 m behind the aperture): the twin's K_ext
    is the footprint's flux-weighted K per cell, not the pencil beam's."""
    from spherelab.simulators.lab import VirtualLab

    lab = VirtualLab.from_scenario("small", seed=3)
    ext = lab.lamp("reference")
    s = lab.sphere
    port = s.wall_point(ext.port_theta_deg, ext.port_phi_deg)
    hit = s.wall_point(ext.first_hit_theta_deg, ext.first_hit_phi_deg)
    term = s.aperture_beam_term(port, hit, ext.aperture_radius_m, ext.source_distance_m,
                                ext.source_radius_m)
    k_cell = s._node_interpolated_beam(s.reflectance_ref) / s.beam_mean_ref
    expected = float(k_cell @ (term.irradiance * s.twin.areas_m2))
    assert lab.srdf_ext(ext) == pytest.approx(expected, rel=1e-9)
    assert abs(lab.srdf_ext(ext) / lab.srdf_ext_point(ext) - 1) > 1e-4
