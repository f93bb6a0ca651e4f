"""photometry.fisheye against closed forms and an independent forward model: the closeness
score, the harmonic fill, occluder ray tests, calibration records and files, the look-up table
against camera.pixel_directions, HDR merging and the pipeline on noise-free synthetic images."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from spherelab.photometry import fisheye as fe
from spherelab.photometry.camera import FisheyeCamera, direction_to_world, pixel_grid
from spherelab.photometry.errors import (
    GridCoverageError,
    NegativeValueError,
    ShapeMismatchError,
    ZeroDenominatorError,
)
from spherelab.photometry.sphere import spatial_correction

TH = np.linspace(0.0, 180.0, 181)
PH = np.linspace(0.0, 360.0, 361)
RS = 0.825


def _mesh():
    return np.meshgrid(TH, PH, indexing="ij")


# --- closeness score -------------------------------------------------------------------------


def test_closeness_identical_and_scale_free():
    th, ph = _mesh()
    a = 1.0 + 0.3 * np.cos(np.radians(th)) + 0.1 * np.sin(np.radians(ph)) ** 2
    assert fe.closeness_score(TH, PH, a, a) == pytest.approx(100.0, abs=1e-12)
    assert fe.closeness_score(TH, PH, a, 7.5 * a) == pytest.approx(100.0, abs=1e-12)


def test_closeness_isotropic_vs_lambertian_closed_form():
    # ½∫|1/4π − cosψ/π|dΩ over the lower hemisphere = 9/16 → closeness 43.75
    th, _ = _mesh()
    iso = np.ones_like(th)
    lamb = np.maximum(-np.cos(np.radians(th)), 0.0)
    assert fe.closeness_score(TH, PH, iso, lamb) == pytest.approx(43.75, abs=0.05)
    assert fe.closeness_score(TH, PH, lamb, iso) == pytest.approx(
        fe.closeness_score(TH, PH, iso, lamb), abs=1e-12)


def test_closeness_disjoint_is_zero_and_dark_is_typed():
    th, _ = _mesh()
    top = (th < 89.5).astype(float)
    bottom = (th > 90.5).astype(float)
    assert fe.closeness_score(TH, PH, top, bottom) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ZeroDenominatorError, match="intensity_b"):
        fe.closeness_score(TH, PH, top, np.zeros_like(top))


# --- harmonic fill ---------------------------------------------------------------------------


def test_harmonic_fill_keeps_a_linear_trend_and_a_constant_across_a_pole():
    n_t, n_p = 181, 360
    i = np.arange(n_t)[:, None] * np.ones((1, n_p))
    seen = np.ones((n_t, n_p), bool)
    seen[60:80, 100:130] = False  # a hidden patch away from the poles
    filled = fe.harmonic_fill(np.where(seen, i, -99.0), seen)
    np.testing.assert_allclose(filled, i, atol=1e-9)  # linear in θ-index is harmonic
    seen = np.ones((n_t, n_p), bool)
    seen[:12] = False  # a cap around the top pole
    filled = fe.harmonic_fill(np.where(seen, 3.25, 0.0), seen)
    np.testing.assert_allclose(filled, 3.25, atol=1e-9)
    with pytest.raises(GridCoverageError, match="no grid cell"):
        fe.harmonic_fill(np.zeros((n_t, n_p)), np.zeros((n_t, n_p), bool))


def test_harmonic_fill_is_the_mean_of_neighbours_in_the_hole():
    rng = np.random.default_rng(0)
    v = rng.random((31, 40))
    seen = np.ones_like(v, bool)
    seen[10:14, 5:9] = False
    f = fe.harmonic_fill(v, seen)
    np.testing.assert_array_equal(f[seen], v[seen])
    hole = np.argwhere(~seen)
    for r, c in hole:
        mean = (f[r - 1, c] + f[r + 1, c] + f[r, c - 1] + f[r, c + 1]) / 4
        assert f[r, c] == pytest.approx(mean, abs=1e-12)


# --- occluders -------------------------------------------------------------------------------


def test_disc_and_rod_ray_tests_closed_form():
    disc = fe.Disc("plate", (0.0, 0.0, 0.2), (0.0, 0.0, 1.0), 0.05)
    rod = fe.Rod("rod", (0.0, 0.0, 0.2), (0.0, 0.0, 1.0), 0.01)
    # from the centre towards the wall at polar angle α: the disc blocks tanα ≤ 0.05/0.2
    alphas = np.radians([10.0, 14.0, 14.1, 20.0])
    dirs = np.stack([np.sin(alphas), 0 * alphas, np.cos(alphas)], axis=-1)
    limit = math.degrees(math.atan(0.25))  # 14.036°
    got = fe.rays_blocked(np.zeros(3), dirs, [disc])
    np.testing.assert_array_equal(got, np.degrees(alphas) <= limit)
    # a horizontal ray at height 0.5 passing the rod's axis at distance d
    origin = np.array([-1.0, 0.0, 0.5])
    ds = np.array([0.0, 0.009, 0.011, 0.2])
    dirs = np.stack([2.0 + 0 * ds, ds * 2, 0 * ds], axis=-1)  # ends at x = +1, y = 2·d·… at x=0: d
    np.testing.assert_array_equal(fe.rays_blocked(origin, dirs, [rod]), ds <= 0.01)
    # a segment that stops before the occluder is not blocked
    short = np.array([[0.0, 0.0, 0.1]])
    assert not fe.rays_blocked(np.zeros(3), short, [disc])[0]
    # inflate grows the disc: 14.1° is inside a 0.0505 m disc
    assert fe.rays_blocked(np.zeros(3), np.array([[math.sin(math.radians(14.1)), 0.0,
                                                    math.cos(math.radians(14.1))]]), [disc],
                           inflate_m=0.0005)[0]


def _brute_blocked(origin, dirs, occ, inflate=0.0, n_s=1201):
    """Every ray against every occluder, no pre-selection: the disc by its plane crossing, the
    rod by the distance of the ray segment to 1201 points along the axis. Also returns how far
    each ray is from a decision (|distance − radius|, and the endpoints' clearance), so a test
    can leave out the rays a sampled axis cannot decide."""
    o = np.asarray(origin, float)
    blocked = np.zeros(len(dirs), bool)
    slack = np.full(len(dirs), np.inf)
    for ob in occ:
        r = ob.radius_m + inflate
        if isinstance(ob, fe.Disc):
            c, n = np.asarray(ob.centre_m), np.asarray(ob.normal) / np.linalg.norm(ob.normal)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((c - o) @ n) / (dirs @ n)
            p = o + t[:, None] * dirs
            rho = np.linalg.norm(p - c, axis=1)
            ok = (t > 0) & (t < 1) & np.isfinite(t)
            blocked |= ok & (rho <= r)
            slack = np.minimum(slack, np.where(ok, np.abs(rho - r), np.inf))
            slack = np.minimum(slack, np.abs(t - 1) * np.linalg.norm(dirs, axis=1))
        else:
            a, b = np.asarray(ob.start_m), np.asarray(ob.end_m)
            q = a + np.linspace(0, 1, n_s)[:, None] * (b - a)  # (n_s, 3)
            dd = np.einsum("ij,ij->i", dirs, dirs)
            t = np.clip(((q[None] - o) @ dirs[..., None])[..., 0] / dd[:, None], 0, 1)
            dist = np.linalg.norm(o + t[..., None] * dirs[:, None] - q[None], axis=-1).min(1)
            end = np.linalg.norm(o + dirs[:, None] - q[None], axis=-1).min(1)
            blocked |= dist <= r
            # a segment ending inside the rod is left out: there the closest approach is the
            # end point, the wall, which rays_blocked does not count (t < 1)
            slack = np.minimum(slack, np.minimum(np.abs(dist - r), np.maximum(end - r, 0.0)))
    return blocked, slack


@pytest.mark.parametrize("origin", [(0.0, 0.0, 0.0), (0.0, -0.82, -0.01), (0.03, 0.0, 0.5),
                                    (0.3, 0.1, 0.21)])
def test_ray_tests_drop_no_hit_against_every_ray_brute_force(origin):
    # rays of every length and direction, some from inside a rod's or a disc's bounding ball:
    # the pre-selection (bounding balls, a long rod split in pieces) must keep every hit
    rng = np.random.default_rng(7)
    aim = rng.uniform(-0.6, 0.6, (3000, 3)) - origin  # towards the sphere's inside
    dirs = aim * rng.uniform(0.1, 1.8, 3000)[:, None]  # some stop short, some go past
    occ = [fe.Disc("plate", (0.0, 0.0, 0.18), (0.0, 0.2, 1.0), 0.05),
           fe.Disc("baffle", (0.0, -0.45, 0.0), (0.0, 1.0, 0.0), 0.05),
           fe.Rod("rod", (0.0, 0.0, 0.18), (0.0, 0.0, RS), 0.012),
           fe.Rod("strut", (-0.4, 0.3, -0.2), (0.35, 0.3, 0.1), 0.02)]
    for inflate in (0.0, 0.01, -0.005):
        want, slack = _brute_blocked(origin, dirs, occ, inflate)
        got = fe.rays_blocked(origin, dirs, occ, inflate_m=inflate)
        decided = slack > 1e-3
        assert want[decided].sum() > 20  # the rays do meet the occluders
        np.testing.assert_array_equal(got[decided], want[decided])


# --- records and files -----------------------------------------------------------------------


def _camera(**kw):
    return FisheyeCamera.from_focal_length_px("equisolid", 180.0, 180.5, 258.0, 253.5, RS,
                                              pitch_deg=0.6, roll_deg=1.2, **kw)


def test_camera_record_round_trip_and_files(tmp_path):
    cam = _camera()
    rec = fe.camera_to_record(cam)
    back = fe.camera_from_record(rec)
    pts = direction_to_world(np.array([30.0, 90.0, 150.0]), np.array([10.0, 0.0, 300.0]), RS)
    np.testing.assert_allclose(back.project(pts), cam.project(pts), atol=1e-9)
    j = tmp_path / "cam.json"
    j.write_text(json.dumps(rec))
    np.testing.assert_allclose(fe.camera_from_file(j).project(pts), cam.project(pts), atol=1e-9)
    t = tmp_path / "cam.toml"
    import tomli_w

    t.write_text(tomli_w.dumps({"camera": rec}))
    np.testing.assert_allclose(fe.camera_from_file(t).project(pts), cam.project(pts), atol=1e-9)


@pytest.mark.parametrize("mutate, match", [
    (lambda r: r.pop("focal_x_px"), "missing key.*focal_x_px"),
    (lambda r: r.update(mapping="fish"), "mapping 'fish'"),
    (lambda r: r.update(focal_y_px=-3.0), "focal_y_px"),
    (lambda r: r.update(kb=[0.1, 0.0, 0.0, 0.0]), "kb"),
])
def test_bad_calibration_records_name_the_key(mutate, match):
    rec = fe.camera_to_record(_camera())
    mutate(rec)
    with pytest.raises(fe.CalibrationFileError, match=match):
        fe.camera_from_record(rec)


def test_bad_calibration_files(tmp_path):
    with pytest.raises(fe.CalibrationFileError, match="cannot read"):
        fe.camera_from_file(tmp_path / "none.json")
    bad = tmp_path / "cam.json"
    bad.write_text("{not json")
    with pytest.raises(fe.CalibrationFileError, match="not valid JSON"):
        fe.camera_from_file(bad)
    other = tmp_path / "cam.yaml"
    other.write_text("x: 1")
    with pytest.raises(fe.CalibrationFileError, match=r"\.json or \.toml"):
        fe.camera_from_file(other)
    lst = tmp_path / "list.json"
    lst.write_text("[1, 2]")
    with pytest.raises(fe.CalibrationFileError, match="table of keys"):
        fe.camera_from_file(lst)


def test_geometry_record_round_trip_and_errors():
    g = fe.SphereGeometry(RS, (fe.Disc("a", (0, 0, 0.2), (0, 0, 1), 0.05),
                               fe.Rod("b", (0, 0, 0.2), (0, 0, RS), 0.01)),
                          (fe.ShadowCone("c", 90.0, 0.0, 8.0),))
    assert fe.geometry_from_record(json.loads(json.dumps(fe.geometry_to_record(g)))) == g
    # the drawing's ports, by the angle they subtend at the centre or their radius in metres
    with_ports = fe.SphereGeometry(RS, g.occluders, g.shadows,
                                   ports=(fe.Port("aux", 90.0, 0.0, 2.5),))
    assert fe.geometry_from_record(json.loads(json.dumps(
        fe.geometry_to_record(with_ports)))) == with_ports
    port_m = fe.geometry_from_record({"radius_m": RS, "ports": [
        {"name": "p", "theta_deg": 90.0, "phi_deg": 45.0, "radius_m": 0.05}]}).ports[0]
    assert port_m.radius_deg == pytest.approx(math.degrees(math.asin(0.05 / RS)))
    with pytest.raises(fe.CalibrationFileError, match="kind 'cube'"):
        fe.geometry_from_record({"radius_m": 1.0, "occluders": [{"kind": "cube"}]})
    with pytest.raises(fe.CalibrationFileError, match="radius_m"):
        fe.geometry_from_record({"occluders": []})


# --- look-up table -----------------------------------------------------------------------------

SIZE = 512
GEOM = fe.SphereGeometry(RS, (
    fe.Disc("detector baffle", (0.0, -0.55 * RS, 0.0), (0.0, 1.0, 0.0), 0.06 * RS),
    fe.Disc("holder plate", (0.0, 0.0, 0.22 * RS), (0.0, 0.0, 1.0), 0.055 * RS),
    fe.Rod("holder rod", (0.0, 0.0, 0.22 * RS), (0.0, 0.0, RS), 0.015 * RS)))


@pytest.fixture(scope="module")
def lut():
    return fe.build_lut(_camera(), GEOM, (SIZE, SIZE), TH, PH, supersample=2)


def test_lut_pixels_see_their_own_directions(lut):
    cam = lut.camera
    ok = lut.usable
    px = np.stack([lut.map_x[ok], lut.map_y[ok]], axis=-1).astype(np.float64)
    th, ph = cam.pixel_directions(px)  # the independent inverse path (4.26)–(4.28)
    s = lut.supersample
    offsets = ((np.arange(s) + 0.5) / s - 0.5)
    th_sub = np.clip((TH[:, None] + offsets).ravel(), 0, 180)
    ph_sub = ((PH[:-1, None] + offsets).ravel()) % 360
    tt, pp = np.meshgrid(th_sub, ph_sub, indexing="ij")
    # float32 pixel coordinates: ~1e-4 px, i.e. ~1e-3° of wall at this focal length
    np.testing.assert_allclose(th, tt[ok], atol=5e-3)
    dphi = (ph - pp[ok] + 180) % 360 - 180
    assert np.all(np.abs(dphi * np.sin(np.radians(tt[ok]))) < 5e-3)


def test_lut_hides_the_camera_port_and_the_baffle_and_finds_the_shadow(lut):
    th, _ = _mesh()
    seen = lut.seen
    assert seen.mean() > 0.8
    # the camera port (θ=90°, φ=180°) and the wall behind the baffle (θ=90°, φ=0°) are hidden
    assert not seen[90, 180] and not seen[90, 0]
    # the holder plate shadows a 14° cap at the top; the shadow is where c comes from
    assert lut.indirect.any()
    s = lut.supersample
    ind_cells = lut.indirect.reshape(181, s, 360, s).any(axis=(1, 3))
    assert th[:, :-1][ind_cells].max() < math.degrees(math.atan(0.25))
    assert not seen[:14].any()


# a port in the camera's view on the lit wall, and one in the holder's shadow at the top
PORTS = (fe.Port("side port", 60.0, 30.0, 5.0), fe.Port("top port", 4.0, 90.0, 3.0))


def _angle_to(th_deg, ph_deg, port):
    d = direction_to_world(th_deg, ph_deg)
    return np.degrees(np.arccos(np.clip(d @ direction_to_world(port.theta_deg, port.phi_deg),
                                        -1.0, 1.0)))


def test_lut_uses_no_direction_in_a_port():
    """A port is no wall: nothing in it (grown by the margin) is usable or indirect, and the
    rest of the wall keeps its roles."""
    cam = _camera()
    plain = fe.build_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=1)
    geom = fe.SphereGeometry(RS, GEOM.occluders, ports=PORTS)
    lut = fe.build_lut(cam, geom, (SIZE, SIZE), TH, PH, supersample=1)
    tt, pp = np.meshgrid(TH, PH[:-1], indexing="ij")
    margin = math.degrees(fe.MARGIN_PER_RADIUS)  # the default margin, as an angle
    side, top = (_angle_to(tt, pp, p) for p in PORTS)
    in_side, in_top = side < PORTS[0].radius_deg + margin, top < PORTS[1].radius_deg + margin
    # without the ports both are wall the pipeline would use (lit wall, the holder's shadow)
    assert plain.usable[in_side].all() and plain.indirect[in_top].any()
    assert not lut.usable[in_side].any() and not lut.indirect[in_side].any()
    assert not lut.usable[in_top].any() and not lut.indirect[in_top].any()
    away = (side > PORTS[0].radius_deg + 4) & (top > PORTS[1].radius_deg + 4)
    np.testing.assert_array_equal(lut.usable[away], plain.usable[away])
    np.testing.assert_array_equal(lut.indirect[away], plain.indirect[away])


def test_lut_margin_scales_with_the_sphere():
    # the default margin is MARGIN_PER_RADIUS of the radius (1 cm on the 0.825 m sphere)
    cam = _camera()
    default = fe.build_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=1)
    explicit = fe.build_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=1,
                            margin_m=fe.MARGIN_PER_RADIUS * RS)
    np.testing.assert_array_equal(default.usable, explicit.usable)
    np.testing.assert_array_equal(default.indirect, explicit.indirect)
    assert fe.MARGIN_PER_RADIUS * RS == pytest.approx(0.01, rel=0.01)


def test_cached_lut_is_built_once_per_geometry(tmp_path):
    cam = _camera()
    a = fe.cached_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=1)
    # the same calibration read back from a file is an equal key
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(fe.camera_to_record(cam)))
    again = fe.camera_from_file(path)
    assert fe.cached_lut(again, GEOM, (SIZE, SIZE), TH, PH, supersample=1) is a
    assert fe.cached_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=2) is not a


def test_lut_argument_errors():
    with pytest.raises(ShapeMismatchError, match="sphere_radius_m"):
        fe.build_lut(_camera(), fe.SphereGeometry(1.0), (SIZE, SIZE), TH, PH)
    with pytest.raises(GridCoverageError, match="uniform"):
        fe.build_lut(_camera(), GEOM, (SIZE, SIZE), TH[:-1], PH)
    with pytest.raises(ShapeMismatchError, match="supersample"):
        fe.build_lut(_camera(), GEOM, (SIZE, SIZE), TH, PH, supersample=0)


def _lut_every_pixel(cam, geom, size, th, ph, s, margin_m, edge_px, max_theta_oa_deg):
    """usable/indirect of build_lut by its definition, the slow way: θoa by its angle, every
    ray of every sub-direction and of every pixel through rays_blocked, no pre-selection."""
    import cv2

    step = th[1] - th[0]
    off = ((np.arange(s) + 0.5) / s - 0.5) * step
    th_sub = np.clip((th[:, None] + off).ravel(), 0, 180)
    ph_sub = ((ph[:-1, None] + off).ravel()) % 360
    wall = direction_to_world(th_sub[:, None], ph_sub[None, :], RS)
    pix = cam.project(wall)
    x, y = pix[..., 0], pix[..., 1]
    c = (wall - cam.position_m) @ cam.rotation.T
    theta_oa = np.degrees(np.arctan2(np.hypot(c[..., 0], c[..., 1]), c[..., 2]))
    inside = (np.isfinite(x) & (x >= 0) & (x <= size - 1) & (y >= 0) & (y <= size - 1)
              & (theta_oa <= max_theta_oa_deg))
    occ = geom.occluders
    visible = inside & ~fe.rays_blocked(cam.position_m, wall - cam.position_m, occ,
                                        inflate_m=margin_m)
    md = math.degrees(margin_m / RS)

    def cones(points, margin_deg):
        out = np.zeros(points.shape[:-1], bool)
        unit = points / np.linalg.norm(points, axis=-1, keepdims=True)
        for cone in geom.shadows:
            axis = direction_to_world(cone.theta_deg, cone.phi_deg)
            out |= np.degrees(np.arccos(np.clip(unit @ axis, -1, 1))) < cone.radius_deg + margin_deg
        return out

    wide = fe.rays_blocked(np.zeros(3), wall, occ, inflate_m=margin_m) | cones(wall, md)
    core = fe.rays_blocked(np.zeros(3), wall, occ, inflate_m=-margin_m) | cones(wall, -md)
    usable, indirect = visible & ~wide, visible & core
    if edge_px:
        grid = pixel_grid(size, size)
        wp = cam.back_project(grid)
        circle = np.isfinite(wp[..., 0])
        wp = np.where(circle[..., None], wp, direction_to_world(90.0, 0.0, RS))
        blocked = fe.rays_blocked(cam.position_m, wp - cam.position_m, occ) | ~circle
        shaded = (fe.rays_blocked(np.zeros(3), wp, occ) | cones(wp, 0.0)) & ~blocked
        k = np.ones((2 * edge_px + 1,) * 2, np.uint8)
        near_b = cv2.dilate(blocked.astype(np.uint8), k).astype(bool)
        near_s = cv2.dilate(shaded.astype(np.uint8), k).astype(bool)
        deep_s = cv2.erode(shaded.astype(np.uint8), k).astype(bool)
        xi = np.clip(np.rint(np.nan_to_num(x)), 0, size - 1).astype(int)
        yi = np.clip(np.rint(np.nan_to_num(y)), 0, size - 1).astype(int)
        usable &= ~near_b[yi, xi] & ~near_s[yi, xi]
        indirect &= ~near_b[yi, xi] & deep_s[yi, xi]
    return inside, usable, indirect


@pytest.mark.parametrize("case", ["equisolid", "kannala_brandt", "equidistant_cone"])
def test_lut_roles_equal_every_pixel_computed(case):
    # build_lut computes the per-pixel roles only where they can be true and matter, shares one
    # pre-selection between margins and splits long rods: the table must be the one every ray
    # of every pixel gives
    size = 240
    th, ph = np.linspace(0, 180, 91), np.linspace(0, 360, 181)
    f = 0.49 * size / math.sqrt(2.0)
    shadows = ()
    if case == "equisolid":
        cam = FisheyeCamera.from_focal_length_px("equisolid", f, f, size / 2 + 2.5,
                                                 size / 2 - 1.5, RS, pitch_deg=0.6, roll_deg=1.2)
        opts = dict(supersample=2, margin_m=0.01, edge_px=2, max_theta_oa_deg=86.0)
    elif case == "kannala_brandt":
        cam = FisheyeCamera.from_focal_length_px(
            "kannala_brandt", 0.7 * f, 0.71 * f, size / 2 - 3, size / 2 + 2, RS, skew=0.3,
            kb=(-0.021, 0.0032, -0.00041, 0.000023), pitch_deg=-2.0, roll_deg=4.0)
        opts = dict(supersample=3, margin_m=0.006, edge_px=1, max_theta_oa_deg=84.0)
    else:
        cam = FisheyeCamera.from_focal_length_px("equidistant", 0.64 * f, 0.64 * f, size / 2,
                                                 size / 2, RS, pitch_deg=5.0, roll_deg=-3.0)
        shadows = (fe.ShadowCone("aux port", 90.0, 0.0, 8.0),)
        opts = dict(supersample=2, margin_m=0.01, edge_px=3, max_theta_oa_deg=86.0)
    geom = fe.SphereGeometry(RS, GEOM.occluders, shadows)
    lut = fe.build_lut(cam, geom, (size, size), th, ph, **opts)
    inside, usable, indirect = _lut_every_pixel(cam, geom, size, th, ph, opts["supersample"],
                                                opts["margin_m"], opts["edge_px"],
                                                opts["max_theta_oa_deg"])
    assert usable.mean() > 0.5 and indirect.any()
    np.testing.assert_array_equal(lut.map_x >= 0, inside)
    np.testing.assert_array_equal(lut.usable, usable)
    np.testing.assert_array_equal(lut.indirect, indirect)


# --- the pipeline on noise-free synthetic images -------------------------------------------------


def _render(cam, geom, intensity, rho_map, response, e_ind):
    """An independent forward model: per pixel, its wall direction, ρ there, direct light unless
    an occluder shadows it, the inter-reflected level; hidden pixels see a dim occluder."""
    pix = pixel_grid(SIZE, SIZE)
    th, ph = cam.pixel_directions(pix)
    ok = np.isfinite(th)
    wall = cam.back_project(pix)
    wall = np.where(ok[..., None], wall, [0.0, RS, 0.0])
    shadow = fe.rays_blocked(np.zeros(3), wall, geom.occluders)
    hidden = fe.rays_blocked(cam.position_m, wall - cam.position_m, geom.occluders)
    i = intensity(np.where(ok, th, 0.0), np.where(ok, ph, 0.0))
    rho = rho_map(np.where(ok, th, 0.0), np.where(ok, ph, 0.0))
    lum = rho / math.pi * (np.where(shadow, 0.0, i) / RS**2 + e_ind)
    lum = np.where(hidden, 0.3 * e_ind, lum)
    return np.where(ok, lum * response, 0.0)


def test_pipeline_recovers_a_known_distribution_and_its_ks(lut):
    cam = lut.camera
    rng = np.random.default_rng(5)
    response = np.clip(1 + 0.02 * rng.standard_normal((SIZE, SIZE)), 0.5, 2)
    th, ph = _mesh()

    axis = direction_to_world(150.0, 40.0)

    def intensity(t, p):
        # a tilted lobe plus a quadrupole ripple, a smooth function of the direction
        d = direction_to_world(t, p)
        return 1.0 + 0.8 * np.maximum(d @ axis, 0.0) ** 2 + 0.15 * (d[..., 0] ** 2
                                                                     - d[..., 1] ** 2)

    def rho(t, p):
        return 0.97 + 0.01 * np.cos(np.radians(2 * p)) - 0.01 * (t > 120)

    e_ind = 30.0 * 0.1
    dut = _render(cam, GEOM, intensity, rho, response, e_ind)
    ref = _render(cam, GEOM, lambda t, p: 0 * t, rho, response, 2.0)
    zero = np.zeros((SIZE, SIZE))
    flat = np.where(response > 0, response, 0.0)
    pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=ref, reference_dark=zero)
    dist = pipe.distribution(dut)
    assert dist.indirect_ratio == pytest.approx(e_ind / 2.0, rel=1e-5)
    truth = intensity(th, ph)
    close = fe.closeness_score(TH, PH, dist.intensity_per_lm, truth)
    assert close > 99.5
    # on fully seen cells two cells or more from any hidden one the shape is right to 0.15 %,
    # and to 0.3 % on every seen cell (edge samples are kept clear of occluders in the image)
    import cv2

    ratio = dist.intensity_per_lm / truth
    ratio /= np.median(ratio[dist.seen])
    near = cv2.dilate((~lut.seen).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    core = ~near & (lut.cell_weight == 1.0)
    core = np.concatenate([core, core[:, :1]], axis=1)
    assert core.sum() > 0.8 * core.size
    assert np.abs(ratio[core] - 1).max() < 1.5e-3
    assert np.abs(ratio[dist.seen] - 1).max() < 3e-3
    srdf = 1.0 + 0.03 * np.cos(np.radians(th)) - 0.02 * (th > 150)
    std = np.ones_like(th)
    ks_true = spatial_correction(TH, PH, srdf, std, truth)
    ks = fe.spatial_correction_from_distribution(dist, srdf, std)
    assert ks == pytest.approx(ks_true, rel=2e-4)


def test_pipeline_is_not_misled_by_a_dark_port(monkeypatch):
    """The camera sees into a port: no wall, no light in either frame, only the sensor's noise.
    Declared in the geometry it is left out; undeclared, the reference's level there (far below
    the wall's) leaves it out; with neither, the noise over noise there is the indirect level's
    and the distribution's."""
    cam = _camera()
    geom = fe.SphereGeometry(RS, GEOM.occluders, ports=PORTS)
    rng = np.random.default_rng(11)
    response = np.ones((SIZE, SIZE))
    th, ph = cam.pixel_directions(pixel_grid(SIZE, SIZE))
    ok = np.isfinite(th)
    t0, p0 = np.where(ok, th, 0.0), np.where(ok, ph, 0.0)
    hole = ok & ((_angle_to(t0, p0, PORTS[0]) < PORTS[0].radius_deg)
                 | (_angle_to(t0, p0, PORTS[1]) < PORTS[1].radius_deg))

    def intensity(t, p):
        return 1.0 + 0.5 * np.maximum(-np.cos(np.radians(t)), 0.0)

    def frame(light):
        img = np.where(hole, 0.0, light)
        return img + 1e-3 * light[ok].mean() * rng.standard_normal(img.shape) * ok

    dut = frame(_render(cam, geom, intensity, lambda t, p: 0.97 + 0 * t, response, 3.0))
    ref = frame(_render(cam, geom, lambda t, p: 0 * t, lambda t, p: 0.97 + 0 * t, response,
                        2.0))
    zero = np.zeros((SIZE, SIZE))
    tt, pp = _mesh()
    luts = {"declared": fe.build_lut(cam, geom, (SIZE, SIZE), TH, PH, supersample=1),
            "undeclared": fe.build_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=1)}

    def recovered(name):
        """(c against the truth's 3/2 − 1, closeness)"""
        pipe = fe.FisheyePipeline(luts[name], dark=zero, flat=response, reference=ref,
                                  reference_dark=zero)
        dist = pipe.distribution(dut)
        return (dist.indirect_ratio / 1.5 - 1,
                fe.closeness_score(TH, PH, dist.intensity_per_lm, intensity(tt, pp)))

    for name in ("declared", "undeclared"):
        c_err, close = recovered(name)
        assert abs(c_err) < 2e-3 and close > 99.5, (name, c_err, close)
    monkeypatch.setattr(fe, "_MIN_REFERENCE_LEVEL", 0.0)  # the reference level not checked
    c_err, close = recovered("declared")
    assert abs(c_err) < 2e-3 and close > 99.5
    c_err, close = recovered("undeclared")
    assert abs(c_err) > 1e-2 or close < 99.0, (c_err, close)


