"""End to end in the virtual lab: the simulated fisheye camera served on 127.0.0.1, opened through
the camera interface (sim://), the protocol's capture steps, and the pipeline's ks and
distribution against the lab's truth for every DUT of the default scenario at default noise —
with the lens model and geometry from the records `spherelab sim --calibrations all` writes, never
from the camera (whose interface reports what a real camera reports)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spherelab.drivers.camera import CameraNotFound, FrameTimeout, UnsupportedControl
from spherelab.drivers.cameras import open_camera
from spherelab.drivers.sim_camera import SimCamera
from spherelab.photometry import fisheye as fe
from spherelab.protocols import fisheye as steps
from spherelab.simulators import fisheye_camera as twin
from spherelab.simulators import truth
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel, serve
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.lab_api import Fault, InstrumentSpec
from spherelab.simulators.records import TRUTH_LABEL, station_records

SIZE = 768


def _ramp(lab, clock, channel: str, target_a: float, voltage_v: float, step_a: float = 0.1):
    current = 0.0
    while current < target_a:
        current = min(target_a, current + step_a)
        lab.set_supply(channel, output_on=True, voltage_set_v=voltage_v, current_set_a=current)
        clock.advance(5.0)


def _off(lab, channel: str) -> None:
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


@pytest.fixture(scope="module")
def rig():
    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=1)
    # the default scenario has no camera instrument yet; declare one so faults can target it
    lab.instruments.append(InstrumentSpec("fisheye", "camera", "fisheye-sim"))
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=SIZE, height=SIZE), seed=7)
    lab.camera_sims = {"fisheye": sim}  # as start_servers keeps them: the records are its
    url, close = serve(sim)
    cam = open_camera(url)
    yield lab, clock, sim, cam
    cam.close()
    close()


def test_sim_camera_wire_controls_and_metadata(rig):
    lab, clock, _sim, cam = rig
    assert isinstance(cam, SimCamera)
    assert cam.get_region() == (0, 0, SIZE, SIZE)
    cam.set_pixel_format("Mono12")
    cam.set_exposure_us(1234.0)
    cam.set_gain_db(6.0)
    clock.advance(10.0)
    f = cam.acquire()
    assert f.data.dtype == np.uint16 and f.data.shape == (SIZE, SIZE) and f.data.max() <= 4095
    assert (f.meta.exposure_us, f.meta.gain_db, f.meta.pixel_format) == (1234.0, 6.0, "Mono12")
    assert f.meta.timestamp_s == clock.now()
    assert f.meta.temperature_c == pytest.approx(lab.ambient()[0] + 6.0)
    cam.set_pixel_format("Mono8")
    assert cam.acquire().data.dtype == np.uint8
    cam.set_region(100, 50, 64, 32)
    assert cam.acquire().data.shape == (32, 64)
    with pytest.raises(UnsupportedControl, match="leaves"):
        cam.set_region(SIZE - 10, 0, 64, 32)
    cam.set_region(0, 0, SIZE, SIZE)
    with pytest.raises(UnsupportedControl, match="ExposureTime"):
        cam.set_exposure_us(1e9)
    with pytest.raises(UnsupportedControl, match="no feature"):
        cam.get_feature("Nope")
    cam.set_pixel_format("Mono16")
    cam.set_gain_db(0.0)


def test_sim_image_follows_the_lab_and_matches_wall_radiance(rig):
    lab, clock, _sim, _cam = rig
    # the ``lab`` render: its wall pixels are the lab's wall radiance (the default ``radiosity``
    # render is checked against the twin in test_radiosity_render.py)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=SIZE, height=SIZE), seed=7,
                           render="lab")
    dark_lum = sim.sphere_luminance()
    assert not dark_lum.any()  # nothing lit: a black sphere
    lab.mount("led_omni")
    lab.set_supply("supply_dut", output_on=True, voltage_set_v=60.0, current_set_a=0.3)
    clock.advance(3600.0)
    lum = sim.sphere_luminance()
    # unshadowed wall pixels carry exactly the lab's wall radiance (independent evaluation)
    wall = sim._in_circle & ~sim._occluded & ~sim._shadow
    assert (~sim._lab_lit & wall).any()  # the lab's shadow cones are in the comparison
    ys, xs = np.nonzero(wall)
    pick = np.random.default_rng(0).choice(ys.size, 2000, replace=False)
    expect = lab.wall_radiance(sim._theta[ys[pick], xs[pick]], sim._phi[ys[pick], xs[pick]])
    np.testing.assert_allclose(lum[ys[pick], xs[pick]], expect, rtol=1e-9)
    # in the holder plate's shadow (beyond the lab's own shadow cones) only the
    # inter-reflected part remains
    shadow = sim._shadow & ~sim._occluded & sim._lab_lit
    ys, xs = np.nonzero(shadow)
    full = lab.wall_radiance(sim._theta[ys, xs], sim._phi[ys, xs])
    assert np.all(lum[ys, xs] < full)
    # the camera's signal follows the DUT's warm-up flux (lab time)
    _off(lab, "supply_dut")
    clock.advance(600.0)
    lab.set_supply("supply_dut", output_on=True, voltage_set_v=60.0, current_set_a=0.3)
    cold = sim.sphere_luminance().sum()
    flux_cold = lab.lamp("led_omni").flux_lm(clock.now())
    clock.advance(3600.0)
    warm = sim.sphere_luminance().sum()
    flux_warm = lab.lamp("led_omni").flux_lm(clock.now())
    assert flux_cold / flux_warm > 1.02  # still warming up: a real difference to follow
    assert cold / warm == pytest.approx(flux_cold / flux_warm, rel=1e-9)
    _off(lab, "supply_dut")
    lab.mount(None)
    clock.advance(600.0)


def test_dropped_link_is_recovered_and_a_dead_server_is_typed(rig):
    lab, _clock, _sim, cam = rig
    lab.add_fault(Fault("fisheye", "disconnect", count=1))
    f = cam.acquire()
    assert f.data.shape == (SIZE, SIZE) and cam.reconnects >= 1
    lab.add_fault(Fault("fisheye", "timeout", {"seconds": 0.6}, count=None))
    cam.retries = 0
    with pytest.raises(FrameTimeout):
        cam.acquire(timeout_s=0.2)
    lab.clear_faults("fisheye")
    cam.retries = 2
    import time

    time.sleep(0.7)
    assert cam.acquire().data.shape == (SIZE, SIZE)
    with pytest.raises(CameraNotFound, match="spherelab sim"):
        open_camera("sim://127.0.0.1:1")


def test_camera_info_carries_no_truth(rig):
    _lab, _clock, _sim, cam = rig
    info = cam._call({"op": "info"})  # the wire itself
    assert set(info) == {"ok", "model", "vendor", "serial", "name", "sensor_width",
                         "sensor_height", "pixel_formats", "features"}
    assert set(cam.info) == set(info) - {"ok"}
    text = repr(info)
    for word in ("calibration", "geometry", "focal", "kb", "pitch", "roll", "flat", "occluder",
                 "radius", "mapping"):
        assert word not in text, word
    assert cam.get_feature("DeviceSerialNumber") == "FSH-0001"


def _records(lab):
    records = station_records(lab, "all")
    for kind in ("camera_intrinsics", "sphere_geometry", "flat_field"):
        assert records[kind]["provenance"]["label"] == TRUTH_LABEL
    return records


def test_ks_and_distribution_against_truth_for_every_dut(rig, capsys):
    """ks within 0.05 % with the records derived from the twin's truth — and off with the
    datasheet's lens (the camera as built is not the datasheet's, and the analysis only knows
    what the records say)."""
    lab, clock, _sim, cam = rig
    records = _records(lab)
    theta = np.array(records["srdf"]["theta_deg"])
    phi = np.array(records["srdf"]["phi_deg"])
    srdf = np.array(records["srdf"]["srdf"])
    i_std = np.array(records["standard_lamp.std_1"]["relative_intensity"])
    model = fe.camera_from_record(records["camera_intrinsics"])
    geometry = fe.geometry_from_record(records["sphere_geometry"])
    lut = steps.lut_for(model, geometry, cam, theta, phi)
    flat = np.array(records["flat_field"]["flat"], np.float32)
    nominal, _ = twin.datasheet_lens(SIZE, SIZE)
    sheet = fe.camera_from_record(twin.intrinsics_record(
        nominal, twin.Mount(lab.sphere.radius_m), SIZE, SIZE))
    lut_sheet = steps.lut_for(sheet, geometry, cam, theta, phi)
    cam.set_pixel_format("Mono16")
    rows = []
    for dut in lab.lamps_of_kind("dut"):
        lamp = lab.lamp(dut)
        lab.mount(dut)
        _ramp(lab, clock, "supply_aux", 1.6, 14.0)
        clock.advance(300.0)
        cam.set_scene("sphere")
        ref = steps.reference_image(cam, n_frames=12, n_dark=4)
        _off(lab, "supply_aux")
        lab.set_supply("supply_dut", output_on=True, voltage_set_v=60.0,
                       current_set_a=lamp.rated_current_a)
        clock.advance(3600.0)
        img = steps.dut_image(cam, n_frames=12, n_dark=4)
        result = steps.distribution_and_ks(lut, flat, ref, img, srdf, i_std)
        off = steps.distribution_and_ks(lut_sheet, flat, ref, img, srdf, i_std)
        ks_true = truth.spatial_ks(lab, dut, "std_1")
        close = fe.closeness_score(theta, phi, result.distribution.intensity_per_lm,
                                   lamp.intensity_per_lm)
        rows.append((dut, result.ks, ks_true, 100 * (result.ks / ks_true - 1), close,
                     100 * (off.ks / ks_true - 1)))
        _off(lab, "supply_dut")
        clock.advance(600.0)
    lab.mount(None)
    with capsys.disabled():
        print("\nDUT            ks(fisheye)  ks(true)   deviation  closeness  datasheet lens")
        for dut, ks, kt, dev, close, dev_sheet in rows:
            print(f"{dut:14s} {ks:.6f}     {kt:.6f}   {dev:+.4f} %  {close:6.2f}     "
                  f"{dev_sheet:+.4f} %")
    for dut, _, _, dev, close, _ in rows:
        assert abs(dev) < 0.05, f"{dut}: ks off by {dev:+.4f} %"
        assert close > 95.8, f"{dut}: closeness {close:.2f}"  # the reference's 95.8/100
    # the datasheet's lens images the wall elsewhere: ks is off beyond the method's 0.05 %
    assert max(abs(r[5]) for r in rows) > 0.05, rows


def test_intrinsics_record_images_the_wall_where_the_twin_does(rig):
    """The record the twin derives (a Kannala–Brandt fit of its equisolid-based lens, in the
    record's frame) and the twin's own optics agree to 0.01 px; the datasheet's do not."""
    lab, _clock, sim, _cam = rig
    from spherelab.photometry.camera import direction_to_world

    th, ph = np.meshgrid(np.linspace(1.0, 179.0, 90), np.linspace(0.0, 359.0, 180),
                         indexing="ij")
    wall = direction_to_world(th, ph, lab.sphere.radius_m)
    got = fe.camera_from_record(_records(lab)["camera_intrinsics"]).project(wall)
    want = sim.project_directions(th, ph)
    both = np.isfinite(got).all(-1) & np.isfinite(want).all(-1)
    assert both.sum() > 0.4 * th.size
    assert np.array_equal(both, np.isfinite(want).all(-1) & (np.isfinite(got).all(-1)))
    assert np.max(np.linalg.norm(got[both] - want[both], axis=-1)) < 0.01
    nominal, _ = twin.datasheet_lens(SIZE, SIZE)
    sheet = fe.camera_from_record(twin.intrinsics_record(
        nominal, twin.Mount(lab.sphere.radius_m), SIZE, SIZE)).project(wall)
    ok = both & np.isfinite(sheet).all(-1)
    assert np.median(np.linalg.norm(sheet[ok] - want[ok], axis=-1)) > 3.0


@pytest.fixture(scope="module")
def small_rig():
    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=2)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=320, height=320), seed=3)
    url, close = serve(sim)
    cam = open_camera(url)
    yield lab, sim, cam
    cam.close()
    close()


