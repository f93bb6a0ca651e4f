"""Time, supplies, lamps' dynamics, mounting and faults of the virtual lab."""

from __future__ import annotations

import itertools
import math
import tomllib

import numpy as np
import pytest

from spherelab.simulators.clock import ClockError, ManualClock, ScaledClock
from spherelab.simulators.faults import FaultError
from spherelab.simulators.lab import LabError, VirtualLab
from spherelab.simulators.lab_api import Fault, LabClock, LabPort, SupplyState
from spherelab.simulators.scenario import SCENARIO_DIR

DEFAULT = tomllib.loads((SCENARIO_DIR / "default.toml").read_text(encoding="utf-8"))
STD = DEFAULT["lamps"]["std_1"]


# --- clocks ---------------------------------------------------------------------------------

def test_clocks_satisfy_the_lab_api(vlab):
    assert isinstance(ManualClock(), LabClock)
    assert isinstance(ScaledClock(600), LabClock)
    assert isinstance(vlab, LabPort)


def test_scaled_clock_runs_scale_times_faster_than_wall_time():
    import time

    epoch = time.time() - 2.0
    clock = ScaledClock(50.0, epoch_unix=epoch)
    before = (time.time() - epoch) * 50.0
    now = clock.now()
    after = (time.time() - epoch) * 50.0
    assert before <= now <= after  # lab = (wall − epoch)·scale, bracketed by wall readings
    start = clock.now()
    clock.sleep(5.0)  # 0.1 wall s
    assert clock.now() - start >= 5.0


def test_manual_clock_moves_only_when_told():
    c = ManualClock(start_s=10.0)
    assert c.now() == 10.0
    c.sleep(5.0)
    c.advance(2.5)
    assert c.now() == 17.5
    c.sleep_until(16.0)
    assert c.now() == 17.5
    c.sleep_until(20.0)
    assert c.now() == 20.0


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf")])
def test_scaled_clock_rejects_bad_scale(bad):
    with pytest.raises(ClockError, match="time_scale"):
        ScaledClock(bad)


def test_clocks_refuse_to_go_backwards():
    with pytest.raises(ClockError, match="lab_seconds"):
        ManualClock().advance(-1)
    with pytest.raises(ClockError, match="lab_seconds"):
        ScaledClock(10).sleep(-1)


# --- warm-up under time scaling -------------------------------------------------------------

@pytest.mark.parametrize("scale", [60.0, 600.0])
def test_warm_up_follows_its_time_constant_in_lab_time(scale, scenario_variant):
    tau = 20.0
    def fast_led(d):
        d["lamps"]["led_omni"]["warmup_tau_s"] = tau
        # no spectral shift, so the photometer (f1′ ≠ 0) sees the flux curve itself
        d["lamps"]["led_omni"]["warmup_shift_nm"] = 0.0
    lab = VirtualLab.from_scenario(scenario_variant(fast_led), clock=ScaledClock(scale))
    lab.mount("led_omni")
    lab.set_supply("supply_dut", output_on=True, voltage_set_v=30.0, current_set_a=0.3)
    t0 = lab.setpoints()[-1]["t_s"]  # the switch-on instant, stamped in lab time
    lamp = lab.lamp("led_omni")
    c = DEFAULT["lamps"]["led_omni"]["cold_flux_ratio"]
    warm = DEFAULT["lamps"]["led_omni"]["rated_flux_lm"]
    warm_signal = lab.photometer_signal_a(t0 + 1e6)
    for offset in (5.0, 20.0, 40.0, 60.0):
        lab.clock.sleep_until(t0 + offset)
        t = lab.clock.now()
        assert t >= t0 + offset
        expected = warm * (1 + (c - 1) * math.exp(-(t - t0) / tau))  # first order, τ
        assert lamp.flux_lm(t) == pytest.approx(expected, rel=1e-12)
        # the photometer follows the same curve
        assert lab.photometer_signal_a(t) / warm_signal == pytest.approx(expected / warm,
                                                                        rel=1e-12)