def test_pipeline_typed_errors(lut):
    zero = np.zeros((SIZE, SIZE))
    ones = np.ones((SIZE, SIZE))
    no_shadow = fe.build_lut(_camera(), fe.SphereGeometry(RS), (SIZE, SIZE), TH, PH,
                             supersample=1)
    with pytest.raises(fe.NoIndirectRegionError, match="holder"):
        fe.FisheyePipeline(no_shadow, dark=zero, flat=ones, reference=ones, reference_dark=zero)
    pipe = fe.FisheyePipeline(lut, dark=zero, flat=ones, reference=ones, reference_dark=zero)
    with pytest.raises(ZeroDenominatorError, match="dark"):
        pipe.distribution(zero)
    with pytest.raises(ZeroDenominatorError, match="no direct light"):
        pipe.distribution(ones)  # only the pedestal
    with pytest.raises(ShapeMismatchError, match="rebuild"):
        pipe.distribution(np.ones((10, 10)))


# --- HDR and flat field ------------------------------------------------------------------------


def test_hdr_merge_recovers_radiance_across_saturation():
    rad = np.logspace(1, 5, 200)  # ADU/s
    dark = 50.0
    sat = 65535.0
    times = [0.5, 0.05, 0.005]
    frames = [np.minimum(rad * t + dark, sat) for t in times]
    merged = fe.hdr_merge(frames, times, dark, sat)
    np.testing.assert_allclose(merged, rad, rtol=1e-12)
    always = fe.hdr_merge([np.full(3, sat)] * 2, [1.0, 0.5], 0.0, sat)
    np.testing.assert_allclose(always, sat / 0.5)
    with pytest.raises(ShapeMismatchError, match="one exposure"):
        fe.hdr_merge(frames, times[:2], dark, sat)
    with pytest.raises(NegativeValueError, match="> 0"):
        fe.hdr_merge(frames, [0.5, 0.0, 0.1], dark, sat)


