"""The step library: what a declarative protocol (``protocols/definitions/*.toml``) is built of.

Each step is a function ``fn(ctx, **params)`` that talks to instruments through their
interfaces, journals every reading before its next action (``ctx.record``), and keeps what
later steps need in ``ctx.state`` (plain JSON, checkpointed by the sequencer after the step).
A step's declared parameters (name → default; ``REQUIRED`` for none) are checked when a
protocol is loaded, and ``estimate_s`` gives its nominal lab duration for the dry run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from spherelab.drivers.lamp_controller import read_supply_retrying
from spherelab.photometry import spectroradiometry as sr
from spherelab.photometry.sphere import angular_map_problems, self_absorption

from . import compute
from .context import CalibrationMissing, DefinitionError, StepContext, StepFailed

REQUIRED = object()


@dataclass(frozen=True)
class StepType:
    name: str
    fn: Callable[..., None]
    params: dict[str, Any]
    estimate_s: Callable[[dict[str, Any]], float]
    doc: str
    lights: bool = False  # lights a lamp: a resume restarts from here (re-stabilisation)
    # samples instruments on a schedule (bursts, snapshots, spectra): the sequencer runs it
    # under the real-time scheduler when the daemon may (decision 0019); its analysis, if it
    # has any beyond a mean, goes in ``with ctx.computing():``.  Steps that compute, wait or
    # ramp leave it False and run under the normal scheduler
    samples: bool = False


STEPS: dict[str, StepType] = {}


def step(step_name: str, /, *, estimate: Callable[[dict[str, Any]], float] = lambda p: 1.0,
         lights: bool = False, samples: bool = False, **params: Any
         ) -> Callable[[Callable[..., None]], Callable[..., None]]:
    def register(fn: Callable[..., None]) -> Callable[..., None]:
        STEPS[step_name] = StepType(step_name, fn, params, estimate,
                                    (fn.__doc__ or "").strip(), lights, samples)
        return fn
    return register


def slot(state: dict[str, Any], key: str) -> dict[str, Any]:
    """The dict at a dotted state key (``duts.led_omni``), created on the way."""
    node = state
    for part in key.split("."):
        node = node.setdefault(part, {})
    return node


# --- dark and operator -------------------------------------------------------------------------


def _prepare_photometer(ctx: Any, phot: Any, name: str, nplc: Any) -> None:
    """Autorange, the step's integration time where the picoammeter has one, and a zero
    correction (journaled) where it can."""
    caps = phot.capabilities
    if caps.nplc:
        phot.configure(autorange=True, nplc=float(nplc))
    else:
        phot.configure(autorange=True)
    if caps.zero_correct:
        phot.zero_correct()
        ctx.record("zero_correct", None, kind="note", instrument=name)


@step("dark", estimate=lambda p: 60.0 + p["n"] * 0.1, samples=True, n=20, nplc=5.0,
      spectrum_times_us=[10_000, 1_000_000], spectrum_scans=10)
def dark(ctx: StepContext, n: int, nplc: float, spectrum_times_us: list[int],
         spectrum_scans: int) -> None:
    """Everything off, shutters closed; photometer zero correct and optical dark reading;
    spectrometer dark model (offset + dark rate per pixel) from two integration times."""
    ctx.extinguish_all()
    for channel, supply in ctx.instruments.supplies.items():
        if read_supply_retrying(supply).output_on:
            raise StepFailed(f"{channel} has its output on outside any lamp controller; "
                             "switch it off (the daemon's start-up reconciliation does) and "
                             "resume")
    if ctx.instruments.relay is not None:
        ctx.instruments.relay.set_all(False)  # shutters closed, auxiliary relays open
        ctx.record("relays", 0.0, kind="note", instrument="relay",
                   extra={"states": {str(k): v for k, v in ctx.instruments.relay.states()
                                     .items()}})
    _prepare_photometer(ctx, ctx.instruments.photometer, "photometer", nplc)
    values = ctx.photometer_burst(n, "dark_photocurrent")
    dark_a = float(np.mean(values))
    slot(ctx.state, "dark")["photometer_a"] = dark_a
    spec = ctx.instruments.spectrometer
    if spec is not None:
        t1, t2 = (int(t) for t in spectrum_times_us)
        darks = []
        for t in (t1, t2):
            spec.set_integration_time_us(t)
            raw = spec.acquire(int(spectrum_scans))
            darks.append(np.asarray(raw.counts, float))
            ctx.record("dark_spectrum", float(np.mean(raw.counts)), "counts",
                       instrument="spectrometer",
                       extra={"integration_time_us": t, "scans": raw.scans,
                              "counts": np.round(raw.counts, 3).tolist()})
        rate = (darks[1] - darks[0]) / ((t2 - t1) * 1e-6)
        offset = darks[0] - rate * t1 * 1e-6
        slot(ctx.state, "dark")["spectrum"] = {"offset_counts": offset.tolist(),
                                               "rate_counts_per_s": rate.tolist()}
    ctx.record("dark_corrected_zero", dark_a, "A", kind="computed")


@step("dark_check", estimate=lambda p: 10.0, samples=True, n=20, limit_a=1e-11)
def dark_check(ctx: StepContext, n: int, limit_a: float) -> None:
    """The closing dark of the sequence: flag a dark drift larger than ``limit_a``."""
    ctx.extinguish_all()
    values = ctx.photometer_burst(n, "dark_photocurrent_end")
    end = float(np.mean(values))
    start = ctx.state.get("dark", {}).get("photometer_a")
    slot(ctx.state, "dark")["photometer_end_a"] = end
    if start is not None and abs(end - start) > limit_a:
        ctx.state.setdefault("flags", []).append(
            {"step": ctx.step_name, "flag": "dark_drift",
             "message": f"dark moved {end - start:.3g} A during the run"})


@step("mount", estimate=lambda p: 120.0, object=REQUIRED, prompt="")
def mount(ctx: StepContext, object: str, prompt: str) -> None:
    """Have ``object`` mounted at the sphere centre (``"none"`` empties the sphere): ask the
    operator and wait for the confirmation, or on an unattended rig let the mounter do it."""
    target = None if object in ("", "none", "empty") else object
    ctx.extinguish_all()  # never mount with a lamp lit
    text = prompt or (f"mount {target} at the sphere centre" if target else
                      "empty the sphere (remove every lamp from the holder)")
    if ctx.parameters.get("unattended") and ctx.mounter is not None:
        ctx.mounter(target)
        ctx.record("mounted", None, kind="note", extra={"object": target, "by": "mounter"})
    else:
        ctx.operator(text, target)
    ctx.state["mounted"] = target


@step("operator", estimate=lambda p: 60.0, prompt=REQUIRED)
def operator(ctx: StepContext, prompt: str) -> None:
    """Ask the operator something ("confirm the standard lamp is in the holder") and wait."""
    if ctx.parameters.get("unattended"):
        ctx.record("operator_skipped", None, kind="note", extra={"prompt": prompt})
        return
    ctx.operator(prompt, None)


# --- lamps ---------------------------------------------------------------------------------

@step("light", estimate=lambda p: 60.0, lights=True, lamp=REQUIRED, current_a=None,
      relay=None)
def light(ctx: StepContext, lamp: str, current_a: float | None, relay: int | None) -> None:
    """Ramp ``lamp`` to its operating (certified / rated) current through the lamp controller;
    ``relay`` closes a relay first (lamps switched by relays on unattended rigs)."""
    if relay is not None and ctx.instruments.relay is not None:
        ctx.instruments.relay.set_relay(int(relay), True)
    ctl = ctx.light(lamp, current_a)
    ctx.record("lamp_current_set", ctl.current_set_a, "A", instrument=ctl.supply.name,
               extra={"lamp": lamp})


@step("extinguish", estimate=lambda p: 60.0, lamp=None)
def extinguish(ctx: StepContext, lamp: str | None) -> None:
    """Ramp a lamp (or every lamp, without ``lamp``) down and switch its output off."""
    if lamp is None:
        ctx.extinguish_all()
        return
    for channel, name in list(ctx.lamp_names.items()):
        if name == lamp:
            ctx.extinguish(channel)


@step("warm_up", estimate=lambda p: float(p["seconds"]), seconds=REQUIRED)
def warm_up(ctx: StepContext, seconds: float) -> None:
    """Wait ``seconds`` of lab time with the watchers running (tungsten warm-up)."""
    ctx.wait(float(seconds))


STABILISATION_RULES = ("drift", "lm79")


@step("stabilise", estimate=lambda p: float(p["window_s"]) * 2, samples=True, lamp=REQUIRED,
      interval_s=30.0, window_s=900.0, limit_rel=0.005, power_limit_rel=0.005, max_s=7200.0,
      on_timeout="fail", n=20, key=REQUIRED, rule="drift", drift_limit_rel_per_h=0.001)
def stabilise(ctx: StepContext, lamp: str, interval_s: float, window_s: float,
              limit_rel: float, power_limit_rel: float, max_s: float, on_timeout: str, n: int,
              key: str, rule: str, drift_limit_rel_per_h: float) -> None:
    """Stabilisation: light output and electrical power every ``interval_s``.

    ``rule = "lm79"`` (IES LM-79-19 / CIE S 025): stable when the spreads (max − min over the
    mean) of light and power over the last ``window_s`` are within ``limit_rel`` and
    ``power_limit_rel``.  ``rule = "drift"`` (the default) also bounds the light output's drift
    rate: the least-squares slope over the same window, relative to the mean, must be within
    ``drift_limit_rel_per_h`` per hour.  The spread alone lets a lamp that warms with a long
    time constant through while it is still drifting: an LED whose flux relaxes as
    ``1 + a·exp(−t/τ)`` has ``a·exp(−t/τ)`` left to go, which is its present slope times τ, so
    0.1 %/h leaves at most 0.017 % for τ up to 10 min, where a 0.5 % spread over 15 min leaves
    0.07 % at τ = 7 min.  After ``max_s`` the run fails (``on_timeout = "fail"``) or proceeds
    flagged."""
    if on_timeout not in ("fail", "proceed"):
        raise DefinitionError(f"on_timeout={on_timeout!r}; use 'fail' or 'proceed'")
    if rule not in STABILISATION_RULES:
        raise DefinitionError(f"rule={rule!r}; use one of {', '.join(STABILISATION_RULES)}")
    if not float(drift_limit_rel_per_h) > 0:
        raise DefinitionError(f"drift_limit_rel_per_h={drift_limit_rel_per_h!r}; give a positive "
                              "relative drift per hour, e.g. 0.001 for 0.1 %/h")
    channel = next((c for c, name in ctx.lamp_names.items() if name == lamp), None)
    if channel is None:
        raise StepFailed(f"lamp {lamp!r} is not lit; put a 'light' step before 'stabilise'")
    start = ctx.clock.now()
    history: list[tuple[float, float, float]] = []
    spread = p_spread = drift = math.inf

    def stable() -> bool:
        ok = spread <= limit_rel and p_spread <= power_limit_rel
        return bool(ok and (rule == "lm79" or drift <= drift_limit_rel_per_h))

    while True:
        ctx.pause_point()
        ctx.watch()
        now = ctx.clock.now()
        light_a = float(np.mean(ctx.photometer_burst(n, "stabilisation_photocurrent")))
        power = ctx.supply_snapshot(channel, "stabilisation_power")["power_w"]
        history.append((now, light_a, power))
        recent = [h for h in history if h[0] >= now - window_s - 1e-9]
        if now - start >= window_s and len(recent) >= 3:
            times = np.array([h[0] for h in recent])
            lights = np.array([h[1] for h in recent])
            powers = np.array([h[2] for h in recent])
            spread = float(np.ptp(lights) / abs(lights.mean()))
            p_spread = float(np.ptp(powers) / abs(powers.mean()))
            slope = float(np.polyfit(times - times.mean(), lights, 1)[0])  # A per lab s
            drift = float(abs(slope) * 3600.0 / abs(lights.mean()))
            if stable():
                break
        if now - start >= max_s:
            message = (f"{lamp} not stable after {max_s:g} lab s (light spread "
                       f"{100 * spread:.3g} %, power spread {100 * p_spread:.3g} %"
                       + (f", drift {100 * drift:.3g} %/h" if rule == "drift" else "") + ")")
            if on_timeout == "fail":
                raise StepFailed(message + "; raise max_s or the limits")
            ctx.state.setdefault("flags", []).append(
                {"step": ctx.step_name, "flag": "not_stable", "dut": lamp, "message": message})
            break
        ctx.wait(interval_s, poll_s=interval_s)
    rule_doc: dict[str, Any] = {
        "name": "ptp_over_mean_in_window" if rule == "lm79" else "ptp_and_drift_rate_in_window",
        "window_s": float(window_s), "limit_rel": float(limit_rel),
        "power_limit_rel": float(power_limit_rel), "min_points": 3,
        "interval_s": float(interval_s), "max_s": float(max_s), "n": int(n),
        "on_timeout": on_timeout}
    if rule == "drift":
        rule_doc["drift_limit_rel_per_h"] = float(drift_limit_rel_per_h)
    slot(ctx.state, key)["stabilisation"] = {
        "duration_s": ctx.clock.now() - start, "final_spread_rel": spread,
        "final_power_spread_rel": p_spread, "final_drift_rel_per_h": drift,
        "points": len(history), "stable": stable(),
        # what the rule was applied to (each point: the mean of one journaled burst, not
        # dark-corrected, and the supply's V·I), and the rule with its parameters
        "trace": {"lab_time_s": [h[0] for h in history],
                  "photocurrent_a": [h[1] for h in history],
                  "power_w": [h[2] for h in history]},
        "rule": rule_doc}
    ctx.record("stabilised", spread, "", kind="computed",
               extra={"lamp": lamp, "duration_s": ctx.clock.now() - start,
                      "power_spread_rel": p_spread, "drift_rel_per_h": drift, "rule": rule})


# --- readings --------------------------------------------------------------------------------

@step("readings", estimate=lambda p: float(p["bursts"]) * float(p["n"]) * 0.1 + 5.0,
      samples=True, key=REQUIRED, n=20, bursts=3, lamp=None)
def readings(ctx: StepContext, key: str, n: int, bursts: int, lamp: str | None) -> None:
    """Photometer bursts, the lit ``lamp``'s supply V and I, ambient — all journaled, kept
    under ``key``."""
    target = slot(ctx.state, key)
    channel = None
    if lamp is not None:
        channel = next((c for c, name in ctx.lamp_names.items() if name == lamp), None)
        if channel is None:
            raise StepFailed(f"lamp {lamp!r} is not lit; put a 'light' step before 'readings'")
    values: list[float] = []
    supply: list[dict[str, float]] = []
    target["started_lab_time_s"] = ctx.clock.now()
    for _ in range(int(bursts)):
        ctx.pause_point()
        ctx.watch()
        values += ctx.photometer_burst(n, f"photocurrent.{key}")
        if channel:
            supply.append(ctx.supply_snapshot(channel, f"supply.{key}"))
    amb = ctx.ambient()
    if amb is not None:
        ctx.record("ambient_temperature", amb[0], "°C", instrument="climate",
                   extra={"humidity_pct": amb[1]})
        target["ambient_c"] = amb[0]
    target["readings_a"] = values
    if channel:
        target["supply"] = supply
    target["lab_time_s"] = ctx.clock.now()


@step("spectrum", estimate=lambda p: 30.0, samples=True, key=REQUIRED, scans=20,
      target_fraction=0.7, initial_us=100_000)
def spectrum(ctx: StepContext, key: str, scans: int, target_fraction: float,
             initial_us: int) -> None:
    """A spectrum with automatic integration time (peak at ``target_fraction`` of full
    scale), averaged over ``scans``; raw counts stored with what is needed to reduce them."""
    spec = ctx.instruments.spectrometer
    if spec is None:
        raise StepFailed("no spectroradiometer in the station; F needs the measured spectrum "
                         "— add [instruments.spectrometer] or drop the spectrum steps")
    dark = ctx.state.get("dark", {}).get("spectrum")
    if dark is None:
        raise StepFailed("no dark spectrum; run the 'dark' step first")
    info = spec.info
    t = int(initial_us)
    for _ in range(8):
        spec.set_integration_time_us(t)
        raw = spec.acquire(1)
        peak = float(np.max(np.asarray(raw.counts) - compute.dark_spectrum(dark, t)))
        nxt = int(sr.next_integration_time_us(t, max(peak, 1.0), info.max_counts,
                                              target_fraction=target_fraction,
                                              saturated=raw.saturated,
                                              limits_us=info.integration_time_limits_us))
        if not raw.saturated and abs(nxt - t) <= 0.1 * t:
            break
        t = nxt
    spec.set_integration_time_us(t)
    raw = spec.acquire(int(scans))
    if raw.saturated:
        raise StepFailed(f"spectrum {key!r} saturated at {t} µs; lower target_fraction")
    entry = {"counts": np.asarray(raw.counts, float).round(3).tolist(),
             "wavelength_nm": np.asarray(info.wavelength_nm, float).tolist(),
             "integration_time_us": t, "scans": raw.scans,
             "nonlinearity_coefficients": list(info.nonlinearity_coefficients)}
    ctx.record(f"spectrum.{key}", float(np.max(raw.counts)), "counts",
               instrument="spectrometer",
               extra={"integration_time_us": t, "scans": raw.scans,
                      "counts": entry["counts"]})
    slot(ctx.state, "spectra")[key] = entry


@step("calibration_source", estimate=lambda p: 0.0, lamp=None, planck_temperature_k=None,
      measured=False)
def calibration_source(ctx: StepContext, lamp: str | None,
                       planck_temperature_k: float | None, measured: bool) -> None:
    """Declare the spectral calibration source: a standard lamp (certificate spectrum), a
    Planckian reference source of known temperature, or (``measured``) the lamp's spectrum as
    the spectroradiometer measures it — the ``calibration`` spectrum over the
    spectroradiometer's certified responsivity and the sphere's T_rel (absolute method)."""
    if measured:
        if lamp is None:
            raise DefinitionError("calibration_source with measured = true needs lamp (the "
                                  "source whose 'calibration' spectrum is measured)")
        ctx.state["calibration_source"] = {"kind": "measured", "lamp": lamp}
    elif planck_temperature_k is not None:
        ctx.state["calibration_source"] = {"kind": "planck",
                                           "temperature_k": float(planck_temperature_k)}
    elif lamp is not None:
        ctx.state["calibration_source"] = {"kind": "standard_lamp", "lamp": lamp}
        ctx.state.setdefault("standard", {})["lamp"] = lamp
    else:
        raise DefinitionError("calibration_source needs lamp or planck_temperature_k")


# --- the absolute method's reference photometer ----------------------------------------------

class InstrumentMissing(StepFailed):
    """The station lacks an instrument a step needs; the message names the station key."""


def _reference_burst(ctx: StepContext, phot: Any, instrument: str, n: int, quantity: str
                     ) -> list[float]:
    burst = phot.read_burst(int(n))
    values = [float(r.current_a) for r in burst.readings]
    ctx.record(quantity, float(np.mean(values)), "A", instrument=instrument,
               extra={"readings_a": values, "sdev_a": burst.statistics.sdev_a,
                      "n": len(values)})
    return values


@step("reference_illuminance", estimate=lambda p: 180.0 + 2 * float(p["bursts"])
      * float(p["n"]) * 0.1, samples=True, lamp=REQUIRED, instrument="reference_photometer",
      n=20, bursts=3, nplc=5.0)
def reference_illuminance(ctx: StepContext, lamp: str, instrument: str, n: int, bursts: int,
                          nplc: float) -> None:
    """Ev at the precision aperture (3.10) with the reference (standard) photometer: its
    picoammeter's zero correct and the head's dark (capped, away from the beam), then the
    operator places the head in the aperture plane (it blocks the beam) — ``bursts`` × ``n``
    readings of the lit ``lamp`` — and takes it away again.  The readings are kept under
    ``reference_illuminance``; Ev, its type A uncertainty and the certificate's come from them
    and the ``reference_photometer`` record when the result is computed (compute_absolute)."""
    if not any(name == lamp for name in ctx.lamp_names.values()):
        raise StepFailed(f"lamp {lamp!r} is not lit; put a 'light' and 'warm_up' step before "
                         "'reference_illuminance'")
    phot = ctx.instruments.extra_photometers.get(instrument)
    if phot is None:
        have = sorted(ctx.instruments.extra_photometers)
        raise InstrumentMissing(
            f"the station has no reference photometer {instrument!r}: the absolute method "
            f"measures Ev at the precision aperture with it; add [instruments.{instrument}] "
            "(the illuminance head's picoammeter) to the station file"
            + (f", or name one of {', '.join(have)} as the step's instrument" if have else ""))
    _prepare_photometer(ctx, phot, instrument, nplc)
    target = slot(ctx.state, "reference_illuminance")
    target.update({"instrument": instrument, "lamp": lamp})
    dark: list[float] = []
    for _ in range(int(bursts)):
        ctx.pause_point()
        dark += _reference_burst(ctx, phot, instrument, n, "reference_head_dark_photocurrent")
    target["dark_a"] = dark
    ctx.operator(f"place the reference photometer head ({instrument}) in the plane of the "
                 "precision aperture, centred on it, facing the source (it blocks the beam), "
                 "then confirm", None)
    target["placed_lab_time_s"] = target["lab_time_s"] = ctx.clock.now()
    values: list[float] = []
    for _ in range(int(bursts)):
        ctx.pause_point()
        ctx.watch()
        values += _reference_burst(ctx, phot, instrument, n, "reference_head_photocurrent")
    target["readings_a"] = values
    ctx.operator(f"take the reference photometer head ({instrument}) away from the precision "
                 "aperture (the beam enters the sphere again), cap it, then confirm", None)
    target["removed_lab_time_s"] = ctx.clock.now()
    ctx.record("reference_head_signal", float(np.mean(values) - np.mean(dark)), "A",
               kind="computed", instrument=instrument)


# --- results -------------------------------------------------------------------------------

def _publish(ctx: StepContext, name: str, values: dict[str, Any]) -> None:
    for k, v in values.items():
        if isinstance(v, int | float) and not isinstance(v, bool):
            ctx.record(f"{name}.{k}", float(v), kind="computed")


@step("compute_calibration", estimate=lambda p: 1.0)
def compute_calibration(ctx: StepContext) -> None:
    """The sphere's calibration constant (lm/A) with its uncertainty."""
    result = compute.calibration_constant(ctx.state, ctx.calibrations)
    ctx.state["calibration"] = result
    _publish(ctx, "calibration", result)