def test_warm_up_curves_at_60x_and_600x_coincide_at_the_same_lab_times(scenario_variant):
    def fast(d):
        d["lamps"]["led_panel"]["warmup_tau_s"] = 15.0
        d["lamps"]["led_panel"]["warmup_shift_nm"] = 0.0
    path = scenario_variant(fast)
    offsets = (1.0, 5.0, 15.0, 30.0, 45.0)
    curves, sampled = [], []
    for scale in (60.0, 600.0):
        clock = ScaledClock(scale)
        lab = VirtualLab.from_scenario(path, clock=clock)
        lab.mount("led_panel")
        lab.set_supply("supply_dut", output_on=True, voltage_set_v=48.0, current_set_a=0.5)
        t_on = lab.setpoints()[-1]["t_s"]
        curve, times = [], []
        for offset in offsets:
            clock.sleep_until(t_on + offset)
            times.append(clock.now() - t_on)  # when the sample was really taken, in lab-s
            curve.append(lab.photometer_signal_a(t_on + offset))
        curves.append(np.array(curve) / lab.photometer_signal_a(t_on + 1e6))
        sampled.append(times)
    # the same lab-time curve at both scales, and it is the first-order curve with τ
    np.testing.assert_allclose(curves[0], curves[1], rtol=1e-12)
    c = DEFAULT["lamps"]["led_panel"]["cold_flux_ratio"]
    np.testing.assert_allclose(curves[0], 1 + (c - 1) * np.exp(-np.array(offsets) / 15.0),
                               rtol=1e-12)
    # and each clock really reached those lab times before sampling
    for times in sampled:
        assert all(t >= o for t, o in zip(times, offsets, strict=True))


# --- supplies: CC / CV / off, setpoint log ----------------------------------------------------

def test_cc_mode_at_certified_current_gives_certified_voltage(vlab, manual_clock, soft_ramp):
    vlab.mount("std_1")
    soft_ramp(vlab, manual_clock, "supply_std", STD["certified_current_a"], 30.0)
    st = vlab.supply_state("supply_std")
    assert st.mode == "CC"
    assert st.current_a == pytest.approx(STD["certified_current_a"], rel=1e-12)
    assert st.voltage_v == pytest.approx(STD["certified_voltage_v"], rel=1e-12)


def test_cv_mode_when_the_voltage_limit_is_reached(vlab, manual_clock, soft_ramp):
    vlab.mount("std_1")
    soft_ramp(vlab, manual_clock, "supply_std", 2.9, 30.0)
    st = vlab.set_supply("supply_std", output_on=True, voltage_set_v=20.0, current_set_a=2.9)
    assert st.mode == "CV"
    assert st.voltage_v == 20.0
    assert st.current_a < 2.9
    # the current is the one the lamp's I–V curve draws at 20 V
    assert vlab.lamp("std_1").voltage_at(st.current_a) == pytest.approx(20.0, rel=1e-9)
    # I–V of a tungsten filament: V ∝ I^1.7 near the operating point, so −17 % V is ≈ −10 % I
    assert 0.85 < st.current_a / 2.9 < 0.92


def test_led_cc_at_rated_current_gives_rated_forward_voltage(vlab):
    vlab.mount("led_panel")
    panel = DEFAULT["lamps"]["led_panel"]
    st = vlab.set_supply("supply_dut", output_on=True, voltage_set_v=48.0,
                         current_set_a=panel["rated_current_a"])
    assert (st.mode, st.current_a) == ("CC", panel["rated_current_a"])
    assert st.voltage_v == pytest.approx(panel["rated_voltage_v"], rel=1e-12)
    low = vlab.set_supply("supply_dut", output_on=True, voltage_set_v=30.0, current_set_a=0.5)
    assert low.mode == "CV" and 0 < low.current_a < 0.5


def test_output_off_and_open_terminals(vlab):
    off = vlab.set_supply("supply_std", output_on=False, voltage_set_v=10.0, current_set_a=1.0)
    assert (off.mode, off.voltage_v, off.current_a) == ("off", 0.0, 0.0)
    # nothing mounted: the position's terminals are open, the supply sits at its set voltage
    st = vlab.set_supply("supply_std", output_on=True, voltage_set_v=10.0, current_set_a=1.0)
    assert (st.mode, st.voltage_v, st.current_a) == ("CV", 10.0, 0.0)
    # a DUT on the standard position's supply does not light: wrong kind for the position
    vlab.mount("led_spot")
    assert vlab.supply_state("supply_std").current_a == 0.0


