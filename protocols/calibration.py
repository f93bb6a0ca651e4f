"""Calibration protocols' steps: the sphere's SRDF measured with a beam lamp on the rotation
stage (§3.2), the sphere's relative spectral throughput from the standard lamp's certified
spectrum.  Each step writes its record into the run's calibrations, which the sequencer stores
when the run completes (docs/calibrations.md, "Records runs produce").

The reductions are pure functions (``reduce_srdf_scan``, ``reduce_t_rel``) of what the steps
journal, so a test or a recompute can run them on the stored readings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from spherelab.photometry import spectroradiometry as sr
from spherelab.photometry.sphere import angular_map_problems, flux_from_intensity

from . import compute
from .context import CalibrationMissing, StepContext, StepFailed
from .steps import REQUIRED as REQUIRED_LAMP
from .steps import slot, spectrum, step

# --- SRDF scan (§3.2) ------------------------------------------------------------------------


def scan_grid(theta_step_deg: float, phi_step_deg: float, theta_min_deg: float = 0.0,
              theta_max_deg: float = 180.0) -> list[tuple[float, float]]:
    """The scan's directions, row by row in θ, serpentine in φ (short moves); one point at a
    pole (every φ is the same wall point there)."""
    if not (0 < theta_step_deg <= 90 and 180.0 / theta_step_deg == round(180.0 / theta_step_deg)):
        raise StepFailed(f"theta_step_deg={theta_step_deg!r} must divide 180° (e.g. 5, 10)")
    if not (0 < phi_step_deg <= 90 and 360.0 / phi_step_deg == round(360.0 / phi_step_deg)):
        raise StepFailed(f"phi_step_deg={phi_step_deg!r} must divide 360° (e.g. 5, 10)")
    thetas = np.linspace(0.0, 180.0, round(180.0 / theta_step_deg) + 1)
    thetas = thetas[(thetas >= theta_min_deg - 1e-9) & (thetas <= theta_max_deg + 1e-9)]
    phis = np.arange(round(360.0 / phi_step_deg)) * phi_step_deg
    out: list[tuple[float, float]] = []
    for i, th in enumerate(thetas):
        if th in (0.0, 180.0):
            out.append((float(th), 0.0))
            continue
        row = phis if i % 2 == 0 else phis[::-1]
        out += [(float(th), float(p)) for p in row]
    return out


def _srdf_estimate(p: dict[str, Any]) -> float:
    n = len(scan_grid(float(p["theta_step_deg"]), float(p["phi_step_deg"])))
    per_point = 0.6 + float(p["settle_s"]) + 0.05 * float(p["n"])  # move + settle + burst
    monitors = n / max(int(p["monitor_every"]), 1) + 2
    return n * per_point + monitors * (4.0 + float(p["settle_s"]) + 0.05 * float(p["n"]))


def _move(ctx: StepContext, stage: Any, axes: tuple[str, str], theta: float, phi: float,
          timeout_s: float) -> tuple[float, float]:
    stage.move_to(axes[0], theta)
    stage.move_to(axes[1], phi)
    stage.wait_idle(None, timeout_s)
    return float(stage.position_deg(axes[0])), float(stage.position_deg(axes[1]))


def _home(ctx: StepContext, stage: Any, axes: tuple[str, str], timeout_s: float) -> None:
    for axis in axes:
        if not stage.state(axis).homed:
            stage.home(axis)
            ctx.record("stage_home", None, kind="note", instrument="stage",
                       extra={"axis": axis})
    stage.wait_idle(None, timeout_s)


@step("srdf_scan", estimate=_srdf_estimate, samples=True, lamp="beam", theta_step_deg=5.0,
      phi_step_deg=5.0, theta_min_deg=0.0, theta_max_deg=180.0, monitor_theta_deg=60.0,
      monitor_phi_deg=60.0, monitor_every=20, n=10, settle_s=0.5, theta_axis="theta",
      phi_axis="phi", move_timeout_s=60.0, record_step_deg=1.0, name="srdf")
def srdf_scan(ctx: StepContext, lamp: str, theta_step_deg: float, phi_step_deg: float,
              theta_min_deg: float, theta_max_deg: float, monitor_theta_deg: float,
              monitor_phi_deg: float, monitor_every: int, n: int, settle_s: float,
              theta_axis: str, phi_axis: str, move_timeout_s: float, record_step_deg: float,
              name: str) -> None:
    """Scan the beam lamp on the rotation stage over θ, φ (§3.2): at every grid point a
    photometer burst; every ``monitor_every`` points (and first and last) a burst at the
    monitor direction, whose drift divides the points read between; dark-corrected with the
    run's dark reading, normalised to a sinθ-weighted mean of 1, with a standard uncertainty
    per cell; stored as the run's ``srdf`` record, resampled on the grid the standard lamp's
    certificate (ks) and the fisheye look-up table use, with coverage."""
    stage = ctx.instruments.stage
    if stage is None:
        raise StepFailed("srdf_scan needs the rotation stage; add [instruments.stage] "
                         "(docs/station-file.md)")
    if not any(name_ == lamp for name_ in ctx.lamp_names.values()):
        raise StepFailed(f"lamp {lamp!r} is not lit; put a 'light' step before 'srdf_scan'")
    dark = ctx.state.get("dark", {}).get("photometer_a")
    if dark is None:
        raise StepFailed("no dark reading; run the 'dark' step before 'srdf_scan'")
    axes = (theta_axis, phi_axis)
    _home(ctx, stage, axes, move_timeout_s)
    points = scan_grid(float(theta_step_deg), float(phi_step_deg), float(theta_min_deg),
                       float(theta_max_deg))
    start = ctx.clock.now()
    scan: dict[str, list[float]] = {k: [] for k in ("theta_deg", "phi_deg", "t_s", "mean_a",
                                                   "u_a")}
    monitor: dict[str, list[float]] = {k: [] for k in ("t_s", "mean_a", "u_a")}

    def burst(target: dict[str, list[float]], quantity: str) -> None:
        ctx.wait(float(settle_s), poll_s=float(settle_s) or 1.0)
        values = np.asarray(ctx.photometer_burst(int(n), quantity), float) - dark
        target["t_s"].append(ctx.clock.now())
        target["mean_a"].append(float(values.mean()))
        target["u_a"].append(float(values.std(ddof=1) / math.sqrt(values.size))
                             if values.size > 1 else 0.0)

    def at_monitor() -> None:
        _move(ctx, stage, axes, float(monitor_theta_deg), float(monitor_phi_deg),
              move_timeout_s)
        burst(monitor, "srdf_scan.monitor_photocurrent")

    at_monitor()
    for k, (theta, phi) in enumerate(points):
        ctx.pause_point()
        ctx.watch()
        if k and k % int(monitor_every) == 0:
            at_monitor()
        got = _move(ctx, stage, axes, theta, phi, move_timeout_s)
        if abs(got[0] - theta) > 0.01 or abs((got[1] - phi + 180) % 360 - 180) > 0.01:
            raise StepFailed(f"the stage reports θ={got[0]:.3f}°, φ={got[1]:.3f}° for the "
                             f"point θ={theta:g}°, φ={phi:g}°; check the axes' homing and "
                             "their microstep_deg in the station file")
        scan["theta_deg"].append(theta)
        scan["phi_deg"].append(phi)
        burst(scan, "srdf_scan.photocurrent")
    at_monitor()
    with ctx.computing():  # the reduction is analysis: the normal scheduler
        grid = _record_grid(ctx, float(record_step_deg))
        rec = reduce_srdf_scan(scan, monitor, float(theta_step_deg), float(phi_step_deg),
                               *grid)
    rec["provenance"] = {"source": "srdf_scan", "method": "beam lamp on the rotation stage "
                         "(§3.2), monitor-direction drift correction",
                         "lamp": lamp, "lab_duration_s": ctx.clock.now() - start,
                         "theta_step_deg": float(theta_step_deg),
                         "phi_step_deg": float(phi_step_deg), "points": len(points),
                         "monitor_every": int(monitor_every)}
    ctx.calibrations[name] = rec
    summary = {k: rec[k] for k in ("k_min", "k_max", "u_median", "drift_rel",
                                   "normalisation_u_rel", "coverage_fraction")}
    slot(ctx.state, "srdf_scan").update(summary | {"lab_duration_s": ctx.clock.now() - start,
                                                   "points": len(points)})
    ctx.record("srdf_scan.range", rec["k_max"] - rec["k_min"], kind="computed", extra=summary)


def _record_grid(ctx: StepContext, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The grid ks (3.5) integrates on: the standard lamp certificate's (every map of (3.5)
    shares one grid), else a regular ``step_deg`` grid, φ closed at 360°."""
    for key, rec in ctx.calibrations.items():
        if key.startswith("standard_lamp.") and "theta_deg" in rec and "phi_deg" in rec:
            return np.asarray(rec["theta_deg"], float), np.asarray(rec["phi_deg"], float)
    n_t = round(180.0 / step_deg) + 1
    n_p = round(360.0 / step_deg) + 1
    return np.linspace(0.0, 180.0, n_t), np.linspace(0.0, 360.0, n_p)