def test_flat_field_from_synthetic_scan():
    rng = np.random.default_rng(2)
    h = w = 120
    yy, xx = np.mgrid[0:h, 0:w]
    resp = (1 - 0.3 * ((xx - 60) ** 2 + (yy - 60) ** 2) / 60**2) * (
        1 + 0.01 * rng.standard_normal((h, w)))
    frames = []
    for cx in range(0, w + 1, 15):
        for cy in range(0, h + 1, 15):
            disc = (xx - cx) ** 2 + (yy - cy) ** 2 < 22**2
            frames.append(np.where(disc, 1000.0 * resp, 0.0) + 10.0)
    flat = fe.synthesise_flat_field(frames, np.full((h, w), 10.0), erode_px=2)
    covered = flat > 0
    assert covered.mean() > 0.99
    expect = resp / resp[covered].mean()
    np.testing.assert_allclose(flat[covered], expect[covered], rtol=1e-9)
    with pytest.raises(GridCoverageError, match="no flat-field"):
        fe.synthesise_flat_field([], np.zeros((2, 2)))
    with pytest.raises(ShapeMismatchError, match="region of interest"):
        fe.synthesise_flat_field([np.zeros((3, 3))], np.zeros((2, 2)))


# --- the pose in the port from the occluders' edges ------------------------------------------


