"""Turn a run's journaled readings and the calibration records into results.

Pure functions of the run state (plain JSON) and records; every equation is a call into
``spherelab.photometry`` (one concept, one place).  The same functions serve the steps, the
dry-run estimate and the tests' math-path runs, so a result can always be recomputed from
the journal.

Correction switches (``corrections``) exist so the error each correction removes can be shown
(a with/without comparison): a switched-off factor is taken as 1.

Besides Φ and its corrections a DUT's result carries what was measured alongside it
(``dut_details``): the supply's V, I and P readbacks, colorimetry (x, y, u′v′, CCT, Duv, CIE
Ra and R1–R14, ANSI/IES TM-30-18) of its calibrated spectral radiant flux on 1 nm, which is
exported too, the ambient temperature, the stabilisation trace with the rule that passed and,
per correction, the calibration records and measurements it came from.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from spherelab.photometry import (
    absolute_correction_coefficient,
    correction_coefficient,
    f1_prime,
    flux_uncertainty_budget,
    luminous_efficacy,
    luminous_flux,
    reference_flux,
    self_absorption,
    spatial_correction,
    spatial_correction_absolute,
    spectral_mismatch,
    substitution_flux,
)
from spherelab.photometry import spectroradiometry as sr
from spherelab.photometry.cie import illuminant_a, planck
from spherelab.photometry.colorimetry import TM30_METHOD, Colorimetry, colorimetry
from spherelab.photometry.spectral import KM_LM_PER_W
from spherelab.photometry.uncertainty import FluxUncertaintyBudget, monte_carlo_flux
from spherelab.photometry.uncertainty_inputs import (
    FactorUncertainty,
    alpha_v_uncertainty,
    ks_uncertainty,
    record_u,
    spectral_mismatch_uncertainty,
)

from .context import CalibrationMissing, StepFailed


def intensity_on_grid(rec: Mapping[str, Any], theta_deg: Any, phi_deg: Any) -> np.ndarray:
    """A record's ``relative_intensity`` on the (θ, φ) grid of the SRDF.

    A record on that grid is used as it is. A record with its own ``theta_deg``/``phi_deg``
    (an imported IES or EULUMDAT file keeps its goniophotometer's grid: γ every 2.5° or 5°,
    C-planes every 15°, or a single plane for a rotationally symmetric lamp) is resampled
    bilinearly in θ and φ, φ periodic. (3.5) and (3.12) are ratios of integrals of K·I, so
    the intensity's scale does not matter, only its shape."""
    values = np.asarray(rec["relative_intensity"], float)
    theta = np.asarray(theta_deg, float)
    phi = np.asarray(phi_deg, float)
    if "theta_deg" not in rec or "phi_deg" not in rec:
        return values
    src_t = np.asarray(rec["theta_deg"], float)
    src_p = np.asarray(rec["phi_deg"], float)
    if (src_t.shape == theta.shape and src_p.shape == phi.shape
            and np.allclose(src_t, theta) and np.allclose(src_p, phi)):
        return values
    if values.shape != (src_t.size, src_p.size):
        raise StepFailed(f"an intensity record's relative_intensity has shape {values.shape}, "
                         f"not (len(theta_deg), len(phi_deg)) = {(src_t.size, src_p.size)}")
    # θ first, at every source plane
    along_t = np.stack([np.interp(theta, src_t, values[:, j]) for j in range(src_p.size)],
                       axis=1)
    if src_p.size == 1:  # one plane: rotationally symmetric
        return np.repeat(along_t, phi.size, axis=1)
    # φ periodic: close the planes with the first one again at +360°
    if src_p[-1] - src_p[0] < 360.0 - 1e-9:
        src_p = np.append(src_p, src_p[0] + 360.0)
        along_t = np.concatenate([along_t, along_t[:, :1]], axis=1)
    want = (phi - src_p[0]) % 360.0 + src_p[0]
    out = np.empty((theta.size, phi.size))
    for i in range(theta.size):
        out[i] = np.interp(want, src_p, along_t[i])
    return out

ALL_CORRECTIONS = frozenset({"ks", "F", "alpha_v"})
SPECTRUM_GRID_NM = np.arange(360.0, 831.0)
"""The exported spectrum's grid: whole nanometres over 360–830 nm, V(λ)'s range in (2.1)."""


def record(records: Mapping[str, dict[str, Any]], name: str, why: str) -> dict[str, Any]:
    try:
        return records[name]
    except KeyError:
        raise CalibrationMissing(f"calibration record {name!r} is missing ({why}); add it to "
                                 "the station's [calibrations] or upload it") from None


def dark_corrected(readings_a: Iterable[float], dark_a: float) -> np.ndarray:
    return np.asarray(list(readings_a), float) - float(dark_a)


def _mean_u_rel(values: np.ndarray) -> float:
    """Relative standard uncertainty of a mean of repeated readings (type A)."""
    return float(values.std(ddof=1) / math.sqrt(values.size) / abs(values.mean()))


# --- spectra ---------------------------------------------------------------------------------

def dark_spectrum(dark: Mapping[str, Any], integration_time_us: float) -> np.ndarray:
    """Dark counts at any integration time from two darks: offset + rate·t per pixel."""
    return np.asarray(dark["offset_counts"]) + np.asarray(dark["rate_counts_per_s"]) * (
        integration_time_us * 1e-6)


def signal_rate(spectrum: Mapping[str, Any], dark: Mapping[str, Any]) -> np.ndarray:
    """Dark-subtracted, linearised counts per second of one stored spectrum."""
    t_us = float(spectrum["integration_time_us"])
    counts = sr.dark_subtract(spectrum["counts"], dark_spectrum(dark, t_us))
    linear = sr.nonlinearity_correct(np.clip(counts, 0.0, None),
                                     spectrum["nonlinearity_coefficients"])
    return sr.counts_per_second(linear, t_us)


def calibration_spectrum(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                         wavelength_nm: np.ndarray) -> np.ndarray:
    """The calibration source's relative spectrum on ``wavelength_nm``: the standard lamp's
    certificate (substitution), a declared Planckian, or the source's spectrum as measured
    (``measured``: :func:`measured_source_spectrum`, the absolute method's reference source)."""
    cal = state.get("calibration_source") or {}
    if cal.get("kind") == "measured":
        return measured_source_spectrum(state, records, wavelength_nm)
    if cal.get("kind") == "planck":
        return np.asarray(planck(wavelength_nm, float(cal["temperature_k"])))
    cert = record(records, f"standard_lamp.{cal.get('lamp')}", "the standard lamp's spectrum")
    spectrum: np.ndarray = np.interp(wavelength_nm, cert["wavelength_nm"],
                                     cert["relative_spectrum"], left=0.0, right=0.0)
    return spectrum