def test_supply_rating_clamps_setpoints(vlab, manual_clock, soft_ramp):
    vlab.mount("led_spot")
    st = vlab.set_supply("supply_dut", output_on=True, voltage_set_v=500.0, current_set_a=0.7)
    assert st.voltage_set_v == DEFAULT["supplies"][1]["voltage_max_v"]


def test_setpoint_log_has_every_setpoint_with_its_lab_time(vlab, manual_clock):
    vlab.mount("led_spot")
    manual_clock.advance(12.5)
    vlab.set_supply("supply_dut", output_on=True, voltage_set_v=15.0, current_set_a=0.35)
    manual_clock.advance(7.5)
    vlab.set_supply("supply_dut", output_on=True, voltage_set_v=15.0, current_set_a=0.7)
    vlab.set_supply("supply_aux", output_on=False, voltage_set_v=0.0, current_set_a=0.0)
    log = vlab.setpoints()
    assert [(e["t_s"], e["channel"], e["current_set_a"]) for e in log] == [
        (12.5, "supply_dut", 0.35), (20.0, "supply_dut", 0.7), (20.0, "supply_aux", 0.0)]
    assert log[1]["mode"] == "CC" and log[1]["lamp"] == "led_spot"
    assert log[2]["mode"] == "off"


@pytest.mark.parametrize("kwargs, arg", [
    ({"voltage_set_v": -1.0, "current_set_a": 1.0}, "voltage_set_v"),
    ({"voltage_set_v": 1.0, "current_set_a": float("nan")}, "current_set_a"),
])
def test_bad_setpoints_are_typed_errors_naming_the_argument(vlab, kwargs, arg):
    with pytest.raises(LabError, match=arg):
        vlab.set_supply("supply_std", output_on=True, **kwargs)


def test_numpy_numbers_are_accepted_and_bools_refused(vlab):
    vlab.mount("led_spot")
    st = vlab.set_supply("supply_dut", output_on=True, voltage_set_v=np.float32(15.0),
                         current_set_a=np.float64(0.2))
    assert st.current_a == pytest.approx(0.2)
    with pytest.raises(LabError, match="current_set_a"):
        vlab.set_supply("supply_dut", output_on=True, voltage_set_v=15.0, current_set_a=True)
    with pytest.raises(LabError, match="integration_s"):
        vlab.photometer_current_a(0.0)
    with pytest.raises(LabError, match="integration_s"):
        vlab.photometer_current_a(float("inf"))


def test_unknown_channel_is_a_typed_error(vlab):
    with pytest.raises(LabError, match="supply_std, supply_dut, supply_aux"):
        vlab.supply_state("supply_x")


# --- cold inrush and open filament ----------------------------------------------------------

def test_cold_step_to_certified_current_blows_the_filament(vlab, manual_clock):
    vlab.mount("std_1")
    st = vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=2.9)
    assert (st.current_a, st.voltage_v, st.mode) == (0.0, 30.0, "CV")  # open: at compliance
    assert vlab.setpoints()[-1]["blew_filament"] is True
    assert vlab.lamp("std_1").open_filament
    manual_clock.advance(100)
    # stays open: later setpoints, even gentle ones, get no current; the photometer sees dark
    assert vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0,
                           current_set_a=0.1).current_a == 0.0
    assert vlab.photometer_signal_a() == 0.0
    vlab.repair_lamp("std_1")
    assert vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0,
                           current_set_a=0.1).current_a == 0.1


def test_inrush_rule_boundary_is_max_step_above_the_thermal_current(vlab, manual_clock):
    vlab.mount("std_1")
    step = STD["max_step_a"]
    ok = vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0,
                         current_set_a=step * 0.999)
    assert ok.current_a == pytest.approx(step * 0.999)
    # a second small step at once blows it: the rule compares with the filament's thermal
    # current (still ≈ 0, it had no time to heat), not with the previous setpoint
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=step * 1.5)
    assert vlab.lamp("std_1").open_filament
    vlab.repair_lamp("std_1")
    manual_clock.advance(10)
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=step * 1.001)
    assert vlab.lamp("std_1").open_filament