def test_pose_in_the_port_from_the_occluders_edges():
    # a camera pitched and rolled in its port images the lit sphere (the independent forward
    # model above, 1 % noise); starting from pose 0 with the right intrinsics, the fit puts the
    # baffle's and the holder's silhouettes back on the image's edges
    rng = np.random.default_rng(11)
    true = FisheyeCamera.from_focal_length_px(
        "equisolid", 180.0, 180.5, 258.0, 253.5, RS, pitch_deg=3.0, roll_deg=-4.0)
    img = _render(true, GEOM, lambda t, p: 0 * t, lambda t, p: 0.97 + 0 * t,
                  np.ones((SIZE, SIZE)), 2.0)
    img = img * (1 + 0.01 * rng.standard_normal(img.shape))
    start = fe.camera_from_record({**fe.camera_to_record(true), "pitch_deg": 0.0,
                                   "roll_deg": 0.0})
    est = fe.estimate_pose(start, GEOM, img)
    print(f"\npose fit: pitch {est.pitch_deg:.4f}° ± {est.u_pitch_deg:.4f}° (true 3), roll "
          f"{est.roll_deg:.4f}° ± {est.u_roll_deg:.4f}° (true −4)")
    assert est.pitch_deg == pytest.approx(3.0, abs=max(3 * est.u_pitch_deg, 0.05))
    assert est.roll_deg == pytest.approx(-4.0, abs=max(3 * est.u_roll_deg, 0.05))
    assert 0 < est.u_pitch_deg < 0.1 and 0 < est.u_roll_deg < 0.1
    # a frame without the features says so, not a pose
    with pytest.raises(GridCoverageError, match="occluder"):
        fe.estimate_pose(start, fe.SphereGeometry(RS), img)