def spectrometer_certificate(records: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
    """The spectroradiometer's certificate (its relative responsivity, measured outside the
    sphere): the first ``spectrometer_certificate`` record."""
    for key, rec in sorted(records.items()):
        if isinstance(rec, Mapping) and (rec.get("kind") == "spectrometer_certificate"
                                         or key.startswith("spectrometer_certificate.")):
            return rec
    raise CalibrationMissing("the reference source's spectrum is measured with the "
                             "spectroradiometer: its certificate (relative responsivity) is "
                             "missing; add a spectrometer_certificate record")


def measured_source_spectrum(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                             wavelength_nm: np.ndarray) -> np.ndarray:
    """The relative spectrum of the source measured under ``state['spectra']['calibration']``
    (the absolute method's external source, its beam in the sphere): the dark-corrected rate
    over the spectroradiometer's certified responsivity and the sphere's T_rel(λ) (the light
    reaches the spectroradiometer through the sphere), on ``wavelength_nm``; 0 where the
    certificate, T_rel or the signal give nothing."""
    spectra = state.get("spectra") or {}
    dark = (state.get("dark") or {}).get("spectrum")
    if dark is None or "calibration" not in spectra:
        raise StepFailed("the reference source's spectrum was not measured; run the dark step "
                         "and a 'spectrum' step with key = \"calibration\" while it is lit")
    cal = spectra["calibration"]
    wl = np.asarray(cal["wavelength_nm"], float)
    rate = signal_rate(cal, dark)
    cert = spectrometer_certificate(records)
    t_rec = record(records, "sphere_t_rel", "the source's spectrum is measured through the "
                   "sphere: its T_rel")
    resp = np.interp(wl, cert["wavelength_nm"], cert["responsivity_rel"], left=0.0, right=0.0)
    t = np.interp(wl, t_rec["wavelength_nm"], t_rec["t_rel"], left=0.0, right=0.0)
    good = (resp > 0) & (t > 0) & (rate > 0)
    if good.sum() < 10:
        raise StepFailed("the calibration spectrum, the spectroradiometer's certificate and "
                         "T_rel share almost no wavelengths; check the records' ranges")
    source = np.zeros_like(wl)
    source[good] = rate[good] / (resp[good] * t[good])
    out: np.ndarray = np.interp(np.asarray(wavelength_nm, float), wl[good], source[good],
                                left=0.0, right=0.0)
    return out


def measured_spectrum(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                      key: str, grid_nm: np.ndarray) -> np.ndarray:
    """Relative spectral flux of the object measured under ``state['spectra'][key]``: its
    rate divided by the system responsivity R(λ) from the calibration source (spectral
    calibration with the standard, ``photometry.spectroradiometry``), on ``grid_nm``."""
    spectra = state.get("spectra") or {}
    dark = state.get("dark", {}).get("spectrum")
    if dark is None or "calibration" not in spectra or key not in spectra:
        raise StepFailed(f"spectrum {key!r} or its calibration/dark spectra were not measured; "
                         "run the dark and calibration-source spectrum steps first")
    cal = spectra["calibration"]
    wl = np.asarray(cal["wavelength_nm"], float)
    ref = calibration_spectrum(state, records, wl)
    inside = (wl >= grid_nm[0] - 2) & (wl <= grid_nm[-1] + 2) & (ref > 0)
    rate_cal = signal_rate(cal, dark)
    rate = signal_rate(spectra[key], dark)
    good = inside & (rate_cal > 0)
    calib = sr.calibrate_with_standard(wl[good], rate_cal[good], ref[good])
    flux = calib.spectral_flux(rate[good])
    out = np.interp(grid_nm, wl[good], flux, left=0.0, right=0.0)
    clipped: np.ndarray = np.clip(out, 0.0, None)
    return clipped


# --- uncertainty: every component from its own data ------------------------------------------

# Where a record states no uncertainty, the budget uses these documented defaults and says so
# in the result's ``uncertainty.warnings`` (a budget must not be silently smaller than its
# inputs). Field names a record may carry are listed first (relative values, k = 1).
SRDF_U_FIELDS = ("u_srdf", "srdf_u")  # per-cell standard uncertainty, the SRDF's unit
DEFAULT_SRDF_U = 0.002  # 0.2 % of a mean-normalised map per cell (a scan's repeatability)
SRDF_RESOLUTION_FIELDS = ("u_srdf_resolution_deg",)  # errors common within a scan cell
DEFAULT_SRDF_RESOLUTION_DEG = 10.0
INTENSITY_U_FIELDS = ("u_relative_intensity_rel", "u_relative_intensity")
DEFAULT_GONIO_U_REL = 0.01  # per cell, a goniophotometer's relative intensity distribution
DEFAULT_STD_INTENSITY_U_REL = 0.005  # per cell, the certificate's distribution
S_REL_U_FIELDS = ("u_s_rel",)
DEFAULT_S_REL_U = 0.005  # s_rel per nm, smooth (wavelength-correlated) errors
T_REL_U_FIELDS = ("u_t_rel",)
DEFAULT_T_REL_U = 0.003
CERT_SPECTRUM_U_FIELDS = ("u_relative_spectrum_rel", "u_relative_spectrum")
DEFAULT_CERT_SPECTRUM_U = 0.01  # a spectral certificate's relative shape (k = 1)
SPECTRO_U_FIELDS = ("u_relative_rel",)
DEFAULT_SPECTRO_U = 0.005  # stray light, non-linearity beyond the calibration
WAVELENGTH_U_FIELDS = ("u_wavelength_nm",)
DEFAULT_WAVELENGTH_U_NM = 0.3
DEFAULT_FOCAL_U_REL = 0.002  # the fisheye calibration's target (focal within 0.2 %)
DEFAULT_CELL_NOISE_REL = 0.01  # fisheye: per-cell noise of the recovered direct light
DEFAULT_INDIRECT_U_REL = 0.001  # fisheye: u of the indirect level, relative to that level
DEFAULT_FILL_U_REL = 0.2  # fisheye: common relative error of the harmonically filled cells
PHOTOMETER_RANGES_A = tuple(2e-9 * 10.0**k for k in range(8))  # 2 nA … 20 mA full scale
SPECTRAL_ERROR_BASIS = 4  # basis frequencies of the smooth spectral errors (Kärhä et al.)


def _warned(rec: Mapping[str, Any] | None, keys: tuple[str, ...], default: Any, what: str,
            warnings: list[str]) -> Any:
    value = record_u(rec, keys) if rec is not None else None
    if value is None:
        warnings.append(f"{what}: the record carries no {keys[0]}; {default} assumed "
                        "(a documented default: store the calibration's uncertainty)")
        return default
    return value


def photometer_range_a(current_a: float, ranges: Iterable[float] = PHOTOMETER_RANGES_A
                       ) -> float:
    """The autoranging readout's range for a signal: the smallest full scale above it."""
    for r in sorted(ranges):
        if abs(current_a) <= 1.05 * r * 0.999:
            return float(r)
    return float(max(ranges))


def certificate_u_rel(cert: Mapping[str, Any], parameters: Mapping[str, Any],
                      warnings: list[str]) -> tuple[float, str]:
    """The standard lamp's certified flux: U and its coverage factor k from the certificate
    (``expanded_uncertainty_rel`` with ``coverage_factor``, default k = 2; or ``u_k2_lm``);
    ``flux_std_u_rel`` only when the certificate states none."""
    k = float(cert.get("coverage_factor", 2.0))
    if cert.get("expanded_uncertainty_rel") is not None:
        return float(cert["expanded_uncertainty_rel"]) / k, f"certificate, U/k with k = {k:g}"
    if cert.get("u_k2_lm") is not None:
        return (float(cert["u_k2_lm"]) / 2.0 / float(cert["certified_flux_lm"]),
                "certificate, U/k with k = 2")
    u = float(parameters.get("flux_std_u_rel", 0.0025))
    warnings.append(f"standard lamp certificate states no uncertainty; flux_std_u_rel = {u:g} "
                    "assumed (k = 1)")
    return u, "parameter flux_std_u_rel (no certificate uncertainty)"


def _seed(dut: str, salt: str) -> int:
    return zlib.crc32(f"{dut}|{salt}".encode())


COARSE_STEP_DEG = 5.0  # the grid a run keeps the fisheye distribution on, for u(ks)


def coarse_distribution(dist: Any, step_deg: float = COARSE_STEP_DEG) -> dict[str, Any]:
    """A recovered fisheye distribution on every ``step_deg`` of its grid (JSON-ready): enough
    for propagating u(ks) (the SRDF is taken on the same points), small enough for the run's
    state."""
    theta = np.asarray(dist.theta_deg, float)
    phi = np.asarray(dist.phi_deg, float)
    it = _every(theta, step_deg)
    ip = _every(phi, step_deg)
    return {"theta_deg": theta[it].tolist(), "phi_deg": phi[ip].tolist(),
            "intensity_per_lm": np.round(np.asarray(dist.intensity_per_lm)[np.ix_(it, ip)],
                                         9).tolist(),
            "seen": np.asarray(dist.seen)[np.ix_(it, ip)].tolist()}


def _every(grid: np.ndarray, step_deg: float) -> np.ndarray:
    wanted = np.arange(grid[0], grid[-1] + 1e-9, step_deg)
    return np.unique(np.abs(grid[None, :] - wanted[:, None]).argmin(axis=1))


def _on_points(values: Any, theta: np.ndarray, phi: np.ndarray, th: Any, ph: Any
               ) -> np.ndarray:
    it = np.abs(np.asarray(theta, float)[None, :] - np.asarray(th, float)[:, None]).argmin(1)
    ip = np.abs(np.asarray(phi, float)[None, :] - np.asarray(ph, float)[:, None]).argmin(1)
    out: np.ndarray = np.asarray(values, float)[np.ix_(it, ip)]
    return out


def intrinsics_pointing_deg(cam: Mapping[str, Any] | None, warnings: list[str]) -> float:
    """The pointing error (degrees, k = 1) of the recovered distribution from the camera
    calibration's parameter uncertainties: θ = r/f, so a relative focal error δ moves a
    direction at θ by θ·δ (~45°·δ over the field); a principal-point error u_c (px) by
    u_c/f radians; pitch and roll errors directly. Read from ``u_focal_rel``, or
    ``u_focal_x_px``/``u_cx_px``/``u_cy_px``/``u_pitch_deg``/``u_roll_deg``, or the diagonal of
    ``covariance`` over ``parameter_names`` (the record's own key names)."""
    u: dict[str, float] = {}
    if cam is not None:
        names = cam.get("parameter_names")
        cov = cam.get("covariance")
        if names is not None and cov is not None:
            diag = np.sqrt(np.clip(np.diag(np.asarray(cov, float)), 0.0, None))
            u.update({str(n): float(d) for n, d in zip(names, diag, strict=False)})
        for key in ("focal_x_px", "cx_px", "cy_px", "pitch_deg", "roll_deg"):
            if cam.get(f"u_{key}") is not None:
                u[key] = float(cam[f"u_{key}"])
    f = float((cam or {}).get("focal_x_px", 0.0)) or None
    u_f_rel = (cam or {}).get("u_focal_rel")
    if u_f_rel is None and f is not None and "focal_x_px" in u:
        u_f_rel = u["focal_x_px"] / f
    if u_f_rel is None:
        warnings.append(f"camera intrinsics: the record states no focal-length uncertainty "
                        f"(u_focal_rel or covariance); {DEFAULT_FOCAL_U_REL} assumed")
        u_f_rel = DEFAULT_FOCAL_U_REL
    parts = [45.0 * float(u_f_rel)]
    if f is not None:
        parts += [math.degrees(u.get(k, 0.0) / f) for k in ("cx_px", "cy_px")]
    parts += [u.get("pitch_deg", 0.0), u.get("roll_deg", 0.0)]
    return float(math.sqrt(sum(x * x for x in parts)))


def ks_component(fac: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
                 k_map: np.ndarray, warnings: list[str], *, cert_name: str | None = None,
                 srdf_ext: float | None = None, ext_area: Mapping[str, Any] | None = None,
                 trials: int = 20_000) -> FactorUncertainty:
    """u(ks) by Monte Carlo over (3.5)/(3.12) from the SRDF's per-cell uncertainties and the
    DUT distribution's (goniophotometer record, or the fisheye method's camera noise,
    intrinsics, indirect level and hidden-cell fill).  For (3.12), ``ext_area`` (the first
    hit's ``theta_deg``, ``phi_deg``, ``radius_deg`` and ``u_radius_deg``) gives K_ext's u
    (:func:`srdf_ext_uncertainty`)."""
    inputs = fac["ks_inputs"]
    srdf = records.get("srdf")
    u_srdf = _warned(srdf, SRDF_U_FIELDS, DEFAULT_SRDF_U, "SRDF per-cell uncertainty",
                     warnings)
    resolution = record_u(srdf, SRDF_RESOLUTION_FIELDS) if srdf is not None else None
    if resolution is None:
        warnings.append(f"SRDF: the record states no {SRDF_RESOLUTION_FIELDS[0]} (the scan "
                        f"resolution its cells' errors are common over); "
                        f"{DEFAULT_SRDF_RESOLUTION_DEG}° assumed")
        resolution = DEFAULT_SRDF_RESOLUTION_DEG
    kw: dict[str, Any] = {"u_srdf": u_srdf, "srdf_resolution_deg": float(str(resolution))}
    if srdf_ext is None:
        cert = records.get(cert_name) if cert_name else None
        kw["intensity_std"] = inputs["intensity_std"]
        kw["u_std_rel"] = _warned(cert, INTENSITY_U_FIELDS, DEFAULT_STD_INTENSITY_U_REL,
                                  "standard lamp's relative intensity distribution", warnings)
    else:
        kw["srdf_ext"] = srdf_ext
        if ext_area is None:
            kw["u_srdf_ext"] = float(np.mean(np.asarray(u_srdf, float)))
        else:
            kw["u_srdf_ext"] = srdf_ext_uncertainty(
                inputs["theta_deg"], inputs["phi_deg"], k_map, u_srdf, kw["srdf_resolution_deg"],
                float(ext_area["theta_deg"]), float(ext_area["phi_deg"]),
                float(ext_area["radius_deg"]), float(ext_area.get("u_radius_deg", 0.0)))
    if "fisheye" in inputs:
        fe = inputs["fisheye"] or {}
        dist = fe.get("distribution") or {}
        if "intensity_per_lm" in dist:
            i_dut = np.asarray(dist["intensity_per_lm"], float)
            seen = dist.get("seen")
            kw["hidden"] = None if seen is None else ~np.asarray(seen, bool)
            if i_dut.shape != k_map.shape:  # kept on a coarser grid: take the maps there
                th, ph = dist["theta_deg"], dist["phi_deg"]
                grid = (inputs["theta_deg"], inputs["phi_deg"])
                k_map = _on_points(k_map, *grid, th, ph)
                kw["u_srdf"] = (kw["u_srdf"] if np.ndim(kw["u_srdf"]) == 0
                                else _on_points(kw["u_srdf"], *grid, th, ph))
                if "intensity_std" in kw:
                    kw["intensity_std"] = _on_points(kw["intensity_std"], *grid, th, ph)
                inputs = {**inputs, "theta_deg": th, "phi_deg": ph}
        else:
            warnings.append("fisheye ks: the run kept no recovered distribution; u(ks) "
                            "propagated on an isotropic stand-in")
            i_dut = np.ones_like(k_map)
        share = float(fe.get("direct_share", 0.05)) or 0.05
        evaluated, defaulted = [], []

        def fisheye_input(key: str, default: float, what: str) -> float:
            if fe.get(key) is not None:
                evaluated.append(what)
                return float(fe[key])
            defaulted.append(what)
            warnings.append(f"fisheye {what}: the run stored no {key} (a journal from before "
                            f"the fisheye step evaluated it); {default} assumed (a documented "
                            "default)")
            return default

        eps = fisheye_input("indirect_u_rel", DEFAULT_INDIRECT_U_REL, "indirect level")
        kw["u_indirect_rel"] = eps * (1 - share) / share  # as a fraction of the mean direct
        kw["u_dut_rel"] = fisheye_input("cell_noise_rel", DEFAULT_CELL_NOISE_REL, "cell noise")
        kw["u_fill_rel"] = fisheye_input("fill_u_rel", DEFAULT_FILL_U_REL, "hidden-cell fill")
        kw["u_direction_deg"] = intrinsics_pointing_deg(records.get("camera_intrinsics"),
                                                        warnings)
        notes = []
        if evaluated:
            notes.append(f"fisheye {', '.join(evaluated)}: evaluated by the fisheye step from "
                         "the run's own images")
        if defaulted:
            notes.append(f"fisheye {', '.join(defaulted)}: documented defaults (the run "
                         "stored none)")
        assumptions: tuple[str, ...] = tuple(notes)
    else:
        dist = inputs["distribution"]
        i_dut = intensity_on_grid(dist, inputs["theta_deg"], inputs["phi_deg"])
        kw["u_dut_rel"] = _warned(dist, INTENSITY_U_FIELDS, DEFAULT_GONIO_U_REL,
                                  f"distribution.{dut} (goniophotometer)", warnings)
        assumptions = ()
    return ks_uncertainty(inputs["theta_deg"], inputs["phi_deg"], k_map, i_dut, trials=trials,
                          seed=_seed(dut, "ks"), assumptions=assumptions, **kw)


def f_component(fac: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
                warnings: list[str], *, cert_name: str | None, basis: int = SPECTRAL_ERROR_BASIS,
                trials: int = 2000) -> FactorUncertainty:
    """u(F) by Monte Carlo over (3.8) with smooth spectral errors of s_rel, T_rel, the
    calibration source's certified spectrum and the spectroradiometer."""
    s_rel = records.get("photometer_s_rel")
    t_rel = records.get("sphere_t_rel")
    cert = records.get(cert_name) if cert_name else None
    spectro = next((r for r in records.values()
                    if isinstance(r, Mapping) and r.get("kind") == "spectrometer_certificate"),
                   None)
    wl = fac["wavelength_nm"]
    kw = {
        "u_s_rel": _warned(s_rel, S_REL_U_FIELDS, DEFAULT_S_REL_U, "photometer s_rel",
                           warnings),
        "u_t_rel": _warned(t_rel, T_REL_U_FIELDS, DEFAULT_T_REL_U, "sphere T_rel", warnings),
        "u_cal_rel": (_warned(cert, CERT_SPECTRUM_U_FIELDS, DEFAULT_CERT_SPECTRUM_U,
                              "standard lamp's certified spectrum", warnings)
                      if cert_name else 0.0),
        "u_dut_rel": _warned(spectro, SPECTRO_U_FIELDS, DEFAULT_SPECTRO_U,
                             "spectroradiometer (relative)", warnings),
        "u_wavelength_nm": float(_warned(spectro, WAVELENGTH_U_FIELDS, DEFAULT_WAVELENGTH_U_NM,
                                         "spectroradiometer wavelength scale", warnings)),
    }
    for key in ("u_s_rel", "u_t_rel", "u_cal_rel", "u_dut_rel"):
        arr = np.asarray(kw[key], float)
        if arr.ndim == 1 and arr.size != np.asarray(wl).size:  # on the record's own grid
            src = {"u_s_rel": s_rel, "u_t_rel": t_rel, "u_cal_rel": cert,
                   "u_dut_rel": spectro}[key] or {}
            kw[key] = np.interp(wl, src["wavelength_nm"], arr)
    return spectral_mismatch_uncertainty(
        wl, fac["s_dut"], fac["s_cal"], records["photometer_s_rel"]["s_rel"], fac["t_rel"],
        n_basis=basis, trials=trials, seed=_seed(dut, "F"),
        cal_in_dut=not fac.get("spectrum_given", False),
        assumptions=(f"spectral errors smooth over {basis} basis frequencies",), **kw)


def flux_budget(*, i_dut: np.ndarray, i_std: np.ndarray, flux_std: tuple[float, float, str],
                factors_u: Mapping[str, FactorUncertainty], applied: set[str],
                estimates: Mapping[str, float], parameters: Mapping[str, Any],
                relative: Mapping[str, float], warnings: list[str], dut: str,
                f1p: float | None, std_label: str = "i_std",
                flux_std_sources: Mapping[str, float] | None = None) -> FluxUncertaintyBudget:
    """The first-order budget with correlations and omitted-correction biases, and its
    Monte Carlo (GUM S1) beside it."""
    p = parameters
    gain = float(p.get("photometer_gain_u_rel", 0.0005))
    nonlin = float(p.get("photometer_nonlinearity_rel", 0.0002))
    r_dut = photometer_range_a(float(i_dut.mean()))
    r_std = photometer_range_a(float(i_std.mean()))
    a_dut = _mean_u_rel(i_dut)
    a_std = _mean_u_rel(i_std)
    u_dut_rel = math.hypot(a_dut, gain)
    u_std_rel = math.hypot(a_std, gain)
    correlations: dict[tuple[str, str], tuple[float, str]] = {}
    rel = dict(relative)
    if r_dut == r_std and gain > 0:
        correlations[("i_dut", "i_std")] = (
            gain**2 / (u_dut_rel * u_std_rel),
            f"same photometer range ({r_dut:g} A): its gain error cancels in i_DUT/{std_label}")
    elif gain > 0:
        warnings.append(f"i_DUT ({r_dut:g} A range) and {std_label} ({r_std:g} A range) were "
                        "read on different photometer ranges: the range change's gain errors "
                        "do not cancel")
    if nonlin > 0:
        # the readout's deviation from linearity between the two signal levels (rectangular)
        rel["photometer non-linearity"] = nonlin / math.sqrt(3.0)
    sources: dict[str, dict[str, float]] = {
        "i_dut": {"type A": a_dut, f"range gain ({r_dut:g} A)": gain},
        "i_std": {"type A": a_std, f"range gain ({r_std:g} A)": gain},
        "flux_std": (dict(flux_std_sources) if flux_std_sources is not None
                     else {flux_std[2]: flux_std[1] / flux_std[0]}),
    }
    methods = {"i_dut": "mean of readings (type A) + range gain (type B)",
               "i_std": "mean of readings (type A) + range gain (type B)",
               "flux_std": flux_std[2]}
    pairs: dict[str, tuple[float, float]] = {}
    biases: dict[str, float] = {}
    samples: dict[str, np.ndarray] = {}
    for name, fu in factors_u.items():
        extra = float(p.get(f"{name}_u_rel", 0.0) or 0.0)
        # the result's estimate (the fisheye ks comes from the full-resolution pipeline,
        # its Monte Carlo from the run's coarser copy): the relative u and draws carry over
        est = float(estimates[name])
        if name in applied:
            pairs[name] = (est, math.hypot(fu.u_relative, extra) * est)
            sources[name] = dict(fu.sources)
            if extra > 0:
                sources[name][f"{name}_u_rel (typed)"] = extra
            methods[name] = fu.method
            samples[name] = est * fu.samples / fu.value
        else:
            # taken as 1: the bias b = estimate − 1 is left in Φ and added to U; the
            # estimate's own uncertainty stays (the bias is only known to within it)
            pairs[name] = (1.0, fu.u_relative)
            sources[name] = {f"u of the {name} not applied": fu.u_relative}
            methods[name] = f"not applied (taken as 1); u of its estimate: {fu.method}"
            samples[name] = 1.0 + (fu.samples - fu.value) / fu.value
            b = float(estimates[name]) - 1.0
            biases[f"{name} not applied"] = b
    if "F" not in applied and f1p is not None and f1p > 0.03:
        warnings.append(f"F is not applied but the photometer's f1′ is {100 * f1p:.1f} % "
                        "(> 3 %, CIE recommends applying F above it); the spectral mismatch "
                        "enters U as a bias")
    i_dut_u = (float(i_dut.mean()), u_dut_rel * abs(float(i_dut.mean())))
    i_std_u = (float(i_std.mean()), u_std_rel * abs(float(i_std.mean())))
    budget = flux_uncertainty_budget(
        i_dut=i_dut_u, i_std=i_std_u, flux_std_lm=(flux_std[0], flux_std[1]),
        ks=pairs["ks"], alpha_v=pairs["alpha_v"], F=pairs["F"], relative_components=rel,
        correlations=correlations, biases=biases, sources=sources, methods=methods,
        evaluations={"i_dut": "A", "i_std": "A"}, warnings=warnings,
    )
    # the readings' type A part: n − 1 degrees of freedom for the Monte Carlo's t draws
    # (Welch–Satterthwaite for a component whose u is partly type A: ν = (n − 1)·(u/u_A)⁴)
    type_a = {"i_dut": (i_dut.size, a_dut), "i_std": (i_std.size, a_std)}
    comps = []
    for c in budget.components:
        if c.name in type_a and type_a[c.name][1] > 0:
            n, a = type_a[c.name]
            comps.append(dataclasses.replace(c, n_readings=n, dof=int(min(
                (n - 1) * (c.u_relative / a) ** 4, 1e9))))
        else:
            comps.append(c)
    den = sum(c.contribution_lm**4 / c.dof for c in comps
              if c.dof is not None and c.dof > 0 and c.contribution_lm > 0)
    budget = dataclasses.replace(budget, components=tuple(comps),
                                 effective_dof=budget.u_c_lm**4 / den if den > 0 else None)
    trials = int(p.get("monte_carlo_trials", 50_000))
    return monte_carlo_flux(budget, samples, trials=trials, seed=_seed(dut, "mc"))


# --- substitution method ---------------------------------------------------------------------

def factors(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
            standard: str, ks_source: str = "auto") -> dict[str, Any]:
    """ks (3.5), F (3.8) and αv (3.9) of one DUT against the standard lamp."""
    srdf = record(records, "srdf", "ks needs the sphere's SRDF")
    cert = record(records, f"standard_lamp.{standard}", "ks needs I_std")
    d = state.get("duts", {}).get(dut, {}) or {}
    fisheye = d.get("fisheye")
    if fisheye is not None and ks_source in ("auto", "fisheye"):
        ks, source = float(fisheye["ks"]), "fisheye"
    elif ks_source == "fisheye":
        raise StepFailed(f"ks_source = 'fisheye' but no fisheye ks was measured for {dut!r}; "
                         "configure a camera or use ks_source = 'auto'")
    else:
        dist = record(records, f"distribution.{dut}", "ks needs the DUT's intensity "
                      "distribution (goniophotometer record or the fisheye pipeline)")
        ks = spatial_correction(srdf["theta_deg"], srdf["phi_deg"], srdf["srdf"],
                                intensity_on_grid(cert, srdf["theta_deg"], srdf["phi_deg"]),
                                intensity_on_grid(dist, srdf["theta_deg"],
                                                  srdf["phi_deg"]))  # (3.5)
        source = "distribution record"
    s_rel = record(records, "photometer_s_rel", "F needs s_rel")
    t_rel = record(records, "sphere_t_rel", "F needs T_rel")
    wl = np.asarray(s_rel["wavelength_nm"], float)
    given = (state.get("duts", {}).get(dut) or {}).get("relative_spectrum")
    if given is not None:  # a spectrum measured elsewhere (e.g. a goniospectroradiometer)
        s_dut = np.interp(wl, given["wavelength_nm"], given["values"], left=0.0, right=0.0)
    else:
        s_dut = measured_spectrum(state, records, f"dut.{dut}", wl)
    s_cal = np.interp(wl, cert["wavelength_nm"], cert["relative_spectrum"])
    t = np.interp(wl, t_rel["wavelength_nm"], t_rel["t_rel"])
    f = spectral_mismatch(wl, s_dut, s_cal, s_rel["s_rel"], t)  # (3.8)
    ks_inputs: dict[str, Any] = {"theta_deg": srdf["theta_deg"], "phi_deg": srdf["phi_deg"],
                                 "intensity_std": intensity_on_grid(cert, srdf["theta_deg"],
                                                                    srdf["phi_deg"])}
    if source == "fisheye":
        ks_inputs["fisheye"] = fisheye
    else:
        ks_inputs["distribution"] = dist
    aux = state.get("aux", {})
    if standard not in aux or dut not in aux:
        raise StepFailed(f"auxiliary-lamp readings with {standard!r} and with {dut!r} mounted "
                         "are both needed for αv; run the self-absorption steps")
    dark_a = state["dark"]["photometer_a"]
    a_std = dark_corrected(aux[standard]["readings_a"], dark_a)
    a_dut = dark_corrected(aux[dut]["readings_a"], dark_a)
    alpha = self_absorption(a_std, a_dut)  # (3.9)
    u_alpha_rel = math.hypot(_mean_u_rel(a_std), _mean_u_rel(a_dut))
    return {"ks": float(ks), "ks_source": source, "F": float(f), "alpha_v": float(alpha),
            "u_alpha_v_rel": u_alpha_rel, "wavelength_nm": wl, "s_dut": s_dut, "s_cal": s_cal,
            "t_rel": t, "spectrum_given": given is not None, "ks_inputs": ks_inputs,
            "aux_readings": (a_std, a_dut)}


def substitution_result(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                        dut: str, parameters: Mapping[str, Any],
                        corrections: Iterable[str] = ALL_CORRECTIONS) -> dict[str, Any]:
    """The public result of one DUT: Φ = cv·(i_DUT/i_std)·Φ_std (3.3), cv = ks·αv·F
    (3.4), efficacy (2.2), colorimetry and the GUM budget (U at k = 2)."""
    on = set(corrections)
    standard = state["standard"]["lamp"]
    cert = record(records, f"standard_lamp.{standard}", "Φ_std")
    flux_std = float(cert["certified_flux_lm"])
    dark_a = state["dark"]["photometer_a"]
    i_std = dark_corrected(state["standard"]["readings_a"], dark_a)
    d = state["duts"][dut]
    i_dut = dark_corrected(d["readings_a"], dark_a)
    fac = factors(state, records, dut, standard, str(parameters.get("ks_source", "auto")))
    ks = fac["ks"] if "ks" in on else 1.0
    f = fac["F"] if "F" in on else 1.0
    alpha = fac["alpha_v"] if "alpha_v" in on else 1.0
    cv = correction_coefficient(ks, alpha, f)  # (3.4)
    flux = substitution_flux(float(i_dut.mean()), float(i_std.mean()), flux_std, cv)  # (3.3)
    power_w = float(np.mean([s["power_w"] for s in d["supply"]]))
    details, col = dut_details(state, records, dut, flux)
    budget = substitution_budget(state, records, dut, parameters, fac, on, i_dut, i_std)
    if abs(budget.flux_lm - flux) > 1e-9 * flux:
        raise StepFailed("budget and result disagree; report this as a bug")
    out = {
        "dut": dut, "standard_lamp": standard,
        "flux_lm": flux, "efficacy_lm_per_w": float(luminous_efficacy(flux, power_w)),
        "power_w": power_w, "ks": ks, "ks_source": fac["ks_source"], "F": f,
        "alpha_v": alpha, "cv": cv,
        "i_dut_a": float(i_dut.mean()), "i_std_a": float(i_std.mean()),
        "flux_std_lm": flux_std, "cct_k": float(col.cct_k), "duv": float(col.duv),
        "chromaticity_xy": [float(col.x), float(col.y)], "ra": float(col.ra),
        "corrections": sorted(on),
        "uncertainty": {**budget.to_dict(),
                        "shared_with_other_duts": shared_with_other_duts(budget)},
        "flags": [f for f in state.get("flags", []) if f.get("dut") in (None, dut)],
    }
    out.update(details)
    out["correction_sources"] = substitution_sources(state, records, dut, standard,
                                                     fac["ks_source"], on)
    return out


def shared_with_other_duts(budget: FluxUncertaintyBudget) -> dict[str, Any]:
    """The part of u_c(Φ)/Φ every DUT of the run shares: the standard lamp's certified flux,
    its readings' type A part and, across a range change, the standard's range gain — the
    inputs of one calibration of the sphere. Two DUTs a, b of the run are correlated with
    r_ab = s_a·s_b/(u_a·u_b) (s = ``u_relative``, u = each one's ``u_c_relative``); a ratio
    of two DUTs' fluxes does not carry it."""
    parts: dict[str, float] = {"flux_std": budget.component("flux_std").u_relative}
    i_std = budget.component("i_std")
    for name, u in i_std.sources:
        if name == "type A" or (name.startswith("range gain") and not budget.correlations):
            parts[f"i_std: {name}"] = u
    return {"u_relative": math.sqrt(sum(u * u for u in parts.values())),
            "inputs": [{"name": n, "u_relative": u} for n, u in parts.items()]}


def substitution_budget(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                        dut: str, parameters: Mapping[str, Any], fac: Mapping[str, Any],
                        on: set[str], i_dut: np.ndarray, i_std: np.ndarray
                        ) -> FluxUncertaintyBudget:
    """Every component of (3.3)/(3.4) from its own data (module ``uncertainty_inputs``)."""
    warnings: list[str] = []
    standard = state["standard"]["lamp"]
    cert_name = f"standard_lamp.{standard}"
    cert = record(records, cert_name, "Φ_std")
    flux_std = float(cert["certified_flux_lm"])
    u_std_rel, how = certificate_u_rel(cert, parameters, warnings)
    k_map = np.asarray(records["srdf"]["srdf"], float)
    ks_u = ks_component(fac, records, dut, k_map, warnings, cert_name=cert_name)
    f_u = f_component(fac, records, dut, warnings, cert_name=cert_name)
    a_ref, a_dut = fac["aux_readings"]
    drift = float(parameters.get("aux_lamp_drift_rel", 0.0002))
    alpha_u = alpha_v_uncertainty(a_ref, a_dut, drift_rel=drift, seed=_seed(dut, "alpha"))
    rel: dict[str, float] = {}
    stab = (state["duts"][dut].get("stabilisation") or {}).get("final_spread_rel")
    if stab is not None:
        # the residual drift within the window, taken as a rectangular distribution
        rel["stabilisation drift"] = float(stab) / (2 * math.sqrt(3))
    s_rel = records.get("photometer_s_rel") or {}
    f1p = s_rel.get("f1_prime")
    if f1p is None and "s_rel" in s_rel:
        f1p = float(f1_prime(s_rel["wavelength_nm"], s_rel["s_rel"]))
    return flux_budget(
        i_dut=i_dut, i_std=i_std, flux_std=(flux_std, u_std_rel * flux_std, how),
        factors_u={"ks": ks_u, "F": f_u, "alpha_v": alpha_u}, applied=on,
        estimates={"ks": fac["ks"], "F": fac["F"], "alpha_v": fac["alpha_v"]},
        parameters=parameters, relative=rel, warnings=warnings, dut=dut,
        f1p=None if f1p is None else float(f1p))


def calibration_constant(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]]
                         ) -> dict[str, Any]:
    """The sphere's calibration constant k = Φ_std / i_std (lm/A) with its uncertainty."""
    standard = state["standard"]["lamp"]
    cert = record(records, f"standard_lamp.{standard}", "Φ_std")
    i_std = dark_corrected(state["standard"]["readings_a"], state["dark"]["photometer_a"])
    k = float(cert["certified_flux_lm"]) / float(i_std.mean())
    u_rel = math.hypot(_mean_u_rel(i_std), float(cert.get("expanded_uncertainty_rel", 0.0)) / 2)
    return {"calibration_constant_lm_per_a": k, "u_rel": u_rel, "U_k2_rel": 2 * u_rel}