@step("compute_dut", estimate=lambda p: 2.0, dut=REQUIRED, series=False)
def compute_dut(ctx: StepContext, dut: str, series: bool) -> None:
    """Φ_DUT, efficacy, ks, F, αv, cv, colorimetry and the uncertainty budget (3.3)–(3.9);
    ``series`` also appends it to the run's time series (stability runs)."""
    result = compute.substitution_result(ctx.state, ctx.calibrations, dut, ctx.parameters)
    result["lab_time_s"] = ctx.clock.now()
    slot(ctx.state, "results")[dut] = result
    if series:
        ctx.state.setdefault("series", {}).setdefault(dut, []).append(
            {"lab_time_s": result["lab_time_s"], "flux_lm": result["flux_lm"],
             "U_k2_lm": result["uncertainty"]["U_k2_lm"],
             # when its photometer readings began: the schedule's mark, not the compute's
             "readings_started_lab_time_s": slot(ctx.state, f"duts.{dut}").get(
                 "started_lab_time_s")})
    _publish(ctx, f"result.{dut}", {k: result[k] for k in (
        "flux_lm", "efficacy_lm_per_w", "ks", "F", "alpha_v", "cv", "cct_k")}
        | {"U_k2_lm": result["uncertainty"]["U_k2_lm"]})