# --- u(ks)'s fisheye inputs, evaluated from the images -----------------------------------------


def _cells_w2():
    return np.broadcast_to(np.maximum(np.sin(np.radians(TH)), math.radians(1) / 4)[:, None],
                           (TH.size, PH.size - 1)) ** 2


def test_cell_noise_from_halves_closed_form():
    """Halves with a known relative noise r each: the full capture (their mean) has r/√2."""
    rng = np.random.default_rng(3)
    th, ph = np.meshgrid(TH, PH[:-1], indexing="ij")
    signal = 1.0 + 0.5 * np.cos(np.radians(th)) ** 2 + 0.2 * np.sin(np.radians(ph))
    r = 0.02
    a = signal * (1 + r * rng.standard_normal(signal.shape))
    b = signal * (1 + r * rng.standard_normal(signal.shape))
    seen = np.ones(signal.shape, bool)
    seen[:20] = False  # hidden cells carry no data: left out
    a[:20] = 50.0
    est = fe.cell_noise_from_halves(a, b, seen, TH)
    assert est.cells == seen.sum()
    assert est.u_rel == pytest.approx(r / math.sqrt(2), rel=0.03)
    with pytest.raises(ShapeMismatchError):
        fe.cell_noise_from_halves(a, b[:, :-1], seen, TH)