# --- absolute method -------------------------------------------------------------------------

def reference_illuminance(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]]
                          ) -> dict[str, Any]:
    """Ev at the precision aperture (3.10) from the reference photometer's readings (the
    ``reference_illuminance`` step: head in the aperture plane, and capped for its dark) and
    its certificate's responsivity R (A/lx): Ev = (ī − ī_dark)/R, with the type A uncertainty
    of the two means and R's certified standard uncertainty."""
    m = state.get("reference_illuminance") or {}
    if not m.get("readings_a") or not m.get("dark_a"):
        raise StepFailed("Ev was not measured: put a 'reference_illuminance' step (the reference "
                         "photometer at the precision aperture, the source lit) before "
                         "'compute_absolute'")
    cert = record(records, "reference_photometer", "Ev needs the reference photometer's "
                  "certificate (its responsivity in A/lx and s_rel)")
    light = np.asarray(m["readings_a"], float)
    dark = np.asarray(m["dark_a"], float)
    signal = float(light.mean() - dark.mean())
    if not signal > 0:
        raise StepFailed(f"the reference photometer read no light at the aperture ({signal:.3g} "
                         "A over its dark): is the head in the beam and the source lit?")
    u_a = math.hypot(float(light.std(ddof=1)) / math.sqrt(light.size),
                     float(dark.std(ddof=1)) / math.sqrt(dark.size))
    r = float(cert["responsivity_a_per_lx"])
    u_r = cert.get("u_responsivity_rel")
    return {"illuminance_lx": signal / r, "signal_a": signal, "u_type_a_rel": u_a / signal,
            "n": int(light.size), "n_dark": int(dark.size),
            "u_responsivity_rel": None if u_r is None else float(u_r),
            "instrument": m.get("instrument"), "calibration_source": cert.get(
                "calibration_source", "CIE illuminant A")}