@step("compute_absolute", estimate=lambda p: 2.0, dut=REQUIRED)
def compute_absolute(ctx: StepContext, dut: str) -> None:
    """Absolute method: Φ_ref = Ev·A (3.10), cv (3.11) with ks (3.12) and αv (3.13)."""
    result = compute.absolute_result(ctx.state, ctx.calibrations, dut, ctx.parameters)
    slot(ctx.state, "results")[dut] = result
    _publish(ctx, f"result.{dut}", {k: result[k] for k in ("flux_lm", "ks", "F", "alpha_v",
                                                           "cv")})


@step("compute_self_absorption", estimate=lambda p: 1.0, reference=REQUIRED, dut=REQUIRED)
def compute_self_absorption(ctx: StepContext, reference: str, dut: str) -> None:
    """αv = i_aux,reference / i_aux,DUT (3.9) / (3.13) from the auxiliary-lamp readings."""
    aux = ctx.state.get("aux", {})
    if reference not in aux or dut not in aux:
        raise StepFailed(f"auxiliary readings with {reference!r} and {dut!r} are needed")
    dark_a = ctx.state["dark"]["photometer_a"]
    alpha = self_absorption(compute.dark_corrected(aux[reference]["readings_a"], dark_a),
                            compute.dark_corrected(aux[dut]["readings_a"], dark_a))
    slot(ctx.state, "results")[dut] = {"alpha_v": float(alpha), "reference": reference}
    ctx.record(f"result.{dut}.alpha_v", float(alpha), kind="computed")