def test_steps_of_exactly_max_step_are_safe_whatever_the_float_rounding(vlab, manual_clock):
    """A staircase of max_step_a steps, each after the filament caught up, is what the
    scenario calls safe; 0.1 + 0.2 = 0.30000000000000004 must not blow it."""
    vlab.mount("std_1")
    step, cur = STD["max_step_a"], 0.0
    overshoot = False
    for _ in range(9):
        prev, cur = cur, cur + step
        overshoot |= cur - prev > step  # the rounding the rule must not count
        vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=cur)
        manual_clock.advance(100 * STD["filament_tau_s"])
        assert not vlab.lamp("std_1").open_filament, cur
    assert overshoot  # the staircase did contain a step a hair above max_step_a


def test_the_thermal_current_follows_with_the_filament_time_constant(vlab, manual_clock):
    vlab.mount("std_1")
    step = STD["max_step_a"]
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=0.9 * step)
    # after one filament τ the thermal current is (1 − e⁻¹)·0.9·step ≈ 0.569·step; a step to
    # 1.5·step is then 0.931·step above it — safe; to 1.6·step 1.031·step — blows
    manual_clock.advance(STD["filament_tau_s"])
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=1.5 * step)
    assert not vlab.lamp("std_1").open_filament
    vlab.repair_lamp("std_1")
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=0.9 * step)
    manual_clock.advance(STD["filament_tau_s"])
    vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0, current_set_a=1.6 * step)
    assert vlab.lamp("std_1").open_filament


def test_a_soft_ramp_never_blows_and_burn_hours_accumulate(vlab, manual_clock, soft_ramp):
    vlab.mount("std_1")
    soft_ramp(vlab, manual_clock, "supply_std", 2.9, 30.0, steps=30, dwell_s=1.0)
    assert not vlab.lamp("std_1").open_filament
    assert vlab.supply_state("supply_std").current_a == pytest.approx(2.9)
    h0 = vlab.lamp("std_1").burn_hours(manual_clock.now())
    manual_clock.advance(1800)
    assert vlab.lamp("std_1").burn_hours(manual_clock.now()) == pytest.approx(h0 + 0.5)
    # ageing: flux at the rated point falls by ageing_per_hour per burn hour
    t = manual_clock.now()
    hours = vlab.lamp("std_1").burn_hours(t) - STD["certified_burn_hours"]
    assert vlab.lamp("std_1").rated_flux_lm(t) == pytest.approx(
        STD["certified_flux_lm"] * (1 - STD["ageing_per_hour"] * hours), rel=1e-12)


def test_burnout_fault_opens_the_lamp_on_that_supply(vlab, manual_clock, soft_ramp):
    vlab.mount("std_1")
    soft_ramp(vlab, manual_clock, "supply_std", 2.9, 30.0)
    vlab.add_fault(Fault("supply_std", "burnout"))
    st = vlab.supply_state("supply_std")
    assert (st.current_a, st.voltage_v) == (0.0, 30.0)
    assert vlab.take_fault("supply_std") is None  # acted at once, not queued
    with pytest.raises(FaultError, match="feeds no lamp"):
        vlab.add_fault(Fault("photometer", "burnout"))


# --- mounting --------------------------------------------------------------------------------

def test_mounting_moves_the_supply_output_to_the_new_lamp(vlab, manual_clock, soft_ramp):
    vlab.mount("led_spot")
    soft_ramp(vlab, manual_clock, "supply_dut", 0.7, 15.0)
    assert vlab.lit_lamps() == ["led_spot"]
    vlab.mount("led_panel")  # same position, live supply: the panel lights at 0.7 A setpoint
    assert vlab.lit_lamps() == ["led_panel"]
    assert vlab.mounted() == "led_panel"
    vlab.mount(None)
    assert vlab.lit_lamps() == []
    assert vlab.supply_state("supply_dut").current_a == 0.0
    assert [m["object"] for m in vlab.mount_log()] == ["led_spot", "led_panel", None]


def test_mount_errors_are_typed(vlab):
    with pytest.raises(LabError, match="no lamp named 'nope'"):
        vlab.mount("nope")
    with pytest.raises(LabError, match="cannot be mounted"):
        vlab.mount("aux")