def _sphere_mean(theta: np.ndarray, k: np.ndarray) -> float:
    """sinθ-weighted mean over the sphere of a map on a full θ grid and a periodic, uniform φ
    grid (its columns), with the analysis' quadrature."""
    phi_c = np.linspace(0.0, 360.0, k.shape[1] + 1)
    k_c = np.concatenate([k, k[:, :1]], axis=1)
    return flux_from_intensity(theta, phi_c, k_c) / (4.0 * math.pi)


def _normalisation(thetas: np.ndarray, kmap: np.ndarray) -> tuple[float, float]:
    """The map's sphere mean and its relative standard uncertainty from the grid's sampling:
    the largest change of the mean when it is taken on an interleaved half of the grid lines
    (even or odd φ columns, every other θ row).  A narrow feature (a seam, a baffle edge) that
    one sub-lattice hits and the other misses moves them apart by about twice what it moves
    the full grid's mean."""
    mean = _sphere_mean(thetas, kmap)
    subs = []
    if kmap.shape[1] % 2 == 0 and kmap.shape[1] >= 4:
        subs += [_sphere_mean(thetas, kmap[:, 0::2]), _sphere_mean(thetas, kmap[:, 1::2])]
    if (thetas.size - 1) % 2 == 0 and thetas.size >= 5:
        subs.append(_sphere_mean(thetas[::2], kmap[::2]))
    u = max((abs(m / mean - 1.0) for m in subs), default=0.0)
    return mean, u