def test_pipeline_cell_noise_and_indirect_level_u_against_injected_noise(lut):
    """Known per-pixel Gaussian noise on the DUT and reference images: the half-capture
    estimate of the per-cell noise is within 20 % of the full capture's true error (its cells
    against the noise-free image's), and the indirect level's u from its spread between
    image tiles within 35 % of the spread of c over repeated noise draws."""
    cam = lut.camera
    rng = np.random.default_rng(11)

    def intensity(t, p):
        return 1.0 + 0.5 * np.cos(np.radians(t)) ** 2

    def rho(t, p):
        return 0.97 + 0.0 * t

    e_ind = 30.0
    dut0 = _render(cam, GEOM, intensity, rho, 1.0, e_ind)
    ref0 = _render(cam, GEOM, lambda t, p: 0 * t, rho, 1.0, 20.0)
    zero = np.zeros((SIZE, SIZE))
    flat = np.ones((SIZE, SIZE))
    sigma_d = 0.004 * float(dut0.max())
    sigma_r = 0.002 * float(ref0.max())

    def noisy(img, sigma):
        return img + sigma * rng.standard_normal(img.shape)

    d_a, d_b = noisy(dut0, sigma_d), noisy(dut0, sigma_d)
    r_a, r_b = noisy(ref0, sigma_r), noisy(ref0, sigma_r)
    halves = []
    for d, r in ((d_a, r_a), (d_b, r_b)):
        p = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=r, reference_dark=zero)
        halves.append((p.direct_cells(d), p.seen))
    full = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=(r_a + r_b) / 2,
                              reference_dark=zero)
    clean = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=ref0, reference_dark=zero)
    seen = full.seen & clean.seen & halves[0][1] & halves[1][1]
    est = fe.cell_noise_from_halves(halves[0][0], halves[1][0], seen, TH)
    err = full.direct_cells((d_a + d_b) / 2) - clean.direct_cells(dut0)
    signal = clean.direct_cells(dut0)
    w2 = _cells_w2()
    truth = math.sqrt(np.sum(w2[seen] * err[seen] ** 2) / np.sum(w2[seen] * signal[seen] ** 2))
    assert truth > 1e-3  # the injected noise shows
    assert est.u_rel == pytest.approx(truth, rel=0.2)

    # the indirect level: its tile spread, each tile's noise from the halves, against
    # repeated draws of the noise (no variation of the level over the wall: τ ≈ 0)
    pipe = clean
    levels, noise, estimates, blind = [], [], [], []
    for _ in range(60):
        img_a, img_b = noisy(dut0, 6 * sigma_d), noisy(dut0, 6 * sigma_d)
        img = (img_a + img_b) / 2
        u = pipe.indirect_level_u(img, halves=((pipe, img_a), (pipe, img_b)))
        assert u.regions >= 8
        noise.append(u.noise_rel)
        estimates.append(u.u_rel)
        blind.append(pipe.indirect_level_u(img).u_rel)  # no halves: all scatter is τ
        levels.append(pipe.distribution(img).indirect_ratio)
    spread = float(np.std(levels, ddof=1) / np.mean(levels))
    assert spread > 0
    # the noise part is the level's spread over the draws; τ² estimated from a dozen tiles
    # adds its own uncertainty (never below the noise part, not far above it without a τ)
    assert float(np.sqrt(np.mean(np.square(noise)))) == pytest.approx(spread, rel=0.35)
    assert all(t >= nz for t, nz in zip(estimates, noise, strict=True))
    assert spread < float(np.sqrt(np.mean(np.square(estimates)))) < 2 * spread
    assert np.mean(blind) > 1.5 * np.mean(noise)  # conservative without the noise split
    # noise-free: the level is the same in every tile
    assert clean.indirect_level_u(dut0).u_rel < 1e-5


