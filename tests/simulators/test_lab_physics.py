"""The virtual lab against the model's definitions — not against its own output.

Independent truths used here: the scenario file's own numbers (certified / rated fluxes and
voltages), the photometry functions applied directly to the lab's distributions and spectra,
and closed forms (sphere multiplier ratios, first-order warm-up).
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from scipy.optimize import brentq

from spherelab.photometry.cie import v_lambda
from spherelab.photometry.spectral import f1_prime, luminous_flux
from spherelab.photometry.sphere import flux_from_intensity
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.radiosity import PointSource
from spherelab.simulators.scenario import SCENARIO_DIR
from spherelab.simulators.truth import spatial_ks, truth

DEFAULT = tomllib.loads((SCENARIO_DIR / "default.toml").read_text(encoding="utf-8"))
SMALL = tomllib.loads((SCENARIO_DIR / "small.toml").read_text(encoding="utf-8"))


def scenario_rated_flux(data: dict, name: str) -> float:
    t = data["lamps"][name]
    if "certified_flux_lm" in t:
        return t["certified_flux_lm"]
    if "rated_flux_lm" in t:
        return t["rated_flux_lm"]
    return t["illuminance_lx"] * t["aperture_area_m2"]  # (3.10)


def light(lab: VirtualLab, clock, ramp, name: str, *, settle_s: float | None = None) -> str:
    """Mount (if mountable), ramp the lamp's supply to its rated current, let it settle."""
    lamp = lab.lamp(name)
    if lamp.mountable:
        lab.mount(name)
    channel = next(c for c in lab.supply_channels
                   if lab.lamp_fed_by(c) is lamp)
    ramp(lab, clock, channel, lamp.rated_current_a, lamp.voltage_at(lamp.rated_current_a) * 1.2)
    clock.advance(settle_s if settle_s is not None else 30 * lamp.warmup_tau_s)
    return channel


def dark(lab: VirtualLab, channel: str) -> None:
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


# --- (2.1) = (2.3) -------------------------------------------------------------------------

@pytest.mark.parametrize("scenario", ["default", "small"])
def test_flux_from_spectrum_equals_flux_from_distribution_for_every_lamp(
        scenario, manual_clock, soft_ramp):
    lab = VirtualLab.from_scenario(scenario, clock=manual_clock)
    data = DEFAULT if scenario == "default" else SMALL
    g = lab.sphere.grid
    for name, lamp in lab.lamps.items():
        t = manual_clock.now()
        spectrum = lamp.rated_spectral_flux_w_per_nm(t)
        intensity = lamp.rated_flux_lm(t) * lamp.intensity_per_lm
        from_spectrum = luminous_flux(lab.wavelength_nm, spectrum)  # (2.1)
        from_intensity = flux_from_intensity(g.theta_deg, g.phi_deg, intensity)  # (2.3)
        # the lab integrates (2.3) with its own quadrature: rounding apart (the stage's narrow
        # beam lamp stresses it most), the same flux
        assert from_spectrum == pytest.approx(from_intensity, rel=1e-11), name
        assert from_spectrum == pytest.approx(scenario_rated_flux(data, name), rel=1e-12), name


def test_lit_lamp_spectrum_and_distribution_agree_during_warm_up(vlab, manual_clock,
                                                                  soft_ramp):
    # halfway through the LED's warm-up, both descriptions still carry the same flux
    light(vlab, manual_clock, soft_ramp, "led_spot", settle_s=60.0)
    lamp = vlab.lamp("led_spot")
    t = manual_clock.now()
    g = vlab.sphere.grid
    phi_spec = luminous_flux(vlab.wavelength_nm, lamp.spectral_flux_w_per_nm(t))
    phi_dist = flux_from_intensity(g.theta_deg, g.phi_deg, lamp.intensity_cd(t))
    assert phi_spec == pytest.approx(phi_dist, rel=1e-12)
    assert phi_spec > DEFAULT["lamps"]["led_spot"]["rated_flux_lm"] * 1.001  # still warming