@step("calibration_check", estimate=lambda p: 1.0, first=REQUIRED, last=REQUIRED,
      limit_rel=0.002)
def calibration_check(ctx: StepContext, first: str, last: str, limit_rel: float) -> None:
    """Compare two standard-lamp readings (start and end of a long run): flag a drift of the
    sphere's calibration beyond ``limit_rel``."""
    dark_a = ctx.state["dark"]["photometer_a"]
    a = compute.dark_corrected(slot(ctx.state, first)["readings_a"], dark_a).mean()
    b = compute.dark_corrected(slot(ctx.state, last)["readings_a"], dark_a).mean()
    change = float(b / a - 1.0)
    ctx.state["calibration_check"] = {"change_rel": change, "within": abs(change) <= limit_rel}
    ctx.record("calibration_check", change, kind="computed")
    if abs(change) > limit_rel:
        ctx.state.setdefault("flags", []).append(
            {"step": ctx.step_name, "flag": "calibration_drift",
             "message": f"standard lamp signal changed {100 * change:.3f} % over the run"})


# --- fisheye, SRDF ---------------------------------------------------------------------------

@step("fisheye_capture", estimate=lambda p: 120.0, dut=None, kind="distribution",
      n_frames=16, n_dark=4)
def fisheye_capture(ctx: StepContext, dut: str | None, kind: str, n_frames: int,
                    n_dark: int) -> None:
    """Fisheye method for ks (the pipeline in ``protocols/fisheye.py``), when a camera is
    configured: ``reference`` — the auxiliary lamp alone with the DUT mounted unlit;
    ``distribution`` — the DUT lit and stable: its relative distribution from the pair of
    images and ks (3.5) with the SRDF and the standard lamp's distribution.  Without a camera
    the step is journaled as skipped and ks comes from the stored distribution record.
    ``geometric`` / ``flat_field`` captures need the pipeline's target and scan controls and
    are run with ``protocols.fisheye`` directly."""
    camera = ctx.instruments.camera
    if camera is None:
        ctx.record("fisheye_skipped", None, kind="note", extra={"reason": "no camera"})
        return
    # the pipeline (and OpenCV under it) loads when a protocol first captures, not with the
    # step library
    from . import fisheye

    fisheye.fisheye_capture(ctx, dut, kind, n_frames, n_dark)