def test_indirect_level_u_takes_the_level_s_variation_over_the_wall():
    """The level differs between shadowed regions (the DUT's inter-reflected light not the
    reference's in shape): noise-free, u is that variation over the tiles, carried to the
    count-weighted level (a closed form of the tiles' levels)."""
    cam = _camera()
    lut = fe.build_lut(cam, GEOM, (SIZE, SIZE), TH, PH, supersample=2)
    zero = np.zeros((SIZE, SIZE))
    flat = np.ones((SIZE, SIZE))
    ref0 = _render(cam, GEOM, lambda t, p: 0 * t, lambda t, p: 0.97 + 0 * t, 1.0, 20.0)
    pix = pixel_grid(SIZE, SIZE)
    ripple = 1.0 + 0.01 * np.cos(np.radians(3 * np.nan_to_num(cam.pixel_directions(pix)[1])))
    dut0 = _render(cam, GEOM, lambda t, p: 1.0 + 0 * t, lambda t, p: 0.97 + 0 * t, 1.0,
                   30.0) * ripple
    pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=ref0, reference_dark=zero)
    u = pipe.indirect_level_u(dut0, halves=((pipe, dut0), (pipe, dut0)))
    q = pipe.ratio(dut0).ravel()[pipe._indirect_idx].astype(float)
    x = lut.map_x.ravel()[pipe._indirect_idx] // u.region_px
    y = lut.map_y.ravel()[pipe._indirect_idx] // u.region_px
    _, inv, n = np.unique(y * 10_000 + x, return_inverse=True, return_counts=True)
    level = np.bincount(inv, weights=q) / n
    tau2 = np.var(level, ddof=1)
    assert tau2 > 0
    expected = math.sqrt(tau2 * np.sum(n.astype(float) ** 2)) / n.sum() / u.level
    assert u.u_rel == pytest.approx(expected, rel=1e-6)