def test_publication_iv_flat_field_recovers_vignetting_and_prnu(small_rig):
    _, sim, cam = small_rig
    cam.set_pixel_format("Mono16")
    cam.set_exposure_us(17500.0)  # the opening at 1000 cd/m²: ~70 % of full well on axis

    def move(x_deg: float, y_deg: float) -> None:
        cam.set_scene("flat_scan", ScanXDeg=x_deg, ScanYDeg=y_deg, OpeningRadiusDeg=20.0)

    flat = steps.flat_field_scan(cam, steps.scan_positions(88.0, 14.0), move, n_frames=4)
    truth_flat = sim.response
    covered = flat > 0
    circle = truth_flat > 0
    # the scan reaches out to the part of the field the pipeline uses (θoa ≤ 86°); the eroded
    # rim of the image circle itself is never inside an opening
    used = circle & (np.nan_to_num(sim._theta_oa, nan=99.0) <= 85.0)
    assert covered[used].mean() > 0.995
    both = covered & circle
    expect = truth_flat / truth_flat[both].mean()
    err = flat[both] / expect[both] - 1
    assert np.sqrt(np.mean(err**2)) < 4e-3  # vignetting (35 % at the rim) and 1 % PRNU
    # the PRNU pattern itself is recovered, not just the smooth fall-off
    prnu = truth_flat[both] / (1 - 0.35 * (np.nan_to_num(sim._theta_oa)[both] / 90) ** 2)
    got = flat[both] / (1 - 0.35 * (np.nan_to_num(sim._theta_oa)[both] / 90) ** 2)
    assert np.corrcoef(prnu, got)[0, 1] > 0.9
    cam.set_scene("sphere")