def reduce_srdf_scan(scan: dict[str, list[float]], monitor: dict[str, list[float]],
                     theta_step_deg: float, phi_step_deg: float, theta_out: np.ndarray,
                     phi_out: np.ndarray) -> dict[str, Any]:
    """The SRDF record from the scan's dark-corrected bursts.

    1. Drift: the monitor readings, linearly interpolated in time, divide every point's
       signal (relative to the first monitor reading).
    2. K on the scan grid, a pole's single point filling its row; normalised so its
       sinθ-weighted mean over the sphere is 1 (the analysis' quadrature).
    3. Standard uncertainty per scan cell: the burst's standard error, the interpolated
       monitor's, and the normalisation's — the largest change of the mean on an interleaved
       half of the grid lines (how much the grid's sampling of narrow features moves it).
    4. Resampled bilinearly (periodic in φ) onto the record grid; an interpolated cell adds the
       interpolation error of a locally quadratic K, |Δ²K|·t(1−t)/2 per direction, from the
       scan's own second differences, and the wall's structure finer than the grid — the rms
       step to the neighbouring points, largest midway between them.  ``coverage`` is 1 where
       the scan's θ range covers the cell, 0 where the value is the nearest scanned row's
       (its uncertainty then the row's plus the spread of K over the scan).
    """
    th_s = np.asarray(scan["theta_deg"], float)
    ph_s = np.asarray(scan["phi_deg"], float)
    t_s = np.asarray(scan["t_s"], float)
    sig = np.asarray(scan["mean_a"], float)
    u_sig = np.asarray(scan["u_a"], float)
    t_m = np.asarray(monitor["t_s"], float)
    m = np.asarray(monitor["mean_a"], float)
    u_m = np.asarray(monitor["u_a"], float)
    if sig.size == 0 or m.size == 0:
        raise StepFailed("srdf_scan: no readings to reduce")
    if np.any(m <= 0) or np.any(sig <= 0):
        raise StepFailed("srdf_scan: a dark-corrected reading is not positive; is the beam "
                         "lamp lit and the photometer's dark current right?")
    # 1. drift
    d = np.interp(t_s, t_m, m) / m[0]
    # the monitor value at a point mixes the two bracketing readings: its relative standard
    # uncertainty, w and 1 − w their weights
    j = np.clip(np.searchsorted(t_m, t_s) - 1, 0, max(t_m.size - 2, 0))
    if t_m.size > 1:
        w = np.clip((t_s - t_m[j]) / np.maximum(t_m[j + 1] - t_m[j], 1e-12), 0.0, 1.0)
        r0, r1 = u_m[j] / m[j], u_m[j + 1] / m[j + 1]
        u_d_rel = np.hypot((1 - w) * r0, w * r1)
    else:
        u_d_rel = np.full(t_s.shape, u_m[0] / m[0])
    c = sig / d
    u_c_rel = np.hypot(u_sig / sig, u_d_rel)
    # 2. the scan-grid map
    thetas = np.unique(th_s)
    phis = np.arange(round(360.0 / phi_step_deg)) * phi_step_deg
    kmap = np.full((thetas.size, phis.size), np.nan)
    umap = np.full_like(kmap, np.nan)
    for th, ph, v, u in zip(th_s, ph_s, c, u_c_rel, strict=True):
        i = int(np.searchsorted(thetas, th))
        if th in (0.0, 180.0):
            kmap[i, :] = v
            umap[i, :] = u
        else:
            jj = round(float(ph) / phi_step_deg) % phis.size
            kmap[i, jj] = v
            umap[i, jj] = u
    if np.isnan(kmap).any():
        raise StepFailed("srdf_scan: the scan left grid cells unread; check the grid steps")
    full_theta = thetas[0] == 0.0 and thetas[-1] == 180.0
    phi_c = np.append(phis, 360.0)
    if full_theta:
        mean, u_norm = _normalisation(thetas, kmap)
    else:  # a partial scan: the mean of what was scanned (its coverage says so)
        wt = np.sin(np.radians(thetas))[:, None] * np.ones_like(kmap)
        mean = float((kmap * wt).sum() / wt.sum())
        u_norm = float(np.std(kmap) / mean)
    k_rel = kmap / mean
    u_cell = k_rel * np.hypot(umap, u_norm)
    # 3./4. resampled on the record grid
    th_o = np.asarray(theta_out, float)
    ph_o = np.asarray(phi_out, float)
    kc = np.concatenate([k_rel, k_rel[:, :1]], axis=1)
    uc = np.concatenate([u_cell, u_cell[:, :1]], axis=1)
    # second differences along θ (one-sided at the ends) and φ (periodic)
    d2t = np.zeros_like(k_rel)
    if thetas.size >= 3:
        d2t[1:-1] = np.abs(k_rel[2:] - 2 * k_rel[1:-1] + k_rel[:-2])
        d2t[0], d2t[-1] = d2t[1], d2t[-2]
    d2p = np.abs(np.roll(k_rel, -1, axis=1) - 2 * k_rel + np.roll(k_rel, 1, axis=1))
    d2t_c = np.concatenate([d2t, d2t[:, :1]], axis=1)
    d2p_c = np.concatenate([d2p, d2p[:, :1]], axis=1)
    th_clip = np.clip(th_o, thetas[0], thetas[-1])
    tt, pp = np.meshgrid(th_clip, ph_o % 360.0 if ph_o[-1] < 360 else ph_o, indexing="ij")
    pts = np.stack([tt.ravel(), pp.ravel()], axis=-1)

    def interp(a: np.ndarray) -> np.ndarray:
        return RegularGridInterpolator((thetas, phi_c), a)(pts).reshape(tt.shape)

    k_out = interp(kc)
    u_meas = interp(uc)
    # fractional position of each output cell between its scan grid lines
    if thetas.size > 1:
        ft = np.interp(tt, thetas, np.arange(thetas.size)) % 1.0
    else:
        ft = np.zeros_like(tt)
    fp = (pp / phi_step_deg) % 1.0
    # … and the wall's structure finer than the grid (dust, seams, baffle edges), which no
    # curvature shows: the rms step to the neighbouring grid points, as the random part of
    # what lies between them, largest midway (4·t(1−t))
    steps = [np.roll(k_rel, 1, axis=1) - k_rel, np.roll(k_rel, -1, axis=1) - k_rel]
    if thetas.size >= 2:
        up = np.vstack([k_rel[1:2], k_rel[:-1]]) - k_rel
        down = np.vstack([k_rel[1:], k_rel[-2:-1]]) - k_rel
        steps += [up, down]
    rough = np.sqrt(np.mean(np.square(steps), axis=0) / 2.0)
    rough_c = np.concatenate([rough, rough[:, :1]], axis=1)
    between = 4.0 * np.maximum(ft * (1 - ft), fp * (1 - fp))
    u_int = np.hypot(interp(d2t_c) * ft * (1 - ft) / 2 + interp(d2p_c) * fp * (1 - fp) / 2,
                     interp(rough_c) * between)
    covered = (th_o >= thetas[0] - 1e-9) & (th_o <= thetas[-1] + 1e-9)
    coverage = np.broadcast_to(covered[:, None], k_out.shape).astype(float)
    u_out = np.hypot(u_meas, u_int)
    u_out = np.where(coverage > 0, u_out, np.hypot(u_out, float(np.std(k_rel))))
    problems = angular_map_problems(th_o, ph_o, k_out, srdf=True)
    if problems:
        raise StepFailed("srdf_scan: the resampled map is not a usable SRDF: " + "; ".join(
            f"{a}: {r}" for a, r in problems))
    return {
        "kind": "srdf",
        "theta_deg": th_o.tolist(), "phi_deg": ph_o.tolist(),
        "srdf": np.round(k_out, 8).tolist(),
        "u_srdf": np.round(u_out, 8).tolist(),  # standard uncertainty (k = 1), K's units
        "coverage": coverage.astype(int).tolist(),
        "scan": {"theta_deg": thetas.tolist(), "phi_deg": phis.tolist(),
                 "srdf": np.round(k_rel, 8).tolist(), "u_srdf": np.round(u_cell, 8).tolist()},
        "monitor": {"t_s": t_m.tolist(), "relative": (m / m[0]).round(8).tolist()},
        "k_min": float(k_rel.min()), "k_max": float(k_rel.max()),
        "u_median": float(np.median(u_cell)),
        "drift_rel": float(m[-1] / m[0] - 1.0),
        "normalisation_u_rel": float(u_norm),
        "coverage_fraction": float(coverage.mean()),
    }