# --- faults ------------------------------------------------------------------------------------

def test_one_shot_fault_is_taken_once(vlab):
    vlab.add_fault(Fault("photometer", "garbage"))
    assert vlab.take_fault("supply_std") is None
    f = vlab.take_fault("photometer")
    assert (f.instrument, f.kind) == ("photometer", "garbage")
    assert vlab.take_fault("photometer") is None


def test_counted_and_permanent_faults(vlab):
    vlab.add_fault({"instrument": "supply_dut", "kind": "timeout", "count": 2})
    vlab.add_fault(Fault("photometer", "permanent", count=None))
    assert [vlab.take_fault("supply_dut").kind for _ in range(2)] == ["timeout", "timeout"]
    assert vlab.take_fault("supply_dut") is None
    assert all(vlab.take_fault("photometer").kind == "permanent" for _ in range(50))
    assert vlab.clear_faults("photometer") == 1
    assert vlab.take_fault("photometer") is None


def test_faults_are_taken_in_injection_order_and_clear_all(vlab):
    vlab.add_fault(Fault("photometer", "delay", {"seconds": 0.2}))
    vlab.add_fault(Fault("photometer", "error", {"code": -113, "message": "Undefined header"}))
    assert vlab.take_fault("photometer").params == {"seconds": 0.2}
    vlab.add_fault(Fault("supply_std", "disconnect", {"seconds": 1.0}))
    assert vlab.clear_faults() == 2
    assert vlab.faults() == []


@pytest.mark.parametrize("fault, message", [
    (Fault("nope", "garbage"), "not in the scenario"),
    (Fault("photometer", "explode"), "kind 'explode' unknown"),
    (Fault("photometer", "garbage", count=0), "positive integer"),
    (Fault("photometer", "delay"), "params.seconds"),
    (Fault("photometer", "disconnect", {"seconds": -1}), "params.seconds"),
])
def test_bad_faults_are_typed_errors(vlab, fault, message):
    with pytest.raises(FaultError, match=message):
        vlab.add_fault(fault)


def test_fault_dicts_are_checked_strictly(vlab):
    with pytest.raises(FaultError, match="unknown fault field"):
        vlab.add_fault({"instrument": "photometer", "kind": "garbage", "colour": "red"})
    with pytest.raises(FaultError, match="'kind' must be a string"):
        vlab.add_fault({"instrument": "photometer"})


# --- spectrometer, ambient, camera views --------------------------------------------------------

def test_spectral_flux_in_sphere_is_what_is_lit_times_throughput(vlab, manual_clock, soft_ramp):
    wl = np.arange(380.0, 781.0, 5.0)
    assert not vlab.spectral_flux_in_sphere(wl).any()
    vlab.mount("led_spot")
    soft_ramp(vlab, manual_clock, "supply_dut", 0.7, 15.0)
    got = vlab.spectral_flux_in_sphere(wl)
    lamp = vlab.lamp("led_spot")
    t = manual_clock.now()
    # the twin's signal per watt of the spot with itself mounted, in watts of an isotropic
    # lamp at the centre of the empty sphere at λ_ref
    per_w = vlab.signal_per_watt("led_spot", "led_spot") / vlab.sphere.isotropic_ref
    expected = np.interp(wl, vlab.wavelength_nm, lamp.spectral_flux_w_per_nm(t) * per_w)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # which is the spectrum times the sphere's throughput, within the spot's ks and αv
    ratio = got / np.interp(wl, vlab.wavelength_nm, lamp.spectral_flux_w_per_nm(t)
                            * vlab.sphere.t_rel)
    ok = np.interp(wl, vlab.wavelength_nm, lamp.spectral_flux_w_per_nm(t)) > 0
    assert np.all(np.abs(ratio[ok] - 1) < 0.03)
    assert wl[np.argmax(got)] == pytest.approx(450, abs=15)  # LED-B4's blue pump