def reference_mismatch(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                       warnings: list[str], seed: int) -> FactorUncertainty:
    """F_ref (3.8) of the reference source against the reference photometer, as (3.11) divides
    by it: (3.8) with the head's calibration illuminant (CIE A) in the place of S_DUT and the
    reference source's measured spectrum (:func:`measured_source_spectrum`) in that of S_cal,
    the head's s_rel and no sphere (T = 1) — the head's reading per true lux of the source,
    relative to illuminant A.  Its u by Monte Carlo over smooth errors of the head's s_rel and
    of the measured spectrum (the spectroradiometer's and T_rel's)."""
    head = record(records, "reference_photometer", "F_ref needs the reference photometer's "
                  "s_rel")
    wl = np.asarray(head["wavelength_nm"], float)
    s_src = measured_source_spectrum(state, records, wl)
    spectro = spectrometer_certificate(records)
    t_rel = records.get("sphere_t_rel")
    u_s = _warned(head, S_REL_U_FIELDS, DEFAULT_S_REL_U, "reference photometer s_rel",
                  warnings)
    u_spec = _warned(spectro, SPECTRO_U_FIELDS, DEFAULT_SPECTRO_U,
                     "spectroradiometer (relative), reference source spectrum", warnings)
    u_t = _warned(t_rel, T_REL_U_FIELDS, DEFAULT_T_REL_U, "sphere T_rel (reference source "
                  "spectrum)", warnings)
    arrays = []
    for u, rec in ((u_s, head), (u_spec, spectro), (u_t, t_rel)):
        arr = np.asarray(u, float)
        if arr.ndim == 1 and arr.size != wl.size:
            arr = np.interp(wl, (rec or {})["wavelength_nm"], arr)
        arrays.append(arr)
    return spectral_mismatch_uncertainty(
        wl, illuminant_a(wl), s_src, head["s_rel"], None, u_s_rel=arrays[0],
        u_cal_rel=np.hypot(arrays[1], arrays[2]), u_dut_rel=0.0, cal_in_dut=False,
        n_basis=SPECTRAL_ERROR_BASIS, trials=2000, seed=seed,
        assumptions=(f"spectral errors smooth over {SPECTRAL_ERROR_BASIS} basis frequencies",
                     "the head's calibration source is CIE illuminant A"))


