"""The uncertainty budget covers the truth when the calibrations are wrong as a lab's are.

Two levels, every calibration record redrawn per seeded run within the uncertainty it states
(``coverage_kit.redrawn``: the SRDF per cell, s_rel and T_rel and the certified spectrum with
smooth, wavelength-correlated errors, the certified flux, the standard lamp's distribution,
the spectroradiometer's certificate and — for the whole runs — the camera's intrinsics and
flat field); the redrawn errors use a different smooth-error model from the budget's basis
functions, so the test is not the budget checking itself.

* Whole runs (``test_protocol_runs_cover_truth``): the shipped ``dut`` protocol with its defaults
  (stabilisation rule, warm-ups, readings) through the real sequencer, drivers and
  transports against the virtual lab, its lamps warming and drifting as they do: the DUT's
  spectrum measured by the ``spectrum`` step through the simulated spectroradiometer
  (calibrated against the standard lamp's redrawn certificate spectrum), ks from the fisheye
  step with a small camera (128 px) whose ``camera_intrinsics`` record is off by a draw of
  the uncertainties it states, u(ks) from the pipeline's own Monte Carlo. The suite runs one
  seed per DUT; ``SPHERELAB_COVERAGE_RUNS=50`` runs the 50 (the 45–49 check).
* The math path (``test_budget_covers_truth_with_every_calibration_redrawn``): 50 seeds of
  the functions the result step calls (``compute.factors``, ``compute.substitution_budget``)
  on the virtual lab's photometer readings, with the DUT's spectrum given as a
  spectroradiometer record and ks from a goniometric distribution record (redrawn per cell).

The standard lamp ages while the runs burn it (~2e-4/h); the tests compare with what the aged
lamp truly gives, because a lab re-certifies on the burn-hour limit that the daemon enforces.
"""

from __future__ import annotations

import os

import numpy as np
from coverage_kit import (
    U_SPECTRO,
    U_WAVELENGTH_NM,
    CoverageLab,
    redrawn,
    smooth,
    summary,
    table,
)

from spherelab.photometry import substitution_flux
from spherelab.protocols import compute
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.truth import calibration_records

DUT = "led_omni"
DUTS = ("led_omni", "led_panel", "led_spot", "led_filament")


def _protocol_runs(tmp_path, seeds) -> list:
    lab = CoverageLab(tmp_path, camera_px=256)
    try:
        return [lab.run(seed, DUTS[seed % len(DUTS)]) for seed in seeds]
    finally:
        lab.close()


def _common_checks(outcomes) -> dict:
    s = summary(outcomes)
    print("\n" + table(s))
    for o in outcomes:
        assert o.ks_source == "fisheye", o
    # U's two evaluations agree (GUM S1 beside the first-order budget)
    assert s["mc_disagrees"] == 0
    # u(ks) from the fisheye pipeline's Monte Carlo covers the fisheye ks's own error
    assert s["ks_z_rms"] < 1.5, s
    return s


def test_protocol_runs_cover_truth(tmp_path):
    """Whole runs, every calibration redrawn: U(k = 2) covers the truth. The suite runs one
    seed per DUT (at 95 % coverage, one of four may miss); ``SPHERELAB_COVERAGE_RUNS=50``
    runs the 50 (~10 min of one worker) and then asks at least 45 of them covered and
    that U is not inflated."""
    n = int(os.environ.get("SPHERELAB_COVERAGE_RUNS", len(DUTS)))
    outcomes = _protocol_runs(tmp_path, range(n))
    s = _common_checks(outcomes)
    # no run is far outside: an under-stated component shows as an error of several u_c
    assert max(abs(o.error_rel) / (o.U_k2_lm / 2 / o.true_lm) for o in outcomes) < 3.0
    if n < 20:
        assert s["covered"] >= n - 1, s
    else:
        assert s["covered"] >= 0.9 * n, s
        # U is not inflated (all 50 covered may be chance; this is not): u_c is of the size
        # of the errors it claims to cover
        assert 0.6 < 1 / s["z_rms"] < 1.6, s


def _ramp(lab, channel, target_a, volts):
    steps = int(np.ceil(target_a / 0.1))
    for k in range(1, steps + 1):
        lab.set_supply(channel, output_on=True, voltage_set_v=volts,
                       current_set_a=min(target_a, 0.1 * k))
        lab.clock.sleep(2.0)


def _burst(lab, n, t=1 / 6):
    out = []
    for _ in range(n):
        out.append(lab.photometer_current_a(t))
        lab.clock.sleep(t)
    return out


def _off(lab, channel):
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