def test_ambient_drifts_within_its_amplitude(vlab):
    a = DEFAULT["ambient"]
    temps, hums = zip(*(vlab.ambient(t) for t in np.linspace(0, 20000, 500)), strict=True)
    assert max(abs(np.array(temps) - 25.0)) <= a["temperature_amplitude_c"] + 1e-12
    assert np.ptp(temps) > a["temperature_amplitude_c"]  # it does drift
    assert max(abs(np.array(hums) - 40.0)) <= a["humidity_amplitude_pct"] + 1e-12


def test_wall_radiance_is_direct_plus_interreflected_light(vlab, manual_clock, soft_ramp):
    vlab.mount("led_spot")
    soft_ramp(vlab, manual_clock, "supply_dut", 0.7, 15.0)
    manual_clock.advance(5000)
    t = manual_clock.now()
    flux = vlab.lamp("led_spot").flux_lm(t)
    rs = DEFAULT["sphere"]["radius_m"]
    m = vlab.sphere.multiplier_ref * vlab.object_factor("led_spot")
    e_ind = flux * m / (4 * math.pi * rs**2)
    # straight up, the down-facing spot sends (almost) no direct light: wall sees E_ind only
    up = float(vlab.wall_radiance(45.0, 30.0))
    rho = float(vlab.sphere.reflectance_map(np.array(45.0), np.array(30.0)))
    assert up == pytest.approx(rho / math.pi * (e_ind + flux * vlab.lamp("led_spot")
                               .intensity_per_lm[45, 30] / rs**2), rel=1e-9)
    down = float(vlab.wall_radiance(180.0, 0.0))
    assert down > 1.3 * up  # the spot's direct light at the bottom
    # the direct share is a few percent on average: ∫ direct = Φ/Rs², ∫ indirect = 4π E_ind
    assert 1 / m == pytest.approx((flux / rs**2) / (4 * math.pi * e_ind), rel=1e-12)


def test_supply_state_is_a_lab_api_supply_state(vlab):
    assert isinstance(vlab.supply_state("supply_aux"), SupplyState)


@pytest.mark.parametrize("dwell_s", [0.5, 1.0, 3.0])
def test_safe_ramp_step_is_the_inrush_boundary_of_a_long_staircase(vlab, manual_clock, dwell_s):
    lamp = vlab.lamp("std_1")
    safe = lamp.safe_ramp_step_a(dwell_s)
    # closed form from the scenario: max_step·(1 − e^(−Δt/τ))
    assert safe == pytest.approx(STD["max_step_a"] * (1 - math.exp(-dwell_s
                                                                   / STD["filament_tau_s"])))
    for factor, blows in ((0.98, False), (1.05, True)):
        vlab.repair_lamp("std_1")
        vlab.mount("std_1")
        current, blew = 0.0, False
        while current + factor * safe <= 2.9 and not blew:
            current += factor * safe
            vlab.set_supply("supply_std", output_on=True, voltage_set_v=30.0,
                            current_set_a=current)
            blew = lamp.open_filament
            manual_clock.advance(dwell_s)
        assert blew is blows, factor
        vlab.set_supply("supply_std", output_on=False, voltage_set_v=0.0, current_set_a=0.0)
        manual_clock.advance(100)


def test_concurrent_instruments_share_one_consistent_state(vlab, manual_clock):
    # instrument simulators call the lab from their own server threads
    import threading

    errors: list[BaseException] = []
    readings: list[float] = []

    def supply_ramp():
        try:
            for k in range(1, 201):
                vlab.set_supply("supply_aux", output_on=True, voltage_set_v=15.0,
                                current_set_a=min(1.6, 0.01 * k))
                manual_clock.advance(0.5)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def photometer():
        try:
            for _ in range(400):
                readings.append(vlab.photometer_current_a(0.1))
                vlab.take_fault("photometer")
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    def operator():
        try:
            for k in range(100):
                vlab.mount(("led_spot", "std_1", None)[k % 3])
                vlab.spectral_flux_in_sphere(np.arange(380.0, 781.0, 10.0))
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=f) for f in (supply_ramp, photometer, operator)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    log = [e for e in vlab.setpoints() if e["channel"] == "supply_aux"]
    assert len(log) == 200
    assert all(a["t_s"] <= b["t_s"] for a, b in itertools.pairwise(log))
    assert not vlab.lamp("aux").open_filament
    assert vlab.supply_state("supply_aux").current_a == pytest.approx(1.6)
    assert len(readings) == 400 and all(np.isfinite(readings))