# --- spectral throughput (3.8) -----------------------------------------------------------------

def _spectrometer_certificate(ctx: StepContext) -> dict[str, Any]:
    # by kind or slot: the station file's [calibrations.spectrometers] and the store's records
    # share the slot "spectrometer_certificate.NAME" (the run resolved which one stands)
    certs = [rec for key, rec in sorted(ctx.calibrations.items())
             if rec.get("kind") == "spectrometer_certificate"
             or key.startswith("spectrometer_certificate.")]
    if not certs:
        raise CalibrationMissing("spectral_throughput needs the spectroradiometer's certificate "
                                 "(its relative responsivity measured outside the sphere); add "
                                 "a spectrometer_certificate record to [calibrations]")
    return certs[0]


@step("spectral_throughput", estimate=lambda p: 30.0 * float(p["repeats"]), samples=True,
      lamp=REQUIRED_LAMP, repeats=3, scans=50, target_fraction=0.7, initial_us=100_000,
      normalise_at_nm=555.0, smooth_nm=20.0, name="sphere_t_rel")
def spectral_throughput(ctx: StepContext, lamp: str, repeats: int, scans: int,
                        target_fraction: float, initial_us: int, normalise_at_nm: float,
                        smooth_nm: float, name: str) -> None:
    """The sphere's relative spectral throughput T_rel(λ) (3.8): ``repeats`` spectra of the
    lit standard lamp in the sphere, their system responsivity R(λ) against the lamp's
    certified spectrum, divided by the spectroradiometer's own certified responsivity, 1 at
    ``normalise_at_nm``; a sphere's throughput follows its wall reflectance, smooth over tens
    of nm, so each curve is smoothed over ``smooth_nm`` (a cubic Savitzky–Golay filter: pixel
    noise averages out, a cubic's curvature passes) before its standard uncertainty per
    wavelength is taken from the repeats' spread; stored as the run's ``sphere_t_rel`` record
    on the photometer s_rel's grid."""
    if not any(n == lamp for n in ctx.lamp_names.values()):
        raise StepFailed(f"lamp {lamp!r} is not lit; put a 'light' step before "
                         "'spectral_throughput'")
    cert = compute.record(ctx.calibrations, f"standard_lamp.{lamp}",
                          "T_rel needs the standard lamp's certified spectrum")
    spec_cert = _spectrometer_certificate(ctx)
    dark = (ctx.state.get("dark") or {}).get("spectrum")
    if dark is None:
        raise StepFailed("no dark spectrum; run the 'dark' step first (with the spectrometer)")
    curves = []
    wl: np.ndarray | None = None
    for i in range(max(int(repeats), 1)):
        ctx.pause_point()
        ctx.watch()
        key = f"t_rel.{i}"
        spectrum(ctx, key=key, scans=int(scans), target_fraction=float(target_fraction),
                 initial_us=int(initial_us))
        entry = ctx.state["spectra"][key]
        wl = np.asarray(entry["wavelength_nm"], float)
        rate = compute.signal_rate(entry, dark)
        ref = np.interp(wl, cert["wavelength_nm"], cert["relative_spectrum"], left=0.0,
                        right=0.0)
        resp = np.interp(wl, spec_cert["wavelength_nm"], spec_cert["responsivity_rel"],
                         left=0.0, right=0.0)
        good = (ref > 0) & (resp > 0) & (rate > 0)
        curves.append((good, rate, ref, resp))
    assert wl is not None
    good = np.logical_and.reduce([c[0] for c in curves])
    if good.sum() < 10:
        raise StepFailed("spectral_throughput: the spectra, the certificate's spectrum and the "
                         "spectrometer's responsivity share almost no wavelengths; check the "
                         "records' wavelength ranges")
    with ctx.computing():  # the throughput's reduction is analysis: the normal scheduler
        t = np.array([sr.calibrate_with_standard(wl[good], rate[good], ref[good], resp[good],
                                                 float(normalise_at_nm)).t_rel
                      for _, rate, ref, resp in curves])
        t = _smooth(wl[good], t, float(smooth_nm), float(normalise_at_nm))
        t_mean = t.mean(axis=0)
        u = (t.std(axis=0, ddof=1) / math.sqrt(t.shape[0]) if t.shape[0] > 1
             else np.zeros_like(t_mean))
        rec = reduce_t_rel(wl[good], t_mean, u, _t_rel_grid(ctx), float(normalise_at_nm))
    rec["provenance"] = {"source": "spectral_throughput", "lamp": lamp,
                         "method": "R(λ) against the standard lamp's certified spectrum, over "
                                   "the spectroradiometer's certified responsivity",
                         "spectrometer": spec_cert.get("instrument"),
                         "repeats": int(t.shape[0])}
    ctx.calibrations[name] = rec
    summary = {"covered_nm": rec["covered_nm"], "u_max_400_750": rec["u_max_400_750"]}
    slot(ctx.state, "spectral_throughput").update(summary)
    ctx.record("spectral_throughput.u_max_400_750", rec["u_max_400_750"], kind="computed",
               extra=summary)