def test_standard_lamp_flux_follows_the_power_law_of_current(vlab):
    lamp = vlab.lamp("std_1")
    cert = DEFAULT["lamps"]["std_1"]
    for frac in (0.9, 0.99, 1.01):
        ratio = lamp.steady_flux_lm(frac * cert["certified_current_a"],
                                    cert["certified_burn_hours"]) / cert["certified_flux_lm"]
        assert ratio == pytest.approx(frac ** cert["flux_exponent"], rel=1e-12)
    # 1 % of current moves the flux about 6 % (docs/instruments.md)
    assert 0.055 < lamp.steady_flux_lm(1.01 * 2.9, 12.0) / 1020.0 - 1 < 0.06


def test_tungsten_spectrum_is_planckian_at_a_temperature_rising_with_current(vlab):
    lamp = vlab.lamp("std_1")
    wl = vlab.wavelength_nm
    s = lamp.relative_spectrum(2.9)
    # ratio red/blue of a Planck radiator at the certified 2856 K (independent closed form)
    c2 = 1.4388e-2  # ITS-90 / CIE value (illuminant A is defined with it)
    def planck_ratio(t_k):
        return ((450e-9 / 650e-9) ** 5 * math.expm1(c2 / (450e-9 * t_k))
                / math.expm1(c2 / (650e-9 * t_k)))
    i450, i650 = int(np.argmin(abs(wl - 450))), int(np.argmin(abs(wl - 650)))
    assert s[i650] / s[i450] == pytest.approx(planck_ratio(2856.0), rel=1e-9)
    assert lamp.temperature_k(2.7) < lamp.temperature_k(2.9) < lamp.temperature_k(3.0)
    assert luminous_flux(wl, s) == pytest.approx(1.0, rel=1e-12)


# --- sphere ---------------------------------------------------------------------------------

def test_uniform_wall_gives_a_flat_srdf(scenario_variant):
    def uniform(d):
        d["sphere"].pop("wall")
        d["sphere"].pop("baffles")
        d["sphere"]["detector"]["fov_half_angle_deg"] = 90.0
        d["sphere"]["mesh_cells"] = 400
    lab = VirtualLab.from_scenario(scenario_variant(uniform))
    s = lab.sphere
    # on a sphere every cell sees every other with the same form factor: K ≡ 1
    assert np.abs(s.srdf - 1.0).max() <= 1e-9
    # per lumen every lamp then gets the same inter-reflected signal, and ks differs from 1
    # only by the direct light the unbaffled head sees of each
    ref = np.array([555.0])
    std = lab._responses["std_1"]
    ind_std = s.signal_per_flux(std, 0.0, wavelength_nm=ref)[0] - std.direct_per_flux
    for dut in lab.lamps_of_kind("dut"):
        r = lab._responses[dut]
        ind = s.signal_per_flux(r, 0.0, wavelength_nm=ref)[0] - r.direct_per_flux
        assert ind == pytest.approx(ind_std, rel=1e-9)
        assert spatial_ks(lab, dut, "std_1") == pytest.approx(
            (ind_std + std.direct_per_flux) / (ind + r.direct_per_flux), rel=1e-12)
    # while the shipped sphere's wall makes ks differ from 1 for the spot lamp
    shipped = VirtualLab.from_scenario("default")
    assert abs(spatial_ks(shipped, "led_spot", "std_1") - 1) > 1e-3