def test_led_flux_and_forward_voltage_follow_current(vlab):
    led = vlab.lamp("led_panel")
    p = DEFAULT["lamps"]["led_panel"]
    assert led.steady_flux_lm(0.25, 0.0) == pytest.approx(
        p["rated_flux_lm"] * 0.5 ** p["droop_exponent"], rel=1e-12)
    currents = np.linspace(1e-6, 1.0, 200)
    volts = np.array([led.voltage_at(i) for i in currents])
    assert np.all(np.diff(volts) > 0)  # monotonic: CV mode has one answer
    # diode + series R: dV/dI at high current tends to the series resistance
    slope = (led.voltage_at(1.0) - led.voltage_at(0.99)) / 0.01
    assert p["series_resistance_ohm"] < slope < p["series_resistance_ohm"] + 3.0
    for v in (20.0, 33.0, 36.0, 40.0):
        assert led.voltage_at(led.current_at_voltage(v)) == pytest.approx(v, rel=1e-9)


def test_shadowed_wall_sees_only_interreflected_light(vlab, manual_clock, soft_ramp):
    vlab.mount("led_omni")  # near-isotropic: direct light reaches the equator everywhere
    soft_ramp(vlab, manual_clock, "supply_dut", 0.3, 30.0)
    t = manual_clock.now()
    lamp = vlab.lamp("led_omni")
    rs = DEFAULT["sphere"]["radius_m"]
    e_ind = lamp.flux_lm(t) * vlab.sphere.multiplier_ref * vlab.object_factor("led_omni") / (
        4 * math.pi * rs**2)
    th = np.array([90.0, 90.0, 90.0, 90.0])
    ph = np.array([180.0, 185.0, 0.0, 60.0])  # detector port, beside it, aux port, open wall
    radiance = vlab.wall_radiance(th, ph)
    rho = vlab.sphere.reflectance_map(th, ph)
    np.testing.assert_allclose(radiance[:3], rho[:3] / math.pi * e_ind, rtol=1e-12)
    direct = lamp.flux_lm(t) * lamp.intensity_per_lm[90, 60] / rs**2
    assert radiance[3] == pytest.approx(rho[3] / math.pi * (e_ind + direct), rel=1e-9)
    assert direct > 0.01 * e_ind
    # the shadows are the scenario's
    names = [s["name"] for s in DEFAULT["sphere"]["shadows"]]
    assert [s.name for s in vlab.sphere.shadows] == names


def test_led_spectrum_red_shifts_while_warming(vlab, manual_clock):
    vlab.mount("led_spot")
    vlab.set_supply("supply_dut", output_on=True, voltage_set_v=15.0, current_set_a=0.7)
    lamp = vlab.lamp("led_spot")
    p = DEFAULT["lamps"]["led_spot"]
    wl = vlab.wavelength_nm

    def centroid(s):
        return float(np.sum(wl * s) / np.sum(s))

    warm = lamp.relative_spectrum(0.7)
    t_on = manual_clock.now()
    cold = lamp.spectral_flux_w_per_nm(t_on) / lamp.flux_lm(t_on)
    assert centroid(warm) - centroid(cold) == pytest.approx(p["warmup_shift_nm"], abs=0.05)
    manual_clock.advance(p["warmup_tau_s"])  # one τ: (1 − e⁻¹) of the shift is done
    t = manual_clock.now()
    half = lamp.spectral_flux_w_per_nm(t) / lamp.flux_lm(t)
    assert centroid(warm) - centroid(half) == pytest.approx(
        p["warmup_shift_nm"] * math.exp(-1), abs=0.05)
    # each state still carries its flux by (2.1)
    from spherelab.photometry.spectral import luminous_flux
    assert luminous_flux(wl, lamp.spectral_flux_w_per_nm(t)) == pytest.approx(
        lamp.flux_lm(t), rel=1e-12)
    manual_clock.advance(40 * p["warmup_tau_s"])
    t = manual_clock.now()
    np.testing.assert_allclose(lamp.spectral_flux_w_per_nm(t) / lamp.flux_lm(t), warm,
                               rtol=1e-12, atol=1e-18)