def _smooth(wl: np.ndarray, t: np.ndarray, smooth_nm: float, normalise_at_nm: float
            ) -> np.ndarray:
    """Each row of ``t`` smoothed over ``smooth_nm`` and normalised again at
    ``normalise_at_nm`` (0: unsmoothed)."""
    if smooth_nm <= 0:
        return t
    from scipy.signal import savgol_filter

    spacing = float(np.median(np.diff(wl)))
    window = round(smooth_nm / spacing) | 1
    if window < 5 or window >= wl.size:
        return t
    out = np.asarray(savgol_filter(t, window, 3, axis=-1, mode="interp"), float)
    ref = np.array([np.interp(normalise_at_nm, wl, row) for row in out])
    smoothed: np.ndarray = out / ref[:, None]
    return smoothed


def _t_rel_grid(ctx: StepContext) -> np.ndarray:
    s_rel = ctx.calibrations.get("photometer_s_rel")
    if s_rel is not None and "wavelength_nm" in s_rel:
        return np.asarray(s_rel["wavelength_nm"], float)
    return np.arange(360.0, 831.0, 1.0)


def reduce_t_rel(wl: np.ndarray, t: np.ndarray, u: np.ndarray, grid_nm: np.ndarray,
                 normalise_at_nm: float) -> dict[str, Any]:
    """T_rel resampled on ``grid_nm``; beyond the measured range it is held at the nearest
    measured value (``coverage`` 0 there, its uncertainty the change over the last 10 nm
    measured, times the distance in 10 nm steps)."""
    out = np.interp(grid_nm, wl, t)
    u_out = np.interp(grid_nm, wl, u)
    covered = (grid_nm >= wl[0]) & (grid_nm <= wl[-1])
    lo, hi = wl[0], wl[-1]
    edge_lo = abs(float(np.interp(lo + 10, wl, t)) - float(t[0]))
    edge_hi = abs(float(t[-1]) - float(np.interp(hi - 10, wl, t)))
    extra = np.where(grid_nm < lo, edge_lo * (lo - grid_nm) / 10.0,
                     np.where(grid_nm > hi, edge_hi * (grid_nm - hi) / 10.0, 0.0))
    u_out = np.hypot(u_out, extra)
    band = (grid_nm >= 400) & (grid_nm <= 750)
    return {"kind": "sphere_t_rel", "wavelength_nm": grid_nm.tolist(),
            "t_rel": np.round(out, 8).tolist(), "u_t_rel": np.round(u_out, 8).tolist(),
            "coverage": covered.astype(int).tolist(),
            "reference_wavelength_nm": normalise_at_nm,
            "covered_nm": [float(lo), float(hi)],
            "u_max_400_750": float(u_out[band].max()) if band.any() else float("nan")}


# --- fisheye geometric calibration (§4.3) -------------------------------------------------------