def external_aperture(records: Mapping[str, dict[str, Any]], warnings: list[str]
                      ) -> dict[str, float]:
    """A, ka and β with their standard uncertainties from the ``external_aperture`` record."""
    rec = record(records, "external_aperture", "Φ_ref = Ev·A needs the aperture's area, and "
                 "cv (3.11) its ka and β")
    out = {}
    for key in ("area_m2", "ka", "beta"):
        value = rec.get(key)
        if value is None:
            raise CalibrationMissing(f"the external_aperture record has no {key!r}; store the "
                                     "aperture's certified area and the characterised ka, β")
        out[key] = float(value)
        u = rec.get(f"u_{key}")
        if u is None:
            warnings.append(f"external_aperture: the record carries no u_{key}; 0 assumed "
                            "(store the certificate's / characterisation's uncertainty)")
        out[f"u_{key}"] = float(u or 0.0)
    return out


def absolute_result(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
                    parameters: Mapping[str, Any]) -> dict[str, Any]:
    """Φ_DUT = cv·(i_DUT/i_ref)·Φ_ref with Φ_ref = Ev·A (3.10), cv (3.11), ks (3.12), αv (3.13).

    Ev is measured (the reference photometer at the aperture, :func:`reference_illuminance`),
    A, ka and β come from the ``external_aperture`` record, F_ref and F_DUT by (3.8) from the
    reference source's spectrum measured with the spectroradiometer."""
    p = parameters
    warnings: list[str] = []
    ev = reference_illuminance(state, records)
    aperture = external_aperture(records, warnings)
    flux_ref = reference_flux(ev["illuminance_lx"], aperture["area_m2"])  # (3.10)
    srdf = record(records, "srdf", "ks needs the SRDF")
    theta = np.asarray(srdf["theta_deg"])
    phi = np.asarray(srdf["phi_deg"])
    k_map = np.asarray(srdf["srdf"])
    hit = (float(p["first_hit_theta_deg"]), float(p["first_hit_phi_deg"]))
    k_point = srdf_at(theta, phi, k_map, *hit)
    hit_radius = first_hit_radius_deg(p)
    u_hit_radius = 0.0
    k_ext_records: list[str] = []
    if hit_radius is None:  # the default: the footprint the set-up's geometry gives
        footprint = beam_footprint(records, hit, warnings)
        hit_radius, u_hit_radius = footprint if footprint is not None else (0.0, 0.0)
        if footprint is not None:
            k_ext_records = ["external_aperture", "sphere_geometry"]
    k_ext = srdf_cap_mean(theta, phi, k_map, *hit, hit_radius) if hit_radius > 0 else k_point
    ks_source = str(p.get("ks_source", "auto"))
    fisheye = (state.get("duts", {}).get(dut) or {}).get("fisheye") or {}
    if "ks_absolute" in fisheye and ks_source in ("auto", "fisheye"):
        # (3.12) on the fisheye-measured distribution; ks ∝ K_ext, so the step's K_ext
        # (its own, else the point value at the first hit) gives way to the area's mean
        ks = float(fisheye["ks_absolute"]) * k_ext / float(fisheye.get("srdf_ext", k_point))
    elif ks_source == "fisheye":
        raise StepFailed(f"ks_source = 'fisheye' but no fisheye distribution was measured for "
                         f"{dut!r}; configure a camera or use ks_source = 'auto'")
    else:
        dist = record(records, f"distribution.{dut}", "ks needs the DUT's distribution "
                      "(goniophotometer record or the fisheye pipeline)")
        ks = spatial_correction_absolute(theta, phi, k_map, k_ext,
                                         intensity_on_grid(dist, theta, phi))  # (3.12)
    dark_a = state["dark"]["photometer_a"]
    aux = state["aux"]
    a_empty = dark_corrected(aux["empty"]["readings_a"], dark_a)
    a_dut = dark_corrected(aux[dut]["readings_a"], dark_a)
    alpha = self_absorption(a_empty, a_dut)  # (3.13)
    s_rel = record(records, "photometer_s_rel", "F needs s_rel")
    t_rel = record(records, "sphere_t_rel", "F needs T_rel")
    wl = np.asarray(s_rel["wavelength_nm"], float)
    s_dut = measured_spectrum(state, records, f"dut.{dut}", wl)
    s_ref = calibration_spectrum(state, records, wl)
    t = np.interp(wl, t_rel["wavelength_nm"], t_rel["t_rel"])
    f_dut = float(spectral_mismatch(wl, s_dut, s_ref, s_rel["s_rel"], t))  # (3.8)
    ka, beta = aperture["ka"], aperture["beta"]
    f_ref_u = reference_mismatch(state, records, warnings, _seed(dut, "F_ref"))
    f_ref = float(f_ref_u.value)
    cv = absolute_correction_coefficient(ks, ka, alpha, f_dut, beta, f_ref)  # (3.11)
    i_ref = dark_corrected(state["reference"]["readings_a"], dark_a)
    i_dut = dark_corrected(state["duts"][dut]["readings_a"], dark_a)
    flux = substitution_flux(float(i_dut.mean()), float(i_ref.mean()), flux_ref, cv)
    fac = {"ks_inputs": {"theta_deg": theta, "phi_deg": phi},
           "wavelength_nm": wl, "s_dut": s_dut, "s_cal": s_ref, "t_rel": t}
    if "ks_absolute" in fisheye and ks_source in ("auto", "fisheye"):
        fac["ks_inputs"]["fisheye"] = fisheye
    else:
        fac["ks_inputs"]["distribution"] = dist
    cal = state.get("calibration_source") or {}
    cal_cert = (None if cal.get("kind") in ("planck", "measured")
                else f"standard_lamp.{cal.get('lamp')}")
    ks_u = ks_component(fac, records, dut, k_map, warnings, srdf_ext=k_ext, ext_area={
        "theta_deg": hit[0], "phi_deg": hit[1], "radius_deg": hit_radius,
        "u_radius_deg": u_hit_radius})
    f_u = f_component(fac, records, dut, warnings, cert_name=cal_cert)
    alpha_u = alpha_v_uncertainty(a_empty, a_dut,
                                  drift_rel=float(p.get("aux_lamp_drift_rel", 0.0002)),
                                  seed=_seed(dut, "alpha"))
    s_rel_rec = records.get("photometer_s_rel") or {}
    f1p = s_rel_rec.get("f1_prime")
    u_r = ev["u_responsivity_rel"]
    if u_r is None:
        u_r = 0.0
        warnings.append("reference_photometer: the certificate states no u_responsivity_rel; "
                        "0 assumed (store the calibration's uncertainty)")
    ev_sources = {f"Ev type A ({ev['n']} readings, {ev['n_dark']} dark, "
                  f"{ev['instrument']})": ev["u_type_a_rel"],
                  "Ev: reference photometer responsivity (certificate)": u_r}
    u_ev_rel = math.hypot(ev["u_type_a_rel"], u_r)
    budget = flux_budget(
        i_dut=i_dut, i_std=i_ref,
        flux_std=(flux_ref, u_ev_rel * flux_ref,
                  "Ev (3.10): reference photometer readings and certificate"),
        factors_u={"ks": ks_u, "F": f_u, "alpha_v": alpha_u}, applied=set(ALL_CORRECTIONS),
        estimates={"ks": ks, "F": f_dut, "alpha_v": alpha}, parameters=p,
        relative={"A (aperture certificate)": aperture["u_area_m2"] / aperture["area_m2"],
                  "ka (external_aperture record)": aperture["u_ka"] / ka,
                  "β (external_aperture record)": aperture["u_beta"] / beta,
                  "F_ref (3.8, reference photometer)": f_ref_u.u_relative},
        warnings=warnings, dut=dut, f1p=None if f1p is None else float(f1p),
        std_label="i_ref", flux_std_sources=ev_sources)
    power_w = float(np.mean([s["power_w"] for s in state["duts"][dut]["supply"]]))
    details, col = dut_details(state, records, dut, flux)
    out = {
        "dut": dut, "method": "absolute", "flux_lm": flux, "flux_ref_lm": flux_ref,
        "reference_illuminance_lx": ev["illuminance_lx"],
        "aperture_area_m2": aperture["area_m2"],
        "efficacy_lm_per_w": float(luminous_efficacy(flux, power_w)), "power_w": power_w,
        "ks": float(ks), "alpha_v": float(alpha), "F": f_dut, "F_ref": f_ref, "ka": ka,
        "beta": beta, "srdf_ext": k_ext, "srdf_ext_point": k_point,
        "first_hit_radius_deg": hit_radius, "first_hit_radius_u_deg": u_hit_radius,
        "cv": float(cv), "cct_k": float(col.cct_k),
        "uncertainty": budget.to_dict(),
    }
    out.update({"duv": float(col.duv), "chromaticity_xy": [float(col.x), float(col.y)],
                "ra": float(col.ra)})
    out.update(details)
    ks_method = "fisheye" if ("ks_absolute" in fisheye and ks_source in ("auto", "fisheye")
                              ) else "distribution record"
    out["ks_source"] = ks_method  # as the substitution's result names it
    out["correction_sources"] = absolute_sources(state, records, dut, ks_method,
                                                 k_ext_records)
    return out