def test_srdf_range_and_features_are_where_the_scenario_puts_them(vlab):
    s = vlab.sphere
    k = s.srdf
    # the reference's sphere (Fig. 3.2): about ±3 %, the beam's first hit 0.15 % above average
    assert 0.96 < k.min() < 0.975 and 1.015 < k.max() < 1.03
    assert s.srdf_at(90.0, -45.0) == pytest.approx(1.0015, abs=3e-4)
    # the mean over directions is 1 by normalisation (sinθ-weighted on the record grid: to the
    # resampling of the twin's cells)
    assert flux_from_intensity(s.grid.theta_deg, s.grid.phi_deg, k) / (4 * math.pi) == (
        pytest.approx(1.0, abs=5e-4))
    clean = s.srdf_at(60.0, 45.0)
    assert s.srdf_at(90.0, 180.0) < clean - 0.02  # detector baffle: the head cannot see it
    assert s.srdf_at(90.0, 0.0) < clean - 0.02  # auxiliary baffle, hidden by the detector's
    assert s.srdf_at(0.0, 0.0) < clean - 0.02  # lamp holder
    assert s.srdf_at(170.0, 180.0) < s.srdf_at(170.0, 90.0)  # base-down socket
    assert s.srdf_at(120.0, 90.0) < s.srdf_at(120.0, 100.0)  # seam at φ = 90°
    assert s.srdf_at(120.0, 270.0) < s.srdf_at(120.0, 280.0)  # seam at φ = −90°
    assert s.srdf_at(150.0, 45.0) < s.srdf_at(30.0, 45.0)  # dust on the lower half
    assert s.srdf_at(45.0, 110.0) > clean + 0.01  # the recoated patch
    # φ = 0° and φ = 360° are one direction
    np.testing.assert_array_equal(k[:, 0], k[:, -1])


def test_throughput_interpolation_matches_a_direct_solve(vlab):
    s = vlab.sphere
    wl = vlab.wavelength_nm
    rho = DEFAULT["sphere"]["reflectance"]
    rho_l = rho["peak"] - rho["blue_drop"] * np.exp(-(wl - 360.0) / rho["blue_scale_nm"])
    np.testing.assert_allclose(s.reflectance, rho_l, rtol=1e-15)
    # the node interpolation against the radiosity system solved at that wavelength's
    # reflectance (x = ρc: the coating is the twin's spectral variable), with and without an
    # object (x = s·ρc, exitance B/s)
    iso = s.isotropic
    term = s.twin.source_term(PointSource(lambda th, ph: np.ones_like(th)))
    for lam in (360.0, 397.0, 452.0, 555.0, 830.0):
        x = float(np.interp(lam, wl, rho_l))
        for a in (0.0, 6e-4):
            got = s.signal_per_flux(iso, a, wavelength_nm=np.array([lam]))[0]
            direct = s.twin.signal(term, (1 - a) * x) / (1 - a) / term.flux
            assert got == pytest.approx(direct, rel=1e-8), (lam, a)
    # the multiplier magnifies the UV drop of BaSO4
    assert s.t_rel[0] < 0.5 < s.t_rel[-1]
    assert s.t_rel[np.searchsorted(wl, 555.0)] == pytest.approx(1.0, abs=1e-12)
    # and has the shape of an ideal sphere's multiplier ρ/(1 − ρ(1 − f)) once f stands for
    # every loss of the wall (ports, the darker features, the head's field of view): fitted
    # at 360 nm, it holds across the spectrum
    def ideal(f):
        m = rho_l / (1 - rho_l * (1 - f))
        return m / np.interp(555.0, wl, m)
    f_eff = brentq(lambda f: ideal(f)[0] - s.t_rel[0], 0.0, 0.2)
    assert s.port_fraction < f_eff < 0.05
    np.testing.assert_allclose(s.t_rel, ideal(f_eff), rtol=5e-3)


def test_photometer_s_rel_has_the_scenario_f1_prime(vlab):
    assert f1_prime(vlab.wavelength_nm, vlab.photometer.s_rel) == pytest.approx(
        DEFAULT["photometer"]["f1_prime_target"], abs=1e-9)
    # shaped like V(λ): peak within a few nm of 555 nm
    assert abs(vlab.wavelength_nm[np.argmax(vlab.photometer.s_rel)] - 555) < 8
    v = v_lambda(vlab.wavelength_nm)
    assert np.corrcoef(v, vlab.photometer.s_rel)[0, 1] > 0.99


# --- substitution: the corrections recover the truth --------------------------------------

def measure(lab: VirtualLab, n: int, integration_s: float) -> float:
    return float(np.mean([lab.photometer_current_a(integration_s) for _ in range(n)]))


