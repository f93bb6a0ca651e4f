"""The camera's ``radiosity`` render: the frame is the twin's radiosity solution seen through
the lens — direct light per pixel from where the lab puts each lamp, the inter-reflected light
of the wall cell the pixel's ray meets (``SphereTwin.first_hit`` from the camera), a baffle
cell's own exitance — and what it shows about the fisheye method's reference image: the
auxiliary lamp lights the wall directly as well (≈ 1/M of its light, more near its port), which
the pipeline's premise (the reference is inter-reflected light only) leaves out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spherelab.photometry import fisheye as fe
from spherelab.simulators import truth
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel, blocked
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.radiosity import IntensityTable, PointSource
from spherelab.simulators.records import station_records


def _on(lab, clock, channel: str, current_a: float, voltage_v: float) -> None:
    a = 0.0
    while a < current_a:
        a = min(current_a, a + 0.1)
        lab.set_supply(channel, output_on=True, voltage_set_v=voltage_v, current_set_a=a)
        clock.advance(5.0)


def _off(lab, channel: str) -> None:
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


@pytest.fixture(scope="module")
def rig():
    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=1)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=384, height=384), seed=7,
                           render="radiosity")
    lab.camera_sims = {"fisheye": sim}
    return lab, clock, sim


def test_radiosity_frame_is_the_twins_solution(rig):
    lab, clock, sim = rig
    assert not sim.sphere_luminance().any()  # nothing lit: a black sphere
    lab.mount("led_omni")
    _on(lab, clock, "supply_dut", lab.lamp("led_omni").rated_current_a, 60.0)
    clock.advance(3600.0)
    lum = sim.sphere_luminance()
    sc = sim._scene
    twin = lab.sphere.twin
    flux = lab.lamp("led_omni").flux_lm(clock.now())
    # the twin's own solve (its cached-LU path, not the camera's), at x = s·ρ_band
    g = lab.sphere.grid
    term = twin.source_term(PointSource(IntensityTable(g.theta_deg, g.phi_deg,
                                                       lab.lamp("led_omni").intensity_per_lm)))
    s = 1.0 - lab.lamp("led_omni").absorption
    sol = twin.solve(term, s * sc.rho_band)
    per_lm = flux / term.flux
    inc = lum[sim._in_circle]
    # wall pixels the centre's direct light reaches: ρ(P)/π·(I/Rs² + the cell's G·B)
    rs = lab.sphere.radius_m
    w = sc.pix_wall
    lit = (w & twin.wall_visible_from(np.zeros(3), sc.wall_points)
           & ~blocked(np.zeros(3), sc.wall_points, sim.objects))
    assert lit.sum() > 0.8 * w.sum() and (w & ~lit).any()  # the holder's and baffles' shadows
    intensity = term.flux * per_lm * IntensityTable(
        g.theta_deg, g.phi_deg, lab.lamp("led_omni").intensity_per_lm)(sc.theta, sc.phi)
    indirect = (sol.irradiance - term.irradiance)[sc.cell] * per_lm
    expect = sc.rho_px / math.pi * (intensity / rs**2 + indirect)
    np.testing.assert_allclose(inc[lit], expect[lit], rtol=1e-6)
    # in a shadow only the inter-reflected light remains
    shade = w & ~lit
    np.testing.assert_allclose(inc[shade], (sc.rho_px / math.pi * indirect)[shade], rtol=1e-6)
    # a baffle cell shows its own exitance ρ·H/π
    b = sc.pix_baffle
    assert b.any()
    rho_real = twin.reflectance(sc.rho_band)
    np.testing.assert_allclose(inc[b], (rho_real[sc.cell] * sol.irradiance[sc.cell] * per_lm
                                        / math.pi)[b], rtol=1e-6)
    # the camera's band: the coating's V(λ)-weighted mean, not one wavelength
    assert lab.sphere.reflectance.min() < sc.rho_band < lab.sphere.reflectance.max()
    # the frame follows the lamp's flux in lab time
    _off(lab, "supply_dut")
    clock.advance(600.0)
    _on(lab, clock, "supply_dut", lab.lamp("led_omni").rated_current_a, 60.0)
    cold = sim.sphere_luminance().sum() / lab.lamp("led_omni").flux_lm(clock.now())
    clock.advance(3600.0)
    warm = sim.sphere_luminance().sum() / lab.lamp("led_omni").flux_lm(clock.now())
    assert cold == pytest.approx(warm, rel=1e-9)
    _off(lab, "supply_dut")
    lab.mount(None)
    clock.advance(600.0)


def test_geometry_record_lists_the_baffles_the_radiosity_render_shows(rig):
    lab, _clock, sim = rig
    rec = station_records(lab, "all")["sphere_geometry"]
    names = [o["name"] for o in rec["occluders"]]
    assert names == [o.name for o in sim.scene_objects]
    assert {d.baffle.name for d in lab.sphere.twin.discs} <= set(names)


def test_pipeline_takes_the_auxiliary_lamps_direct_light_out_of_its_reference(rig):
    """Noise-free frames through the product's pipeline with the records from the truth. The
    reference frame holds the auxiliary lamp's own direct light as well as its inter-reflected
    light (what the twin solves). With the lamp placed in the sphere_geometry record the
    pipeline fits that direct light's share β from the shadows (decision 0016) and gets ks
    within 0.01 % and the distribution within 99; the same record without the lamp (the old
    premise that its light is inter-reflected only) misses the DUT's distribution (closeness
    below the reference's 95.8) and ks several times further."""
    lab, clock, sim = rig
    size = sim.sensor.width
    rec = station_records(lab, "all")
    assert rec["sphere_geometry"]["auxiliary_lamp"]["baffle"] == "auxiliary baffle"
    theta = np.array(rec["srdf"]["theta_deg"])
    phi = np.array(rec["srdf"]["phi_deg"])
    srdf = np.array(rec["srdf"]["srdf"])
    i_std = np.array(rec["standard_lamp.std_1"]["relative_intensity"])
    camera = fe.camera_from_record(rec["camera_intrinsics"])
    declared = fe.geometry_from_record(rec["sphere_geometry"])
    undeclared = fe.geometry_from_record({k: v for k, v in rec["sphere_geometry"].items()
                                          if k != "auxiliary_lamp"})
    flat = np.array(rec["flat_field"]["flat"], np.float32)
    zero = np.zeros((size, size), np.float32)
    dut = "led_panel"
    lamp = lab.lamp(dut)
    lab.mount(dut)
    _on(lab, clock, "supply_aux", 1.6, 14.0)
    clock.advance(300.0)
    ref = (sim.sphere_luminance() * sim.response).astype(np.float32)
    _off(lab, "supply_aux")
    _on(lab, clock, "supply_dut", lamp.rated_current_a, 60.0)
    clock.advance(3600.0)
    img = (sim.sphere_luminance() * sim.response).astype(np.float32)
    _off(lab, "supply_dut")
    lab.mount(None)
    clock.advance(600.0)
    ks_true = truth.spatial_ks(lab, dut, "std_1")
    out = {}
    for name, geometry in (("declared", declared), ("undeclared", undeclared)):
        lut = fe.build_lut(camera, geometry, (size, size), theta, phi)
        pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat, reference=ref, reference_dark=zero)
        dist = pipe.distribution(img)
        ks = fe.spatial_correction_from_distribution(dist, srdf, i_std)
        out[name] = (100 * (ks / ks_true - 1),
                     fe.closeness_score(theta, phi, dist.intensity_per_lm,
                                        lamp.intensity_per_lm), dist)
        if name == "declared":
            # shadows that all get the same share of the lamp's direct light cannot fit β:
            # it comes from the declared wall reflectance instead
            rho = rec["sphere_geometry"]["wall_reflectance"]
            assert 0.95 < rho < 1.0
            pipe._h_ind = np.full_like(pipe._h_ind, 0.4)
            q = pipe.ratio(img).ravel()[pipe._indirect_idx]
            _c, beta, how = pipe._indirect_level(q)
            assert how == "reflectance" and beta == pytest.approx((1 - rho) / rho)
    print(f"\n{dut}: ks deviation / closeness — auxiliary lamp declared "
          f"{out['declared'][0]:+.4f} % / {out['declared'][1]:.2f} "
          f"(β {out['declared'][2].aux_direct_ratio:.4f}); not declared "
          f"{out['undeclared'][0]:+.4f} % / {out['undeclared'][1]:.2f}")
    fitted = out["declared"][2]
    assert fitted.aux_direct_source == "fit" and 0.01 < fitted.aux_direct_ratio < 0.06
    assert out["undeclared"][2].aux_direct_ratio == 0.0
    assert abs(out["declared"][0]) < 0.01 and out["declared"][1] > 99.0
    assert out["undeclared"][1] < 95.8
    assert abs(out["undeclared"][0]) > 3 * abs(out["declared"][0])


def test_radiosity_camera_is_served_and_chosen_by_its_param():
    from spherelab.drivers.cameras import open_camera
    from spherelab.simulators.fisheye_camera import build_camera, serve

    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=3)
    sim = build_camera(lab, "fisheye", {"render": "radiosity", "width": 128, "height": 128})
    assert sim.render_mode == "radiosity"
    assert build_camera(lab, "fisheye", {"width": 64, "height": 64}).render_mode == "radiosity"
    assert build_camera(lab, "fisheye", {"render": "lab", "width": 64,
                                         "height": 64}).render_mode == "lab"
    with pytest.raises(ValueError, match="render 'raytrace' is not one of"):
        build_camera(lab, "fisheye", {"render": "raytrace", "width": 64, "height": 64})
    url, close = serve(sim)  # warms the tables up beside the server
    cam = open_camera(url)
    try:
        cam.set_pixel_format("Mono16")
        dark = cam.acquire().data.astype(float)
        _on(lab, clock, "supply_aux", 1.6, 14.0)
        clock.advance(300.0)
        lit = cam.acquire().data.astype(float)
        assert lit.shape == (128, 128)
        inside = sim._in_circle
        assert lit[inside].mean() > 5 * dark[inside].mean()
    finally:
        cam.close()
        close()