def _stabilise(lab, interval_s=60.0, window_s=900.0, limit_rel=0.005):
    """The shipped LM-79 rule: photometer bursts every interval; stable when the spread over
    the last window is within the limit. Returns that spread."""
    history = []
    while True:
        history.append(float(np.mean(_burst(lab, 6))))
        lab.clock.sleep(interval_s)
        n = int(window_s / interval_s) + 1
        if len(history) >= n:
            last = np.asarray(history[-n:])
            spread = float((last.max() - last.min()) / last.mean())
            if spread <= limit_rel:
                return spread


def test_budget_covers_truth_with_every_calibration_redrawn():
    lab = VirtualLab.from_scenario("default", clock=ManualClock(), seed=0)
    truth = calibration_records(lab)
    g = lab.sphere.grid
    truth[f"distribution.{DUT}"] = {"theta_deg": g.theta_deg.tolist(),
                                    "phi_deg": g.phi_deg.tolist(),
                                    "relative_intensity": lab.lamp(DUT).intensity_per_lm}
    wl = lab.wavelength_nm
    true_spectrum = lab.lamp(DUT).relative_spectrum(0.3)
    params = {"monte_carlo_trials": 20_000}
    covered, errors, us, mc_flags, shares = 0, [], [], 0, []
    for seed in range(50):
        rng = np.random.default_rng(1000 + seed)
        records = redrawn(truth, rng, duts=(DUT,))
        lab._rng = np.random.default_rng(seed)
        lab.mount(None)
        state = {"dark": {"photometer_a": float(np.mean(_burst(lab, 20)))}}
        lab.mount("std_1")
        _ramp(lab, "supply_std", 2.9, 30.0)
        lab.clock.sleep(900.0)
        state["standard"] = {"lamp": "std_1", "readings_a": _burst(lab, 40)}
        aged = lab.lamp("std_1").rated_flux_lm(lab.clock.now()) / 1020.0
        _ramp(lab, "supply_std", 0.0, 30.0)
        _off(lab, "supply_std")
        _ramp(lab, "supply_aux", 1.6, 15.0)
        lab.clock.sleep(300.0)
        state["aux"] = {"std_1": {"readings_a": _burst(lab, 20)}}
        lab.mount(DUT)
        lab.clock.sleep(60.0)
        state["aux"][DUT] = {"readings_a": _burst(lab, 20)}
        _off(lab, "supply_aux")
        _ramp(lab, "supply_dut", 0.3, 31.0)
        spread = _stabilise(lab)
        readings = _burst(lab, 40)
        true_flux = lab.lamp(DUT).flux_lm(lab.clock.now())
        # the spectroradiometer's view of the DUT: a smooth error and a wavelength shift
        shift = U_WAVELENGTH_NM * rng.standard_normal()
        measured = np.interp(wl - shift, wl, true_spectrum) * (1 + smooth(rng, wl, U_SPECTRO))
        state["duts"] = {DUT: {"readings_a": readings, "stabilisation": {
            "final_spread_rel": spread},
            "relative_spectrum": {"wavelength_nm": wl.tolist(), "values": measured.tolist()},
            "supply": [{"power_w": 7.0}]}}
        _off(lab, "supply_dut")
        fac = compute.factors(state, records, DUT, "std_1", "record")
        i_dut = compute.dark_corrected(readings, state["dark"]["photometer_a"])
        i_std = compute.dark_corrected(state["standard"]["readings_a"],
                                       state["dark"]["photometer_a"])
        budget = compute.substitution_budget(state, records, DUT, params, fac,
                                             set(compute.ALL_CORRECTIONS), i_dut, i_std)
        flux = substitution_flux(float(i_dut.mean()), float(i_std.mean()),
                                 float(records["standard_lamp.std_1"]["certified_flux_lm"]),
                                 fac["ks"] * fac["alpha_v"] * fac["F"])
        assert budget.flux_lm == flux
        assert budget.monte_carlo is not None
        mc_flags += budget.monte_carlo.disagrees
        err = flux * aged - true_flux
        errors.append(err / true_flux)
        us.append(budget.U_k2_lm / flux)
        shares.append({c.name: c.share_percent for c in budget.components})
        covered += abs(err) <= budget.U_k2_lm
    rms = float(np.sqrt(np.mean(np.square(errors))))
    mean_share = {k: np.mean([s[k] for s in shares]) for k in shares[0]}
    print(f"\ncovered {covered}/50; rms error {100 * rms:.4f} %, mean U(k=2) "
          f"{100 * np.mean(us):.4f} % (U/2 over rms error: {np.mean(us) / 2 / rms:.2f}); "
          f"MC disagrees in {mc_flags}; mean shares "
          + ", ".join(f"{k} {v:.1f} %" for k, v in mean_share.items()))
    assert covered >= 45, covered
    # U is not inflated: u_c is of the size of the errors it claims to cover
    assert 0.6 * rms < np.mean(us) / 2 < 1.6 * rms
    assert mc_flags == 0