@pytest.mark.parametrize("dut", ["led_omni", "led_panel", "led_spot", "led_filament"])
def test_substitution_with_true_corrections_recovers_true_flux_ratio(
        dut, vlab, manual_clock, soft_ramp):
    # dark
    i_dark = measure(vlab, 20, 1.0)
    # standard lamp lit, warmed up
    ch_std = light(vlab, manual_clock, soft_ramp, "std_1")
    i_std = measure(vlab, 20, 1.0) - i_dark
    s_std_nf = vlab.photometer_signal_a()  # noise-free signal, same instant
    flux_std = vlab.lamp("std_1").flux_lm(manual_clock.now())  # ageing since certification
    soft_ramp(vlab, manual_clock, ch_std, 0.0, 30.0)
    dark(vlab, ch_std)
    # DUT lit, stabilised
    light(vlab, manual_clock, soft_ramp, dut)
    i_dut = measure(vlab, 20, 1.0) - i_dark
    s_dut_nf = vlab.photometer_signal_a()
    c = truth(vlab)["duts"][dut]["vs"]["std_1"]
    true_flux = DEFAULT["lamps"][dut]["rated_flux_lm"]
    # noise-free signals: the truth's cv is the twin's own ratio of signals (3.3)–(3.4)
    assert c["cv"] * s_dut_nf / s_std_nf * flux_std == pytest.approx(true_flux, rel=1e-9)
    # the method's factorisation cv = ks·αv·F holds in this sphere to a few 1e-4: the
    # auxiliary lamp's light reaches the head after more bounces than a centre lamp's, so it
    # sees the object's absorption a little more strongly
    assert c["cv"] == pytest.approx(c["ks"] * c["alpha_v"] * c["F"], rel=3e-4)
    assert abs(truth(vlab)["duts"][dut]["cross_term"]["std_1"]) < 3e-4
    # simulated readings: within the configured noise (1e-4 at 1 s, 20 readings each)
    sigma_rel = math.sqrt(2) * DEFAULT["photometer"]["noise_rel_1s"] / math.sqrt(20)
    est = c["cv"] * i_dut / i_std * flux_std
    assert est == pytest.approx(true_flux, rel=5 * sigma_rel)
    # and without the corrections the answer is measurably wrong
    assert abs(i_dut / i_std * flux_std / true_flux - 1) > 20 * sigma_rel


def test_alpha_v_from_auxiliary_readings_follows_the_objects_absorption(
        vlab, manual_clock, soft_ramp):
    light(vlab, manual_clock, soft_ramp, "aux")
    vlab.mount("std_1")  # unlit
    i_aux_std = measure(vlab, 20, 1.0) - DEFAULT["photometer"]["dark_current_a"]
    results = {}
    for dut in vlab.lamps_of_kind("dut"):
        vlab.mount(dut)
        manual_clock.advance(60)
        i_aux_dut = measure(vlab, 20, 1.0) - DEFAULT["photometer"]["dark_current_a"]
        results[dut] = i_aux_std / i_aux_dut  # (3.9)
    sph = DEFAULT["sphere"]
    rho = sph["reflectance"]
    rho555 = rho["peak"] - rho["blue_drop"] * math.exp(-(555 - 360) / rho["blue_scale_nm"])
    f = vlab.sphere.port_fraction

    def m(a):  # an ideal sphere's multiplier with an object absorbing a of every bounce
        return 1.0 / (1.0 - (1.0 - a) * rho555 * (1.0 - f))
    sigma_rel = math.sqrt(2) * DEFAULT["photometer"]["noise_rel_1s"] / math.sqrt(20)
    a_std = DEFAULT["lamps"]["std_1"]["absorption"]
    for dut, alpha in results.items():
        t = truth(vlab)["duts"][dut]["vs"]["std_1"]["alpha_v"]
        assert alpha == pytest.approx(t, rel=5 * sigma_rel), dut
        # the closed form of an ideal sphere gets the size right, not the twin's details
        expected = m(a_std) / m(DEFAULT["lamps"][dut]["absorption"])
        assert alpha - 1 == pytest.approx(expected - 1, rel=0.35), dut
        assert alpha > 1.0  # every DUT absorbs more than the standard lamp here