def test_checkerboard_calibration_reproduces_the_lens():
    lab = VirtualLab.from_scenario("default", clock=ManualClock(), seed=4)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=640, height=640), seed=5)
    url, close = serve(sim)
    cam = open_camera(url)
    # board centred on the axis, then shifted and tilted into every quadrant
    poses = []
    for k, (dx, dy) in enumerate([(0.0, 0.0), (0.08, 0.0), (-0.08, 0.0), (0.0, 0.07),
                                  (0.0, -0.07), (0.07, 0.06), (-0.07, -0.06), (0.07, -0.06),
                                  (-0.07, 0.06)]):
        rx = 0.35 * math.sin(1.3 * k)
        ry = 0.35 * math.cos(1.7 * k)
        poses.append(([rx, ry, 0.05 * k], [-0.08 + dx, -0.05 + dy, 0.22]))
    cam.set_exposure_us(20000.0)

    def show(pose):
        rvec, tvec = pose
        cam.set_scene("checkerboard", BoardRvec=rvec, BoardTvec=tvec, BoardPattern=[9, 6],
                      BoardSquareM=0.02, BoardLuminance=1000.0)

    result = steps.geometric_calibration(
        cam, poses, show, pattern_size=(9, 6), square_size_m=0.02,
        sphere_radius_m=sim.mount.radius_m, pitch_deg=sim.mount.pitch_deg,
        roll_deg=sim.mount.roll_deg, n_frames=1)
    assert result.images_used >= 6
    assert result.rms_px < 0.6  # 2×2-supersampled edges limit corner finding
    # the calibrated Kannala–Brandt model images wall points where the twin's lens does, over
    # the part of the field the boards covered
    th = np.linspace(40.0, 140.0, 41)
    ph = np.linspace(-40.0, 40.0, 41)
    from spherelab.photometry.camera import direction_to_world

    tt, pp = np.meshgrid(th, ph, indexing="ij")
    wall = direction_to_world(tt, pp, sim.mount.radius_m)
    true_px = sim.project_directions(tt, pp)
    got_px = result.camera.project(wall)
    ok = np.isfinite(true_px).all(axis=-1)
    assert np.nanmax(np.linalg.norm(got_px[ok] - true_px[ok], axis=-1)) < 1.0
    cam.close()
    close()