@step("srdf_import", estimate=lambda p: 1.0, record=REQUIRED, name="srdf")
def srdf_import(ctx: StepContext, record: int, name: str) -> None:
    """Import an SRDF map from a stored calibration record (``POST /calibrations/srdf``; its
    id here) after checking it: grids span the sphere, values positive and finite; it becomes
    the run's ``srdf`` record, normalised to mean 1.  The step never reads a path on the
    daemon's host, and its failure reasons name what is wrong, never the record's contents."""
    if ctx.calibration_record is None:
        raise CalibrationMissing("srdf_import: this sequencer serves no stored calibration "
                                 "records; upload the map with POST /calibrations/srdf")
    if isinstance(record, bool) or not isinstance(record, int) or record < 1:
        raise StepFailed("srdf_import: record must be a calibration record id (an integer "
                         "≥ 1 from GET /calibrations/srdf)")
    try:
        meta, payload = ctx.calibration_record(record)
    except LookupError:
        raise CalibrationMissing(f"srdf_import: there is no calibration record {record}; "
                                 "upload the map with POST /calibrations/srdf and give its "
                                 "id") from None
    if meta.get("kind") != "srdf":
        raise StepFailed(f"srdf_import: calibration record {record} is a "
                         f"{meta.get('kind')}, not an srdf record; give the id of an srdf "
                         "record (GET /calibrations/srdf)")
    try:
        rec = json.loads(payload)
    except (ValueError, TypeError):
        raise StepFailed(f"srdf_import: calibration record {record} is not JSON; upload an "
                         "SRDF record (theta_deg, phi_deg, srdf)") from None
    if not isinstance(rec, dict):
        raise StepFailed(f"srdf_import: calibration record {record} is not a JSON object")
    values: Any = rec.get("srdf") if rec.get("srdf") is not None else rec.get("values")
    for key, v in (("theta_deg", rec.get("theta_deg")), ("phi_deg", rec.get("phi_deg")),
                   ("srdf", values)):
        if v is None:
            raise StepFailed(f"srdf_import: record {record} lacks {key!r}; an SRDF record "
                             "holds theta_deg, phi_deg and srdf (or values)")
    # the one check of a record's map; its reasons name the field, never the values
    problems = angular_map_problems(rec["theta_deg"], rec["phi_deg"], values, srdf=True)
    if problems:
        raise StepFailed(f"srdf_import: record {record}: " + "; ".join(
            f"{'srdf' if arg == 'values' else arg}: {reason}" for arg, reason in problems))
    th = np.asarray(rec["theta_deg"], float)
    ph = np.asarray(rec["phi_deg"], float)
    k = np.asarray(values, float)
    k = k / float(np.mean(k))
    provenance = {"calibration_id": record, "name": meta.get("name"),
                  "payload_sha256": meta.get("payload_sha256"),
                  "source": (meta.get("provenance") or {}).get("source")}
    ctx.calibrations[name] = {"kind": "srdf", "theta_deg": th.tolist(), "phi_deg": ph.tolist(),
                              "srdf": k.tolist(), "provenance": provenance}
    ctx.state["srdf_import"] = {"name": name, "record": record, "min": float(k.min()),
                                "max": float(k.max()), "shape": list(k.shape)}
    ctx.record("srdf_range", float(k.max() - k.min()), kind="computed",
               extra={"name": name, "record": record})


@step("wait_until", estimate=lambda p: float(p["offset_s"]), offset_s=REQUIRED)
def wait_until(ctx: StepContext, offset_s: float) -> None:
    """Wait until ``offset_s`` lab seconds after the repeat block began (its round 0)."""
    if float(offset_s) == 0.0 or "repeat_start_s" not in ctx.state:
        ctx.state["repeat_start_s"] = ctx.clock.now() - float(offset_s)
    start = ctx.state["repeat_start_s"]
    ctx.wait(start + float(offset_s) - ctx.clock.now())


# the calibration protocols' steps (SRDF scan, spectral throughput) register themselves
from . import calibration as _calibration  # noqa: E402,F401