def test_absolute_method_with_true_corrections_recovers_dut_flux(manual_clock, soft_ramp):
    lab = VirtualLab.from_scenario("small", clock=manual_clock, seed=3)
    ch_ref = light(lab, manual_clock, soft_ramp, "reference")  # empty sphere
    s_ref = lab.photometer_signal_a()
    # the reference photometer in the aperture plane: it blocks the beam and reads Ev there
    assert lab.reference_head_signal_a() == 0.0  # capped, away from the aperture
    lab.place_reference_head(True)
    assert lab.photometer_signal_a() == 0.0
    head_lx = lab.reference_head_signal_a() / SMALL["reference_photometer"][
        "responsivity_a_per_lx"]
    lab.place_reference_head(False)
    assert lab.photometer_signal_a() == s_ref
    soft_ramp(lab, manual_clock, ch_ref, 0.0, 20.0)
    dark(lab, ch_ref)
    for dut in lab.lamps_of_kind("dut"):
        ch = light(lab, manual_clock, soft_ramp, dut)
        s_dut = lab.photometer_signal_a()
        a = truth(lab)["duts"][dut]["absolute"]["reference"]
        # Φ_ref = Ev·A from the standard photometer's reading (3.10): the centre's Ev (mean/ka)
        # as the head reads the source's spectrum (F_ref); cv per (3.11)
        ext = SMALL["lamps"]["reference"]
        assert a["illuminance_reading_lx"] == pytest.approx(head_lx, rel=1e-9)
        assert a["flux_ref_lm"] == pytest.approx(
            ext["illuminance_lx"] / ext["ka"] * a["F_ref"] * ext["aperture_area_m2"], rel=1e-12)
        assert abs(a["F_ref"] - 1) > 1e-3  # the head's mismatch matters at this level
        est = a["cv"] * s_dut / s_ref * a["flux_ref_lm"]
        assert est == pytest.approx(SMALL["lamps"][dut]["rated_flux_lm"], rel=1e-9)
        soft_ramp(lab, manual_clock, ch, 0.0, 10.0)
        dark(lab, ch)


def test_alpha_v_absolute_is_empty_over_dut(manual_clock, soft_ramp):
    lab = VirtualLab.from_scenario("small", clock=manual_clock)
    light(lab, manual_clock, soft_ramp, "aux")
    empty = lab.photometer_signal_a()
    lab.mount("led_narrow")
    with_dut = lab.photometer_signal_a()
    assert truth(lab)["duts"]["led_narrow"]["absolute"]["reference"]["alpha_v"] == (
        pytest.approx(empty / with_dut, rel=1e-12))  # (3.13)


# --- photometer noise, dark ----------------------------------------------------------------

def test_noise_shrinks_with_integration_time(vlab, manual_clock, soft_ramp):
    light(vlab, manual_clock, soft_ramp, "std_1")
    short = np.std([vlab.photometer_current_a(0.01) for _ in range(400)])
    long_ = np.std([vlab.photometer_current_a(1.0) for _ in range(400)])
    assert 7.0 < short / long_ < 14.0  # √(1/0.01) = 10
    signal = vlab.photometer_signal_a()
    expected = math.hypot(1e-4 * signal, 1e-13)  # at 1 s, from the scenario
    assert long_ == pytest.approx(expected, rel=0.2)


def test_dark_sphere_reads_the_dark_current(vlab):
    readings = [vlab.photometer_current_a(1.0) for _ in range(200)]
    assert np.mean(readings) == pytest.approx(DEFAULT["photometer"]["dark_current_a"], abs=5e-14)
    assert vlab.photometer_signal_a() == 0.0


def test_same_seed_same_readings(manual_clock):
    a = VirtualLab.from_scenario("default", clock=manual_clock, seed=11)
    b = VirtualLab.from_scenario("default", clock=manual_clock, seed=11)
    assert [a.photometer_current_a() for _ in range(5)] == [
        b.photometer_current_a() for _ in range(5)]