def test_sensor_saturation_bit_depth_and_dark_signal(small_rig):
    _, sim, cam = small_rig
    cam.set_scene("flat_scan", ScanXDeg=0.0, ScanYDeg=0.0, OpeningRadiusDeg=30.0,
                  OpeningLuminance=1000.0)
    cam.set_exposure_us(1e6)  # far beyond full well
    for fmt, full in (("Mono8", 255), ("Mono12", 4095), ("Mono16", 65535)):
        cam.set_pixel_format(fmt)
        f = cam.acquire().data
        assert f.max() == full and np.count_nonzero(f == full) > 1000
    cam.set_pixel_format("Mono16")
    cam.set_exposure_us(2e6)
    dark = cam.dark_frame(4)
    # black level 1 % of full scale + dark current (25 e⁻/s at 25 °C, doubling per 6.3 °C)
    t_c = sim.sensor_temperature_c()
    e_dark = 25.0 * 2 ** ((t_c - 25.0) / 6.3) * 2.0
    expect = 0.01 * 65535 + e_dark * 65535 / 20000.0
    assert dark.data.mean() == pytest.approx(expect, rel=2e-3)
    # the shutter is open again afterwards
    assert cam.get_feature("Scene") == "flat_scan"
    cam.set_exposure_us(20000.0)
    cam.set_scene("sphere")