# --- what a DUT's result carries besides Φ ---------------------------------------------------

def calibrated_spectrum(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                        dut: str, flux_lm: float) -> dict[str, Any]:
    """The DUT's spectral radiant flux Φe(λ) in W/nm on 1 nm (``SPECTRUM_GRID_NM``).

    The spectroradiometer is calibrated against the calibration source's *relative* spectrum
    (``measured_spectrum``), so the DUT's spectrum is relative too; it is scaled so that
    Km·∫V(λ)·Φe(λ) dλ (2.1) equals the reported ``flux_lm`` — its absolute level is the
    photometer's (the substitution or absolute result), its shape the spectroradiometer's.
    Outside the measured (and calibrated) range the values are 0.
    """
    grid = SPECTRUM_GRID_NM
    given = (state.get("duts", {}).get(dut) or {}).get("relative_spectrum")
    if given is not None:  # a spectrum measured elsewhere (e.g. a goniospectroradiometer)
        rel = np.interp(grid, given["wavelength_nm"], given["values"], left=0.0, right=0.0)
        source = f"duts.{dut}.relative_spectrum"
    else:
        rel = measured_spectrum(state, records, f"dut.{dut}", grid)
        source = f"spectra.dut.{dut}"
    rel_lm = float(luminous_flux(grid, rel))
    if not rel_lm > 0:
        raise StepFailed(f"the spectrum of {dut!r} has no light inside V(λ); check the "
                         "spectrometer's dark and calibration spectra and measure it again")
    scale = float(flux_lm) / rel_lm
    return {
        "wavelength_nm": grid.tolist(), "values": (rel * scale).tolist(), "unit": "W/nm",
        "absolute_scale": "scaled_to_flux_lm",
        "scaling": "relative spectrum scaled so that Km·∫V(λ)·Φe(λ)dλ (2.1) = flux_lm",
        "km_lm_per_w": KM_LM_PER_W, "scale_factor": scale, "source": source,
    }