def test_fill_leave_out_is_exact_for_a_constant_and_matches_the_fill_error():
    """A constant fills exactly (leave-out error 0); for a smooth lobe hidden in a known cap
    and patch, the leave-out estimate is of the order of the fill's true error there."""
    th, ph = np.meshgrid(TH, PH[:-1], indexing="ij")
    seen = np.ones(th.shape, bool)
    seen[th < 18] = False  # a cap at the top (the holder's)
    seen[(np.abs(th - 90) < 9) & (np.abs(ph - 180) < 9)] = False  # the camera's port
    const = np.full(th.shape, 2.0)
    check = fe.fill_leave_out(np.where(seen, const, 0.0), seen, TH)
    assert check is not None and check.u_rel < 1e-9 and check.cells > 0
    d = direction_to_world(th, ph)
    axis = direction_to_world(20.0, 60.0)
    lobe = 1.0 + 1.5 * np.maximum(d @ axis, 0.0) ** 3 + 0.3 * d[..., 0]
    check = fe.fill_leave_out(np.where(seen, lobe, 0.0), seen, TH)
    assert check is not None
    assert check.ring_cells == 9  # half as deep as the hidden cap
    filled = fe.harmonic_fill(np.where(seen, lobe, 0.0), seen)
    w = np.sin(np.radians(th)) + 1e-3
    hidden = ~seen
    true = math.sqrt(np.sum(w[hidden] * (filled[hidden] - lobe[hidden]) ** 2)
                     / np.sum(w[hidden] * lobe[hidden] ** 2))
    assert true > 1e-3
    assert true / 2 < check.u_rel < 2 * true
    assert fe.fill_leave_out(lobe, np.ones(th.shape, bool), TH) is None


def test_indirect_level_u_with_a_fitted_auxiliary_lamp_against_repeated_draws():
    """The auxiliary lamp's direct light in the reference (β fitted with c from the shadows):
    u of the level the direct light is left with (δc and β's δ over the wall) from the fit
    through the image tiles, within 35 % of its spread over repeated noise draws."""
    aux = fe.AuxiliaryLamp("aux", (0.5 * RS, 0.0, 0.6 * RS), "none")
    geom = fe.SphereGeometry(RS, GEOM.occluders, auxiliary=aux)
    cam = _camera()
    lut = fe.build_lut(cam, geom, (SIZE, SIZE), TH, PH, supersample=2)
    pix = pixel_grid(SIZE, SIZE)
    ok = np.isfinite(cam.pixel_directions(pix)[0])
    wall = np.where(ok[..., None], cam.back_project(pix), [0.0, RS, 0.0])
    v = wall - np.asarray(aux.position_m)
    d2 = np.einsum("...i,...i", v, v)
    cos = np.einsum("...i,...i", wall, v) / (RS * np.sqrt(d2))
    lit = ~fe.rays_blocked(np.asarray(aux.position_m), v, geom.occluders)
    h = np.where(lit & (cos > 0), RS * RS * cos / d2, 0.0)
    beta = 0.05

    def rho(t, p):
        return 0.97 + 0.0 * t

    dut0 = _render(cam, geom, lambda t, p: 1.0 + 0.5 * np.cos(np.radians(t)) ** 2, rho, 1.0,
                   30.0)
    ref0 = _render(cam, geom, lambda t, p: 0 * t, rho, 1.0, 20.0) * (1 + beta * h)
    zero = np.zeros((SIZE, SIZE))
    flat = np.ones((SIZE, SIZE))
    pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=ref0, reference_dark=zero)
    clean = pipe.distribution(dut0)
    assert clean.aux_direct_source == "fit"
    assert clean.aux_direct_ratio == pytest.approx(beta, rel=0.1)
    c0 = clean.indirect_ratio
    m = float((pipe.ratio(dut0) * pipe._h * pipe._usable_f).sum() / pipe._n_usable) / c0
    rng = np.random.default_rng(17)
    sigma = 0.01 * float(dut0.max())
    errors, estimates = [], []
    for _ in range(24):
        img_a = dut0 + math.sqrt(2) * sigma * rng.standard_normal(dut0.shape)
        img_b = dut0 + math.sqrt(2) * sigma * rng.standard_normal(dut0.shape)
        img = (img_a + img_b) / 2
        dist = pipe.distribution(img)
        errors.append(m * (dist.aux_direct_ratio - clean.aux_direct_ratio)
                      - (dist.indirect_ratio - c0) / c0)
        u = pipe.indirect_level_u(img, halves=((pipe, img_a), (pipe, img_b)))
        assert u.regions >= 8
        estimates.append(u.noise_rel)
    truth = float(np.sqrt(np.mean(np.square(errors))))
    assert truth > 0
    assert float(np.sqrt(np.mean(np.square(estimates)))) == pytest.approx(truth, rel=0.35)