def test_exposure_bracket_hdr_merge_is_linear_beyond_saturation(small_rig):
    _, sim, cam = small_rig
    cam.set_pixel_format("Mono16")
    cam.set_scene("flat_scan", ScanXDeg=0.0, ScanYDeg=0.0, OpeningRadiusDeg=40.0,
                  OpeningLuminance=1000.0)
    bracket = cam.exposure_bracket([80000.0, 17500.0, 4000.0], n=2, with_darks=True)
    frames = [f.data for f, _ in bracket]
    darks = [d.data for _, d in bracket]
    times = [f.exposure_us * 1e-6 for f, _ in bracket]
    assert frames[0].max() >= 65535 * 0.99  # the longest exposure saturates the opening
    merged = fe.hdr_merge(frames, times, darks, 65535)
    lit = sim._flat_scan_luminance() > 0
    s = sim.sensor
    truth_adu_s = (1000.0 * s.responsivity_e_per_cd_m2_s * sim.response
                   * sim.adu_per_electron())
    ratio = merged[lit] / truth_adu_s[lit]
    assert np.median(ratio) == pytest.approx(1.0, abs=3e-3)
    assert np.percentile(np.abs(ratio - 1), 99) < 0.03
    cam.set_scene("sphere")


def test_typed_errors_of_steps_and_wire(small_rig):
    from spherelab.drivers.errors import DeviceError

    _, _, cam = small_rig
    cam.set_pixel_format("Mono16")
    cam.set_scene("flat_scan", ScanXDeg=0.0, ScanYDeg=0.0, OpeningRadiusDeg=30.0,
                  OpeningLuminance=1000.0)
    with pytest.raises(steps.FisheyeStepError, match="saturates"):
        steps.capture(cam, n_frames=1, n_dark=1, exposure_us=1e6)
    with pytest.raises(DeviceError, match="unknown op"):
        cam._call({"op": "nope"})
    cam.set_exposure_us(20000.0)
    cam.set_scene("sphere")


def test_garbled_reply_is_recovered_by_a_fresh_link(small_rig):
    lab, _, cam = small_rig
    lab.instruments.append(InstrumentSpec("fisheye", "camera", "fisheye-sim"))
    before = cam.reconnects
    lab.add_fault(Fault("fisheye", "garbage", count=1))
    frame = cam.acquire()
    assert frame.data.shape == (320, 320)
    assert cam.reconnects == before + 1


def test_missing_aravis_is_a_camera_error_naming_the_fix(monkeypatch):
    import sys
    import types

    from spherelab.drivers.aravis_camera import load_aravis
    from spherelab.drivers.camera import CameraError

    fake_gi = types.ModuleType("gi")

    def require_version(name, version):
        raise ValueError(f"Namespace {name} not available")

    fake_gi.require_version = require_version
    monkeypatch.setitem(sys.modules, "gi", fake_gi)
    with pytest.raises(CameraError, match="scripts/install-aravis"):
        load_aravis()