def checkerboard_poses(pattern: tuple[int, int] = (9, 6), square_m: float = 0.02,
                       distance_m: float = 0.25) -> list[tuple[list[float], list[float]]]:
    """Target poses (rvec, tvec in the camera's OpenCV frame, metres) that spread the board's
    corners over the field of view: the board's centre in 13 directions out to 55° off the
    axis, facing the camera, every other one tilted 20° — what the operator is asked to show
    (or the stage to hold)."""
    import cv2

    cols, rows = pattern
    centre_local = np.array([(cols - 1) / 2 * square_m, (rows - 1) / 2 * square_m, 0.0])
    dirs = [(0, 0), (35, 0), (-35, 0), (0, 35), (0, -35), (25, 25), (-25, 25), (25, -25),
            (-25, -25), (55, 0), (-55, 0), (0, 55), (0, -55)]
    out = []
    for i, (ax, ay) in enumerate(dirs):
        d = np.array([math.tan(math.radians(ax)), math.tan(math.radians(ay)), 1.0])
        d /= np.linalg.norm(d)
        # rotate the board's normal (z) onto the viewing direction, then tilt it
        axis = np.cross([0.0, 0.0, 1.0], d)
        ang = math.asin(min(1.0, float(np.linalg.norm(axis))))
        r_face, _ = cv2.Rodrigues(axis / (np.linalg.norm(axis) or 1.0) * ang)
        tilt = math.radians(20.0 if i % 2 else -12.0)
        r_tilt, _ = cv2.Rodrigues(np.array([tilt, 0.6 * tilt, 0.0]))
        rot = r_face @ r_tilt
        t = distance_m * d - rot @ centre_local
        rvec, _ = cv2.Rodrigues(rot)
        out.append(([float(v) for v in rvec.ravel()], [float(v) for v in t]))
    return out


def _pose_prompt(i: int, n: int, pattern: tuple[int, int], pose: tuple[list[float], list[float]]
                 ) -> str:
    rvec, tvec = pose
    return (f"checkerboard pose {i + 1} of {n}: hold the {pattern[0]}x{pattern[1]}-corner target "
            f"at rvec [{', '.join(f'{v:.4f}' for v in rvec)}] rad, tvec "
            f"[{', '.join(f'{v:.4f}' for v in tvec)}] m in the camera's frame, then confirm")


@step("fisheye_geometric", estimate=lambda p: 60.0 + 30.0 * len(checkerboard_poses()),
      n_frames=2, pattern=[9, 6], square_m=0.02, distance_m=0.25, sphere_radius_m=None,
      frame_timeout_s=60.0, name="camera_intrinsics")
def fisheye_geometric(ctx: StepContext, n_frames: int, pattern: list[int], square_m: float,
                      distance_m: float, sphere_radius_m: float | None, frame_timeout_s: float,
                      name: str) -> None:
    """Geometric calibration of the fisheye camera (§4.3): the operator shows the checkerboard
    target at each pose prompted (``awaiting_operator``), a frame is averaged at each, and
    ``cv2.fisheye.calibrate`` gives the Kannala–Brandt intrinsics (4.17) with the reprojection
    RMS and the parameters' standard uncertainties (Jacobian covariance,
    ``photometry.fisheye.intrinsics_uncertainty``); stored as the run's ``camera_intrinsics``
    record.  The pose of the camera in its port (pitch, roll of (4.4)) is not in a checkerboard
    calibration: the record carries 0 and says so until ``fisheye_pose`` measures it in place."""
    from spherelab.photometry import fisheye as fe

    camera = ctx.instruments.camera
    if camera is None:
        raise StepFailed("fisheye_geometric needs the camera; add [instruments.fisheye]")
    if ctx.parameters.get("unattended"):
        raise StepFailed("fisheye_geometric: an unattended run needs the stage to hold the "
                         "target, which this station does not do yet; run it attended (the "
                         "operator shows the target at each prompted pose)")
    rs = sphere_radius_m if sphere_radius_m else None  # 0: the sphere_geometry record's
    if rs is None:
        geo = ctx.calibrations.get("sphere_geometry")
        rs = geo.get("radius_m") if geo else None
    if rs is None:
        raise StepFailed("fisheye_geometric needs the sphere's radius: a sphere_geometry record "
                         "or the step's sphere_radius_m")
    pat = (int(pattern[0]), int(pattern[1]))
    poses = checkerboard_poses(pat, float(square_m), float(distance_m))
    images = []
    for i, pose in enumerate(poses):
        ctx.pause_point()
        ctx.operator(_pose_prompt(i, len(poses), pat, pose), None)
        frame = camera.acquire_average(int(n_frames), timeout_s=float(frame_timeout_s))
        images.append(np.asarray(frame.data))
        ctx.record("fisheye_geometric.view", float(np.mean(frame.data)), "ADU",
                   instrument="camera", extra={"pose": i + 1, "rvec": pose[0], "tvec": pose[1]})
    ctx.operator("put the target away: the camera sees the sphere again, then confirm", None)
    cal = fe.calibrate_checkerboard(images, pat, float(square_m), float(rs))
    h, w = images[0].shape
    rec = {"kind": "camera_intrinsics", **fe.camera_to_record(cal.camera),
           "model": "kannala_brandt", "image_size_px": [int(w), int(h)],
           "focal_length_px": [float(cal.camera_matrix[0, 0]), float(cal.camera_matrix[1, 1])],
           "principal_point_px": [float(cal.camera_matrix[0, 2]),
                                  float(cal.camera_matrix[1, 2])],
           "distortion": [float(v) for v in cal.distortion.ravel()],
           "rms_px": cal.rms_px, "views_used": cal.images_used, "std": cal.std,
           # the keys u(ks)'s pointing term reads (protocols.compute.intrinsics_pointing_deg)
           **{f"u_{key}": cal.std[name] for key, name in (
               ("focal_x_px", "fx_px"), ("cx_px", "cx_px"), ("cy_px", "cy_px"))
              if name in cal.std},
           "provenance": {"source": "fisheye_geometric", "method": "cv2.fisheye.calibrate on "
                          f"{cal.images_used} checkerboard views; uncertainties from the "
                          "Jacobian covariance", "pitch_roll": "not measured (0)"}}
    ctx.calibrations[name] = rec
    summary = {"rms_px": cal.rms_px, "views_used": cal.images_used, **cal.std}
    slot(ctx.state, "fisheye_geometric").update(summary)
    ctx.record("fisheye_geometric.rms_px", cal.rms_px, "px", kind="computed", extra=summary)