def electrical(supply: Iterable[Mapping[str, float]]) -> dict[str, Any]:
    """Mean supply readbacks (V, I, P = V·I per readback) and the readbacks themselves; a
    mean is None when a readback lacks that quantity (a state written by hand, e.g. the
    math-path tests, may carry only the power)."""
    keys = ("voltage_v", "current_a", "power_w")
    rows = [{k: float(r[k]) for k in keys if r.get(k) is not None} for r in supply]

    def mean(key: str) -> float | None:
        values = [r[key] for r in rows if key in r]
        return float(np.mean(values)) if values and len(values) == len(rows) else None

    return {"voltage_v": mean("voltage_v"), "current_a": mean("current_a"),
            "supply_readbacks": rows}


def tm30_dict(col: Colorimetry) -> dict[str, Any]:
    t = col.tm30
    return {"method": TM30_METHOD, "rf": t.rf, "rg": t.rg, "rf_hj": list(t.rf_hj),
            "rcs_hj": list(t.rcs_hj), "rhs_hj": list(t.rhs_hj), "cct_k": t.cct_k}


def dut_details(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
                flux_lm: float) -> tuple[dict[str, Any], Colorimetry]:
    """The result fields measured alongside Φ (supply, spectrum, colour, ambient,
    stabilisation) and the colorimetry of the exported spectrum."""
    d = state.get("duts", {}).get(dut) or {}
    spectrum = calibrated_spectrum(state, records, dut, flux_lm)
    col = colorimetry(spectrum["wavelength_nm"], spectrum["values"])
    out: dict[str, Any] = electrical(d["supply"]) if d.get("supply") else {}
    out.update({
        "chromaticity_uv_prime": [float(col.u_prime), float(col.v_prime)],
        "r9": float(col.r9),
        "ri": {f"R{i}": float(v) for i, v in sorted(col.ri.items())},
        "tm30": tm30_dict(col),
        "spectral_radiant_flux": spectrum,
        "ambient_temperature_c": (None if d.get("ambient_c") is None
                                  else float(d["ambient_c"])),
        "stabilisation": d.get("stabilisation"),
    })
    return out, col


def _records_used(records: Mapping[str, dict[str, Any]], names: Iterable[str]
                  ) -> list[dict[str, Any]]:
    """Which calibration records a correction used, with whatever identifies them."""
    out = []
    for name in names:
        rec = records.get(name)
        if rec is None:
            continue
        entry: dict[str, Any] = {"record": name, "kind": rec.get("kind")}
        for key in ("id", "payload_sha256", "valid_from", "valid_until", "provenance"):
            if key in rec:
                entry[key] = rec[key]
        out.append(entry)
    return out


def _measurement(state: Mapping[str, Any], key: str) -> dict[str, Any]:
    """A measurement of this run by its state key, with its lab time when it has one
    (``spectra.NAME``: the spectrum stored under ``state['spectra']['NAME']``)."""
    node: Any = state
    if key.startswith("spectra."):
        node = (state.get("spectra") or {}).get(key.removeprefix("spectra."))
    else:
        for part in key.split("."):
            node = node.get(part) if isinstance(node, Mapping) else None
    out: dict[str, Any] = {"state_key": key}
    if isinstance(node, Mapping):
        for k in ("lab_time_s", "integration_time_us", "scans"):
            if k in node:
                out[k] = node[k]
    return out


def _spectrum_measurements(state: Mapping[str, Any], dut: str) -> list[dict[str, Any]]:
    if (state.get("duts", {}).get(dut) or {}).get("relative_spectrum") is not None:
        return [_measurement(state, f"duts.{dut}.relative_spectrum")]
    return [{**_measurement(state, "dark.spectrum"), "kind": "dark spectrum"},
            {**_measurement(state, "spectra.calibration"),
             "kind": "calibration-source spectrum"},
            {**_measurement(state, f"spectra.dut.{dut}"), "kind": "DUT spectrum"}]


def _ks_sources(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]], dut: str,
                method: str, names: list[str]) -> dict[str, Any]:
    if method == "fisheye":
        sha = (state.get("fisheye_reference") or {}).get(dut)
        fisheye = {**_measurement(state, f"duts.{dut}.fisheye"), "kind": "fisheye images"}
        if sha is not None:
            fisheye["reference_image_sha256"] = sha
        dist_sha = ((state.get("duts", {}).get(dut) or {}).get("fisheye") or {}).get(
            "distribution_sha256")
        if dist_sha is not None:
            fisheye["distribution_sha256"] = dist_sha
        names = [n for n in names if not n.startswith("distribution.")] + [
            "camera_intrinsics", "sphere_geometry", "flat_field"]
        return {"method": "fisheye", "records": _records_used(records, names),
                "measurements": [fisheye]}
    return {"method": "distribution record", "records": _records_used(records, names),
            "measurements": []}


def substitution_sources(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                         dut: str, standard: str, ks_method: str, on: Iterable[str]
                         ) -> dict[str, Any]:
    """Per correction (and Φ_std) the records and this run's measurements it came from."""
    applied = set(on)
    cert = f"standard_lamp.{standard}"
    ks = _ks_sources(state, records, dut, ks_method, ["srdf", cert, f"distribution.{dut}"])
    return {
        "flux_std": {"applied": True, "records": _records_used(records, [cert]),
                     "measurements": [_measurement(state, "standard")]},
        "ks": {"applied": "ks" in applied, **ks},
        "F": {"applied": "F" in applied,
              "records": _records_used(records, ["photometer_s_rel", "sphere_t_rel", cert]),
              "measurements": _spectrum_measurements(state, dut)},
        "alpha_v": {"applied": "alpha_v" in applied, "records": [],
                    "measurements": [_measurement(state, f"aux.{standard}"),
                                     _measurement(state, f"aux.{dut}")]},
    }


def absolute_sources(state: Mapping[str, Any], records: Mapping[str, dict[str, Any]],
                     dut: str, ks_method: str, k_ext_records: Iterable[str] = ()
                     ) -> dict[str, Any]:
    """Per correction (and Φ_ref) the records and this run's measurements it came from;
    ``k_ext_records`` the records K_ext's first-reflection area was sized from."""
    ks = _ks_sources(state, records, dut, ks_method, ["srdf", f"distribution.{dut}"])
    named = {r["record"] for r in ks["records"]}
    ks["records"] += _records_used(records, [n for n in k_ext_records if n not in named])
    cal = state.get("calibration_source") or {}
    ref_records = ([] if cal.get("kind") in ("planck", "measured")
                   else [f"standard_lamp.{cal.get('lamp')}"])
    if cal.get("kind") == "measured":
        ref_records = _spectrometer_record_names(records)
    source_spectrum = [{**_measurement(state, "dark.spectrum"), "kind": "dark spectrum"},
                       {**_measurement(state, "spectra.calibration"),
                        "kind": "reference source spectrum"}]
    return {
        "flux_ref": {"applied": True,
                     "records": _records_used(records, ["reference_photometer",
                                                        "external_aperture"]),
                     "measurements": [_measurement(state, "reference_illuminance")]},
        "i_ref": {"applied": True, "measurements": [_measurement(state, "reference")]},
        "ka_beta": {"applied": True, "records": _records_used(records, ["external_aperture"])},
        "F_ref": {"applied": True,
                  "records": _records_used(records, ["reference_photometer", "sphere_t_rel",
                                                     *_spectrometer_record_names(records)]),
                  "measurements": source_spectrum},
        "ks": {"applied": True, **ks},
        "F": {"applied": True,
              "records": _records_used(records, ["photometer_s_rel", "sphere_t_rel",
                                                 *ref_records]),
              "calibration_source": dict(cal),
              "measurements": _spectrum_measurements(state, dut)},
        "alpha_v": {"applied": True, "records": [],
                    "measurements": [_measurement(state, "aux.empty"),
                                     _measurement(state, f"aux.{dut}")]},
    }


def _spectrometer_record_names(records: Mapping[str, dict[str, Any]]) -> list[str]:
    return sorted(k for k, r in records.items() if isinstance(r, Mapping) and (
        r.get("kind") == "spectrometer_certificate" or k.startswith("spectrometer_certificate.")))


def srdf_at(theta_deg: np.ndarray, phi_deg: np.ndarray, srdf: np.ndarray, theta: float,
            phi: float) -> float:
    """Bilinear SRDF value at one direction (φ periodic)."""
    from scipy.interpolate import RegularGridInterpolator

    ph = np.asarray(phi_deg, float)
    k = np.asarray(srdf, float)
    if ph[-1] - ph[0] < 360.0 - 1e-9:  # close the period for interpolation
        ph = np.append(ph, ph[0] + 360.0)
        k = np.concatenate([k, k[:, :1]], axis=1)
    interp = RegularGridInterpolator((np.asarray(theta_deg, float), ph), k)
    return float(interp([[theta, (phi - ph[0]) % 360.0 + ph[0]]])[0])


def srdf_cap_mean(theta_deg: np.ndarray, phi_deg: np.ndarray, srdf: np.ndarray, theta: float,
                  phi: float, radius_deg: float) -> float:
    """The SRDF's mean over a cap of ``radius_deg`` about one direction, each cell weighted by
    its solid angle (sin θ): K_ext of (3.12) over the reference beam's first-reflection area.
    A cap narrower than the record's grid holds no cell centre: the bilinear value there."""
    th = np.radians(np.asarray(theta_deg, float))[:, None]
    ph = np.radians(np.asarray(phi_deg, float))[None, :]
    t0, p0 = math.radians(float(theta)), math.radians(float(phi))
    cos_d = (np.cos(th) * math.cos(t0) + np.sin(th) * math.sin(t0) * np.cos(ph - p0))
    inside = cos_d >= math.cos(math.radians(float(radius_deg)))
    k = np.asarray(srdf, float)
    # a φ column repeated at 360° would count its cells twice
    if np.isclose(float(np.ptp(np.asarray(phi_deg, float))), 360.0):
        inside[:, -1] = False
    w = np.broadcast_to(np.sin(th), k.shape) * inside
    if float(w.sum()) <= 0.0:
        return srdf_at(theta_deg, phi_deg, srdf, theta, phi)
    return float((k * w).sum() / w.sum())