@step("fisheye_pose", estimate=lambda p: 120.0, n_frames=8, n_dark=4, search_deg=10.0,
      name="camera_intrinsics")
def fisheye_pose(ctx: StepContext, n_frames: int, n_dark: int, search_deg: float,
                 name: str) -> None:
    """Pitch and roll (4.4) of the camera in its port, measured in place: one frame of the
    sphere lit by the auxiliary lamp, and the pose that puts the silhouettes of the declared
    ``sphere_geometry`` (baffles, lamp holder) on the frame's edges with the intrinsics the
    geometric half just fitted (``photometry.fisheye.estimate_pose``; uncertainties by a
    delete-one-feature jackknife, with the fit's shift between two edge maps of different
    blur). Written into the run's ``camera_intrinsics`` record."""
    from spherelab.photometry import fisheye as fe

    from .fisheye import reference_image

    camera = ctx.instruments.camera
    if camera is None:
        raise StepFailed("fisheye_pose needs the camera; add [instruments.fisheye]")
    rec = ctx.calibrations.get(name)
    geo = ctx.calibrations.get("sphere_geometry")
    missing = [k for k, r in ((name, rec), ("sphere_geometry", geo)) if r is None]
    if missing:
        raise CalibrationMissing(
            f"fisheye_pose needs the {' and '.join(missing)} record(s): run the geometric "
            "half first (fisheye_geometric) and give the sphere's drawing (sphere_geometry)")
    assert rec is not None and geo is not None  # named in `missing` otherwise
    if "Mono16" in camera.pixel_formats:
        camera.set_pixel_format("Mono16")  # an occluder's edge is a step of ~10 % of the wall
    # the frame is the reference image's scene (the auxiliary lamp alone), exposed as it is: on
    # its brightest pixel, since the wall beside the lamp's port, lit directly, is a few times
    # brighter than the rest and saturates at a percentile exposure
    cap = reference_image(camera, n_frames=int(n_frames), n_dark=int(n_dark))
    est = fe.estimate_pose(fe.camera_from_record(rec), fe.geometry_from_record(geo),
                           cap.image.data, dark=cap.dark.data, search_deg=float(search_deg))
    std = {**(rec.get("std") or {}), "pitch_deg": est.u_pitch_deg, "roll_deg": est.u_roll_deg}
    prov = {**(rec.get("provenance") or {}),
            "pitch_roll": f"fitted to the edges of {est.edge_points} silhouette points of the "
                          "sphere_geometry occluders in an in-place frame (auxiliary lamp); "
                          "uncertainties from a delete-one-feature jackknife and the fit's "
                          "shift between a sharp and a wider edge map"}
    ctx.calibrations[name] = {**rec, "pitch_deg": est.pitch_deg, "roll_deg": est.roll_deg,
                              "u_pitch_deg": est.u_pitch_deg, "u_roll_deg": est.u_roll_deg,
                              "std": std, "provenance": prov}
    summary = {"pitch_deg": est.pitch_deg, "roll_deg": est.roll_deg,
               "u_pitch_deg": est.u_pitch_deg, "u_roll_deg": est.u_roll_deg,
               "edge_points": est.edge_points, "edge_contrast": est.contrast,
               "exposure_us": cap.exposure_us}
    slot(ctx.state, "fisheye_pose").update(summary)
    ctx.record("fisheye_pose.pitch_deg", est.pitch_deg, "deg", kind="computed", extra=summary)


# --- fisheye flat field (Publication IV) ----------------------------------------------------------

def flat_scan_positions(max_angle_deg: float = 88.0, step_deg: float = 14.0
                        ) -> list[tuple[float, float]]:
    """The opening's directions in the camera frame, a square grid whose disc covers the field
    of view, serpentine so the stage moves little between frames."""
    k = np.arange(-max_angle_deg, max_angle_deg + 1e-9, step_deg)
    reach = max_angle_deg + step_deg
    out = []
    for i, x in enumerate(k):
        row = k if i % 2 == 0 else k[::-1]
        out += [(float(x), float(y)) for y in row if math.hypot(x, y) <= reach]
    return out


@step("fisheye_flat_field", estimate=lambda p: 30.0 + 3.0 * len(flat_scan_positions(
      float(p["max_angle_deg"]), float(p["step_deg"]))), max_angle_deg=88.0, step_deg=14.0,
      n_frames=2, n_dark=4, monitor_every=15, threshold=0.5, erode_px=3,
      stage_zero_deg=[90.0, 180.0], theta_axis="theta", phi_axis="phi", move_timeout_s=60.0,
      name="flat_field")