def first_hit_radius_deg(parameters: Mapping[str, Any]) -> float | None:
    """The angular radius, seen from the sphere's centre, of the reference beam's
    first-reflection area as the run asks for it (``first_hit_radius_deg``): None for the
    default (any value < 0, or none given), the footprint the set-up's geometry gives
    (:func:`beam_footprint`); 0 a pencil beam, the SRDF at the first hit; > 0 that radius."""
    value = parameters.get("first_hit_radius_deg")
    radius = -1.0 if value is None else float(value)
    if radius < 0.0:
        return None
    if not radius < 90.0:
        raise StepFailed(f"first_hit_radius_deg = {radius:g}: give the beam footprint's "
                         "angular radius in degrees, 0 ≤ r < 90 (0 = a pencil beam; < 0, the "
                         "default: from the external_aperture record's geometry)")
    return radius


def footprint_radius_deg(sphere_radius_m: float, port: tuple[float, float],
                         hit: tuple[float, float], aperture_radius_m: float,
                         beam_half_angle_deg: float) -> float:
    """The angular radius (from the sphere's centre) of the cap with the area of the external
    beam's first-reflection footprint.  The beam leaves the precision aperture (radius a, in
    the port) diverging by the half-angle α and crosses the chord L = 2R·sin(Δ/2) to the
    first hit, Δ the angle between port and hit seen from the centre; its cross-section there
    has the radius r = a + L·tan α, and it meets the wall at the incidence i = 90° − Δ/2, so
    the footprint is an ellipse of area π·r²/cos i.  The cap of that area:
    sin(ρ/2) = r / (2R·√(sin(Δ/2)))."""
    rs = float(sphere_radius_m)
    cos_delta = float(np.clip(_unit(*port) @ _unit(*hit), -1.0, 1.0))
    half = 0.5 * math.acos(cos_delta)
    if not half > 1e-6:
        raise StepFailed("the external beam's port and first hit coincide; give the port's "
                         "position (port_theta_deg, port_phi_deg) on the external_aperture "
                         "record")
    chord = 2.0 * rs * math.sin(half)
    r = float(aperture_radius_m) + chord * math.tan(math.radians(float(beam_half_angle_deg)))
    s = r / (2.0 * rs * math.sqrt(math.sin(half)))
    if not s < 1.0:
        raise StepFailed(f"the external beam's footprint (radius {r:.3g} m) is larger than "
                         f"the {rs:g} m sphere; check the external_aperture record's geometry")
    return math.degrees(2.0 * math.asin(s))


def _unit(theta_deg: float, phi_deg: float) -> np.ndarray:
    t, f = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(f), math.sin(t) * math.sin(f), math.cos(t)])


FOOTPRINT_FIELDS = ("port_theta_deg", "port_phi_deg")
DEFAULT_FOOTPRINT_U_REL = 0.1  # the footprint's size when the record states no u of it


def beam_footprint(records: Mapping[str, dict[str, Any]], hit: tuple[float, float],
                   warnings: list[str]) -> tuple[float, float] | None:
    """The external beam's first-reflection area from what the lab has on record: the
    ``external_aperture`` record's aperture area (a circle of radius a), its port
    (``port_theta_deg``, ``port_phi_deg``) and the beam's divergence (``beam_half_angle_deg``,
    or the lamp's distance behind the aperture ``source_distance_m``: tan α = a/D), the
    ``sphere_geometry`` record's radius; (radius, u(radius)) in degrees by
    :func:`footprint_radius_deg`.  u from the record's ``u_source_distance_m`` /
    ``u_beam_half_angle_deg`` and ``u_area_m2``, and the lamp's size (``source_radius_m``, a
    penumbra of half-width s·L/D about the edge, rectangular).  None (with a warning) when
    the records lack the geometry: K_ext is then the point value."""
    ap = records.get("external_aperture") or {}
    geometry = records.get("sphere_geometry") or {}
    missing = [k for k in FOOTPRINT_FIELDS if ap.get(k) is None]
    if ap.get("beam_half_angle_deg") is None and ap.get("source_distance_m") is None:
        missing.append("source_distance_m (or beam_half_angle_deg)")
    if ap.get("area_m2") is None:
        missing.append("area_m2")
    if geometry.get("radius_m") is None:
        missing.append("the sphere_geometry record's radius_m")
    if missing:
        warnings.append("K_ext (3.12): the external_aperture record gives no "
                        + ", ".join(missing) + "; K_ext is the SRDF at the first hit (a pencil "
                        "beam): store the set-up's geometry or give first_hit_radius_deg")
        return None
    rs = float(geometry["radius_m"])
    port = (float(ap["port_theta_deg"]), float(ap["port_phi_deg"]))
    area = float(ap["area_m2"])
    a = math.sqrt(area / math.pi)
    u_a = a * float(ap.get("u_area_m2") or 0.0) / (2.0 * area)
    distance = None
    if ap.get("beam_half_angle_deg") is not None:
        alpha = float(ap["beam_half_angle_deg"])
        u_alpha = ap.get("u_beam_half_angle_deg")

        def rho(a_: float, alpha_: float) -> float:
            return footprint_radius_deg(rs, port, hit, a_, alpha_)
    else:
        distance = float(ap["source_distance_m"])
        if not distance > 0:
            raise StepFailed(f"external_aperture: source_distance_m = {distance:g}; give the "
                             "lamp's distance behind the precision aperture in metres (> 0)")
        alpha = math.degrees(math.atan(a / distance))
        u_d = ap.get("u_source_distance_m")
        # α = atan(a/D): u(α) from u(D); a larger aperture widens α too (below)
        u_alpha = None if u_d is None else math.degrees(a * float(u_d) / (distance**2 + a * a))

        def rho(a_: float, alpha_: float) -> float:
            return footprint_radius_deg(rs, port, hit, a_, alpha_ + math.degrees(
                math.atan(a_ / distance)) - alpha)
    radius = rho(a, alpha)
    parts = []
    if u_alpha is None:
        warnings.append("external_aperture: the record states no u of the beam's divergence "
                        "(u_source_distance_m or u_beam_half_angle_deg); the footprint's "
                        f"radius taken to {DEFAULT_FOOTPRINT_U_REL:.0%}")
        parts.append(DEFAULT_FOOTPRINT_U_REL * radius)
    elif float(u_alpha) > 0:
        d = float(u_alpha)
        lo = max(alpha - d, 0.0)
        parts.append((rho(a, alpha + d) - rho(a, lo)) / (alpha + d - lo) * d)
    if u_a > 0:
        parts.append((rho(a + u_a, alpha) - rho(a - u_a, alpha)) / 2.0)
    source_radius = float(ap.get("source_radius_m") or 0.0)
    if source_radius > 0 and distance is not None:
        # a lamp of radius s blurs the footprint's edge by ±s·L/D (a penumbra) about the
        # point-lamp edge the closed form takes: that spread of r, rectangular
        half = 0.5 * math.acos(float(np.clip(_unit(*port) @ _unit(*hit), -1.0, 1.0)))
        w = source_radius * 2.0 * rs * math.sin(half) / distance
        parts.append(footprint_radius_deg(rs, port, hit, a + w / math.sqrt(3.0), alpha)
                     - footprint_radius_deg(rs, port, hit, a, alpha))
    return radius, float(math.hypot(*parts)) if parts else 0.0


def srdf_ext_uncertainty(theta_deg: np.ndarray, phi_deg: np.ndarray, srdf: np.ndarray,
                         u_srdf: Any, resolution_deg: float, theta: float, phi: float,
                         radius_deg: float, u_radius_deg: float = 0.0) -> float:
    """u(K_ext) for (3.12): the SRDF's per-cell uncertainty over the first-reflection cap
    (its solid-angle mean, averaged down over the scan cells of ``resolution_deg`` the cap
    holds: their errors are independent), or at the point for a pencil beam; plus the
    footprint size's, |∂K_ext/∂ρ|·u(ρ) by a difference over ±max(u(ρ), one grid step)."""
    u_map = np.broadcast_to(np.asarray(u_srdf, float), np.shape(srdf))
    if radius_deg > 0:
        u_cells = srdf_cap_mean(theta_deg, phi_deg, u_map, theta, phi, radius_deg)
        cap_sr = 2.0 * math.pi * (1.0 - math.cos(math.radians(radius_deg)))
        blocks = cap_sr / math.radians(max(float(resolution_deg), 1e-6)) ** 2
        u_cells /= math.sqrt(max(blocks, 1.0))
    else:
        u_cells = srdf_at(theta_deg, phi_deg, u_map, theta, phi)
    u_size = 0.0
    if u_radius_deg > 0:
        step = float(np.max(np.abs(np.diff(np.asarray(theta_deg, float)))))
        d = max(float(u_radius_deg), step)
        lo, hi = max(radius_deg - d, 0.0), radius_deg + d

        def k(r: float) -> float:
            return (srdf_cap_mean(theta_deg, phi_deg, srdf, theta, phi, r) if r > 0
                    else srdf_at(theta_deg, phi_deg, srdf, theta, phi))

        u_size = abs(k(hi) - k(lo)) / (hi - lo) * float(u_radius_deg)
    return float(math.hypot(u_cells, u_size))