def fisheye_flat_field(ctx: StepContext, max_angle_deg: float, step_deg: float, n_frames: int,
                       n_dark: int, monitor_every: int, threshold: float, erode_px: int,
                       stage_zero_deg: list[float], theta_axis: str, phi_axis: str,
                       move_timeout_s: float, name: str) -> None:
    """The camera's flat field F of (4.29) (Publication IV): with the camera on the rotation
    stage before a small uniform source's opening, the stage turns it so the opening sweeps
    the field of view (``stage_zero_deg``: the stage angles where the camera looks straight
    into the opening); each frame's pixels inside the opening (dark-corrected, above
    ``threshold`` of the frame's 99.9th percentile, the rim eroded) add their response; a
    return to the straight-on view every ``monitor_every`` frames measures the source's drift,
    which divides the frames between.  F is the mean response per pixel normalised to mean 1
    over the covered pixels; with it the record holds the coverage (frames per pixel) and the
    standard uncertainty (the spread of a pixel's responses over √frames; a pixel seen once
    takes the median relative spread); stored as the run's ``flat_field`` record."""
    import cv2

    camera = ctx.instruments.camera
    stage = ctx.instruments.stage
    if camera is None or stage is None:
        raise StepFailed("fisheye_flat_field needs the camera and the rotation stage; add "
                         "[instruments.fisheye] and [instruments.stage]")
    axes = (theta_axis, phi_axis)
    _home(ctx, stage, axes, move_timeout_s)
    z0, z1 = (float(v) for v in stage_zero_deg)

    def frame_at(x: float, y: float) -> np.ndarray:
        _move(ctx, stage, axes, z0 + x, z1 + y, move_timeout_s)
        return np.asarray(camera.acquire_average(int(n_frames), timeout_s=60.0).data, float)

    from .fisheye import auto_exposure

    _move(ctx, stage, axes, z0, z1, move_timeout_s)
    exposure = auto_exposure(camera)
    dark = np.asarray(camera.dark_frame(int(n_dark), timeout_s=60.0).data, float)
    kernel = np.ones((2 * int(erode_px) + 1,) * 2, np.uint8) if erode_px > 0 else None

    def inside_of(sig: np.ndarray) -> np.ndarray:
        level = np.percentile(sig, 99.9)
        if level <= 0:
            return np.zeros(sig.shape, bool)
        m = (sig > float(threshold) * level).astype(np.uint8)
        return (cv2.erode(m, kernel) if kernel is not None else m).astype(bool)

    monitor_mask: np.ndarray | None = None
    monitor: list[tuple[float, float]] = []

    def read_monitor() -> None:
        nonlocal monitor_mask
        sig = frame_at(0.0, 0.0) - dark
        if monitor_mask is None:
            monitor_mask = inside_of(sig)
        monitor.append((ctx.clock.now(), float(sig[monitor_mask].mean())))

    positions = flat_scan_positions(float(max_angle_deg), float(step_deg))
    read_monitor()
    frames: list[tuple[float, np.ndarray]] = []
    for k, (x, y) in enumerate(positions):
        ctx.pause_point()
        if k and k % int(monitor_every) == 0:
            read_monitor()
        sig = frame_at(x, y) - dark
        frames.append((ctx.clock.now(), sig))
        ctx.record("fisheye_flat_field.frame", float(np.percentile(sig, 99.9)), "ADU",
                   instrument="camera", extra={"x_deg": x, "y_deg": y})
    read_monitor()
    t_m = np.array([m[0] for m in monitor])
    v_m = np.array([m[1] for m in monitor])
    total = np.zeros(dark.shape)
    total2 = np.zeros(dark.shape)
    count = np.zeros(dark.shape)
    for t, sig in frames:
        m = inside_of(sig)
        g = sig[m] / (float(np.interp(t, t_m, v_m)) / v_m[0])
        total[m] += g
        total2[m] += g * g
        count[m] += 1
    covered = count > 0
    if not covered.any():
        raise StepFailed("fisheye_flat_field: the opening was seen in no frame; check the "
                         "source and the stage's zero (stage_zero_deg)")
    mean = np.zeros(dark.shape)
    mean[covered] = total[covered] / count[covered]
    var = np.zeros(dark.shape)
    many = count > 1
    var[many] = np.maximum(total2[many] / count[many] - mean[many] ** 2, 0.0) * (
        count[many] / (count[many] - 1))
    rel = np.zeros(dark.shape)
    rel[many] = np.sqrt(var[many] / count[many]) / mean[many]
    once = covered & ~many
    if once.any():
        rel[once] = float(np.median(np.sqrt(var[many]) / mean[many])) if many.any() else 0.0
    norm = float(mean[covered].mean())
    flat = mean / norm
    h, w = flat.shape
    rec = {"kind": "flat_field", "image_size_px": [int(w), int(h)],
           "flat": np.round(flat, 6).tolist(), "values": np.round(np.where(
               covered, flat, 1.0), 6).tolist(),
           "u_flat": np.round(rel * flat, 6).tolist(), "coverage": count.astype(int).tolist(),
           "unit": "relative", "exposure_us": float(exposure),
           "covered_fraction": float(covered.mean()),
           "drift_rel": float(v_m[-1] / v_m[0] - 1.0),
           "provenance": {"source": "fisheye_flat_field", "method": "Publication IV aperture "
                          "scan on the rotation stage, drift monitor straight on",
                          "positions": len(positions), "monitor_every": int(monitor_every)}}
    ctx.calibrations[name] = rec
    summary = {"covered_fraction": rec["covered_fraction"], "drift_rel": rec["drift_rel"],
               "positions": len(positions),
               "u_median": float(np.median(rel[covered]))}
    slot(ctx.state, "fisheye_flat_field").update(summary)
    ctx.record("fisheye_flat_field.covered_fraction", rec["covered_fraction"], kind="computed",
               extra=summary)


__all__ = ["checkerboard_poses", "fisheye_flat_field", "fisheye_geometric", "fisheye_pose",
           "flat_scan_positions", "reduce_srdf_scan", "reduce_t_rel",
           "scan_grid", "spectral_throughput", "srdf_scan"]
