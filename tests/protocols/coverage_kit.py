"""Helpers of the uncertainty coverage tests: the lab's calibration records redrawn within
the uncertainty each states, and whole protocol runs through the sequencer against them.

The redrawn errors use a *different* smooth-error model (Gaussian-smoothed white noise) from
the budget's basis functions, so the coverage is not the budget checking itself.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

U_SRDF = 0.002  # per cell, of a mean-normalised SRDF
U_S_REL = 0.005
U_T_REL = 0.003
U_CERT_SPECTRUM = 0.01
U_CERT_FLUX_K2 = 0.005  # the certificate's expanded uncertainty, k = 2
U_GONIO = 0.01  # per cell, goniometric distributions
U_SPECTRO = 0.005  # the spectroradiometer certificate's relative responsivity (k = 1)
U_WAVELENGTH_NM = 0.3
# the fisheye calibration's stated standard uncertainties, as its steps write them
# (fisheye_geometric: the Jacobian covariance's diagonal for the intrinsics; fisheye_pose: the
# jackknife's for pitch and roll), scaled to the frame
U_FOCAL_REL = 0.001
U_CENTRE_PX_PER_1024 = 0.3  # principal point, px at 1024 px frames
U_PITCH_ROLL_DEG = 0.05
U_FLAT_REL = 0.002  # per pixel, the flat field's PRNU estimate


def smooth(rng: np.random.Generator, wl: np.ndarray, u: float, corr_nm: float = 60.0
           ) -> np.ndarray:
    """Gaussian-smoothed white noise scaled to standard deviation u (not the budget's model)."""
    step = float(wl[1] - wl[0])
    white = rng.standard_normal(wl.size + 200)
    x = np.arange(-100, 101) * step
    kernel = np.exp(-0.5 * (x / corr_nm) ** 2)
    out = np.convolve(white, kernel, mode="same")[100:-100]
    return u * out / math.sqrt(float(np.sum(kernel**2)))


def redrawn(truth: Mapping[str, dict[str, Any]], rng: np.random.Generator,
            standards: Iterable[str] = ("std_1",), duts: Iterable[str] = ()
            ) -> dict[str, dict[str, Any]]:
    """The lab's records as a lab would have them: each redrawn within its stated u (SRDF
    cells, s_rel, T_rel, the standard lamps' certified flux, spectrum and distribution, the
    DUTs' goniometric distributions, the spectroradiometer certificate; the camera's
    intrinsics and flat field when the records hold them)."""
    rec = {k: dict(v) for k, v in truth.items()}
    srdf = np.asarray(rec["srdf"]["srdf"])
    rec["srdf"]["srdf"] = (srdf + U_SRDF * rng.standard_normal(srdf.shape)).tolist()
    rec["srdf"]["u_srdf"] = U_SRDF
    rec["srdf"]["u_srdf_resolution_deg"] = 1.0  # redrawn per cell of the record's grid
    s_rel = rec["photometer_s_rel"]
    wl = np.asarray(s_rel["wavelength_nm"], float)
    s = np.asarray(s_rel["s_rel"])
    s_rel["s_rel"] = (s * (1 + smooth(rng, wl, U_S_REL))).tolist()
    s_rel["u_s_rel"] = U_S_REL
    t_rel = rec["sphere_t_rel"]
    t = np.asarray(t_rel["t_rel"])
    t_rel["t_rel"] = (t * (1 + smooth(rng, np.asarray(t_rel["wavelength_nm"], float),
                                      U_T_REL))).tolist()
    t_rel["u_t_rel"] = U_T_REL
    for std in standards:
        cert = rec[f"standard_lamp.{std}"]
        cert["certified_flux_lm"] = float(cert["certified_flux_lm"]) * (
            1 + U_CERT_FLUX_K2 / 2 * rng.standard_normal())
        cert["expanded_uncertainty_rel"] = U_CERT_FLUX_K2
        cert["coverage_factor"] = 2.0
        spec = np.asarray(cert["relative_spectrum"])
        cert["relative_spectrum"] = (spec * (1 + smooth(
            rng, np.asarray(cert["wavelength_nm"], float), U_CERT_SPECTRUM))).tolist()
        cert["u_relative_spectrum_rel"] = U_CERT_SPECTRUM
        i_std = np.asarray(cert["relative_intensity"])
        cert["relative_intensity"] = (i_std * (1 + U_GONIO / 2 * rng.standard_normal(
            i_std.shape))).tolist()
        cert["u_relative_intensity_rel"] = U_GONIO / 2
    for dut in duts:
        dist = rec[f"distribution.{dut}"]
        i_dut = np.asarray(dist["relative_intensity"])
        dist["relative_intensity"] = (i_dut * (1 + U_GONIO * rng.standard_normal(
            i_dut.shape))).tolist()
        dist["u_relative_intensity_rel"] = U_GONIO
    for name, r in rec.items():
        if r.get("kind") == "spectrometer_certificate":
            resp = np.asarray(r["responsivity_rel"], float)
            rec[name] = {**r, "responsivity_rel": (resp * (1 + smooth(
                rng, np.asarray(r["wavelength_nm"], float), U_SPECTRO))).tolist(),
                "u_relative_rel": U_SPECTRO, "u_wavelength_nm": U_WAVELENGTH_NM}
    if "camera_intrinsics" in rec:
        rec["camera_intrinsics"] = redrawn_intrinsics(rec["camera_intrinsics"], rng)
    if "flat_field" in rec:
        flat = np.asarray(rec["flat_field"]["flat"], float)
        drawn = flat * (1 + U_FLAT_REL * rng.standard_normal(flat.shape))
        rec["flat_field"] = {**rec["flat_field"], "flat": np.round(drawn, 5).tolist(),
                             "u_flat_rel": U_FLAT_REL}
    return rec


def redrawn_intrinsics(cam: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """A camera_intrinsics record as a calibration gives it: focal length (fx and fy share
    the error: one lens), principal point, pitch and roll each off by a draw of the standard
    uncertainty the record states in the keys fisheye_geometric / fisheye_pose write
    (``std``, ``u_focal_x_px``, ``u_cx_px``, ``u_cy_px``, ``u_pitch_deg``, ``u_roll_deg``)."""
    out = dict(cam)
    width = float(cam["image_size_px"][0])
    fx, fy = float(cam["focal_x_px"]), float(cam["focal_y_px"])
    u_c = U_CENTRE_PX_PER_1024 * width / 1024.0
    df = U_FOCAL_REL * rng.standard_normal()
    out["focal_x_px"], out["focal_y_px"] = fx * (1 + df), fy * (1 + df)
    out["cx_px"] = float(cam["cx_px"]) + u_c * rng.standard_normal()
    out["cy_px"] = float(cam["cy_px"]) + u_c * rng.standard_normal()
    out["pitch_deg"] = float(cam["pitch_deg"]) + U_PITCH_ROLL_DEG * rng.standard_normal()
    out["roll_deg"] = float(cam["roll_deg"]) + U_PITCH_ROLL_DEG * rng.standard_normal()
    out["focal_length_px"] = [out["focal_x_px"], out["focal_y_px"]]
    out["principal_point_px"] = [out["cx_px"], out["cy_px"]]
    std = {"fx_px": U_FOCAL_REL * fx, "fy_px": U_FOCAL_REL * fy, "cx_px": u_c, "cy_px": u_c,
           "pitch_deg": U_PITCH_ROLL_DEG, "roll_deg": U_PITCH_ROLL_DEG}
    out.update({"std": std, "u_focal_x_px": std["fx_px"], "u_cx_px": u_c, "u_cy_px": u_c,
                "u_pitch_deg": U_PITCH_ROLL_DEG, "u_roll_deg": U_PITCH_ROLL_DEG})
    out["provenance"] = {**(cam.get("provenance") or {}), "label": "redrawn-calibration"}
    return out


# --- whole runs through the sequencer ------------------------------------------------------

def _labkit() -> Any:
    here = str(Path(__file__).resolve().parents[1] / "sequencer")
    if here not in sys.path:
        sys.path.insert(0, here)
    import labkit

    return labkit


class TruthLog:
    """The judge's view: at every photometer conversion the lab's true flux of each lit lamp
    (and a standard lamp's steady flux at its certified current, its ageing), kept beside the
    run — never given to the analysis."""

    def __init__(self, lab: Any) -> None:
        self.lab = lab
        self.rows: list[tuple[float, dict[str, float], dict[str, float]]] = []
        inner = lab.photometer_current_a

        def observed(integration_s: float = 0.02) -> float:
            t = lab.clock.now()
            flux, steady = {}, {}
            for name in lab.lit_lamps():
                lamp = lab.lamp(name)
                flux[name] = lamp.flux_lm(t)
                if hasattr(lamp, "certified_current_a"):
                    steady[name] = lamp.steady_flux_lm(lamp.certified_current_a,
                                                       lamp.burn_hours(t))
            self.rows.append((t, flux, steady))
            return float(inner(integration_s))

        lab.photometer_current_a = observed

    def mean(self, lamp: str, start_s: float, end_s: float, steady: bool = False) -> float:
        vals = [(s if steady else f)[lamp] for t, f, s in self.rows
                if start_s <= t <= end_s and lamp in (s if steady else f)]
        if not vals:
            raise AssertionError(f"no photometer conversion saw {lamp} in "
                                 f"[{start_s}, {end_s}] s")
        return float(np.mean(vals))


@dataclass
class RunOutcome:
    seed: int
    dut: str
    flux_lm: float
    true_lm: float
    U_k2_lm: float
    mc_U_k2_lm: float
    mc_disagrees: bool
    shares: dict[str, float]
    ks_source: str
    ks: float = math.nan
    ks_true: float = math.nan
    u_rel: dict[str, float] = field(default_factory=dict)
    # each factor's error against the twin's truth (relative), for telling which component's
    # u is under- or over-stated; "photometer ratio" is what the factors leave of the error
    parts: dict[str, float] = field(default_factory=dict)
    ks_sources: dict[str, float] = field(default_factory=dict)  # u(ks)'s terms, relative
    ratio_correlation_rel2: float = 0.0  # the budget's correlation terms within the ratio

    @property
    def ks_z(self) -> float:
        """The fisheye ks's error over the u(ks) its budget states."""
        return _z(self.ks / self.ks_true - 1.0, self.u_rel["ks"])

    @property
    def error_rel(self) -> float:
        return self.flux_lm / self.true_lm - 1.0

    @property
    def covered(self) -> bool:
        return abs(self.flux_lm - self.true_lm) <= self.U_k2_lm


class CoverageLab:
    """One virtual lab (every instrument served, a small fisheye camera) and the real
    sequencer; each :meth:`run` redraws the calibration records, reseeds the lab's noise and
    runs the shipped ``dut`` protocol with its defaults."""

    def __init__(self, tmp: Path, camera_px: int = 128, seed: int = 0) -> None:
        self.kit = _labkit().Lab(tmp, seed=seed, camera_px=camera_px)
        self.lab = self.kit.rig.lab
        self.truth_records = {k: dict(v) for k, v in self.kit.rig.station.calibrations.items()}
        self.log = TruthLog(self.lab)

    def close(self) -> None:
        self.kit.close()

    def run(self, seed: int, dut: str, standard: str = "std_1") -> RunOutcome:
        from spherelab.daemon.sequencer import wait_for

        rng = np.random.default_rng(1000 + seed)
        records = redrawn(self.truth_records, rng, standards=(standard,))
        self.kit.rig.station.calibrations.clear()
        self.kit.rig.station.calibrations.update(records)
        self.lab._rng = np.random.default_rng(seed)
        rid = self.kit.submit("dut", standard_lamp=standard, dut=dut)  # the shipped defaults
        run = wait_for(self.kit.store, rid, ("completed", "failed"), 600)
        assert run["state"] == "completed", run["failure_reason"]
        result = self.kit.store.get_result(rid)["duts"][dut]
        u = result["uncertainty"]
        rows = self.kit.store.readings(rid, limit=100_000)
        true_dut = self.log.mean(dut, *_window(rows, f"photocurrent.duts.{dut}"))
        lamp = self.lab.lamp(standard)
        aged = self.log.mean(standard, *_window(rows, "photocurrent.standard"), steady=True
                             ) / lamp.steady_flux_lm(lamp.certified_current_a,
                                                     lamp.certified_burn_hours)
        mc = u["monte_carlo"]
        true = self.kit.rig.truth["duts"][dut]["vs"][standard]
        name = f"standard_lamp.{standard}"
        parts = {"flux_std": float(records[name]["certified_flux_lm"])
                 / float(self.truth_records[name]["certified_flux_lm"]) - 1.0}
        parts.update({k: float(result[k]) / float(true[k]) - 1.0 for k in ("ks", "F",
                                                                           "alpha_v")})
        parts["photometer ratio"] = (result["flux_lm"] * aged / true_dut - 1.0) - sum(
            parts.values())
        return RunOutcome(parts=parts,
            seed=seed, dut=dut, flux_lm=result["flux_lm"] * aged, true_lm=true_dut,
            U_k2_lm=u["U_k2_lm"] * aged, mc_U_k2_lm=mc["U_k2_lm"] * aged,
            mc_disagrees=bool(mc.get("disagrees")),
            shares={c["name"]: c["share_percent"] for c in u["components"]},
            ks_source=result["ks_source"], ks=float(result["ks"]),
            ks_true=float(self.kit.rig.truth["duts"][dut]["vs"][standard]["ks"]),
            u_rel={c["name"]: c["u_relative"] for c in u["components"]},
            ratio_correlation_rel2=sum(
                c["term_lm2"] for c in u["correlations"]
                if {c["a"], c["b"]} <= set(RATIO_COMPONENTS)) / result["flux_lm"] ** 2,
            ks_sources={x["name"]: x["u_relative"] for c in u["components"]
                        if c["name"] == "ks" for x in c.get("sources", ())})


def _window(rows: list[dict[str, Any]], quantity: str, lead_s: float = 10.0
            ) -> tuple[float, float]:
    """The lab-time span of a readings step's bursts (a row is journaled as its burst ends)."""
    times = [r["lab_time_s"] for r in rows if r["quantity"] == quantity]
    if not times:
        raise AssertionError(f"the run journaled no {quantity!r}")
    return min(times) - lead_s, max(times)


def summary(outcomes: list[RunOutcome]) -> dict[str, Any]:
    """Coverage, the spread of the errors against the stated u, and per DUT the mean U
    (first order and Monte Carlo) and the components' mean shares."""
    errors = np.array([o.error_rel for o in outcomes])
    u_c = np.array([o.U_k2_lm / 2 / o.true_lm for o in outcomes])
    per_dut: dict[str, dict[str, Any]] = {}
    for dut in dict.fromkeys(o.dut for o in outcomes):
        mine = [o for o in outcomes if o.dut == dut]
        names = list(mine[0].shares)
        per_dut[dut] = {
            "runs": len(mine), "covered": sum(o.covered for o in mine),
            "U_k2_rel": float(np.mean([o.U_k2_lm / o.true_lm for o in mine])),
            "mc_U_k2_rel": float(np.mean([o.mc_U_k2_lm / o.true_lm for o in mine])),
            "shares": {n: float(np.mean([o.shares.get(n, 0.0) for o in mine])) for n in names},
            "ks_z_rms": float(np.sqrt(np.mean([o.ks_z**2 for o in mine]))),
            "ks_error_rms": float(np.sqrt(np.mean([o.parts["ks"] ** 2 for o in mine]))),
            "u_ks": float(np.mean([o.u_rel["ks"] for o in mine])),
            "ks_sources": {n: float(np.mean([o.ks_sources.get(n, 0.0) for o in mine]))
                           for n in mine[0].ks_sources},
        }
    return {"runs": len(outcomes), "covered": sum(o.covered for o in outcomes),
            "rms_error_rel": float(np.sqrt(np.mean(errors**2))),
            "mean_u_c_rel": float(np.mean(u_c)),
            "z_rms": float(np.sqrt(np.mean((errors / u_c) ** 2))),
            "ks_z_rms": float(np.sqrt(np.mean([o.ks_z**2 for o in outcomes]))),
            "component_z_rms": component_z(outcomes),
            "mc_disagrees": sum(o.mc_disagrees for o in outcomes), "per_dut": per_dut}


def table(s: Mapping[str, Any]) -> str:
    """The summary as text: one row per DUT, then each component's mean share."""
    lines = [f"covered {s['covered']}/{s['runs']}; rms error {100 * s['rms_error_rel']:.4f} %, "
             f"mean u_c {100 * s['mean_u_c_rel']:.4f} % (rms of error/u_c "
             f"{s['z_rms']:.2f}); fisheye ks: rms of error/u(ks) {s['ks_z_rms']:.2f}; "
             f"MC disagrees in {s['mc_disagrees']}",
             "rms of error/u per component: " + ", ".join(
                 f"{k} {v:.2f}" for k, v in s["component_z_rms"].items())]
    names = list(dict.fromkeys(n for d in s["per_dut"].values() for n in d["shares"]))
    lines.append(f"{'DUT':<13} {'runs':>4} {'cov':>4} {'U1st %':>7} {'U_MC %':>7} "
                 f"{'ks z':>5} " + " ".join(f"{n[:10]:>10}" for n in names))
    for dut, d in s["per_dut"].items():
        lines.append(f"{dut:<13} {d['runs']:>4} {d['covered']:>4} {100 * d['U_k2_rel']:>7.4f} "
                     f"{100 * d['mc_U_k2_rel']:>7.4f} {d['ks_z_rms']:>5.2f} "
                     + " ".join(f"{d['shares'].get(n, 0.0):>10.1f}" for n in names))
    lines.append("u(ks) from the fisheye pipeline's Monte Carlo (relative, mean over the runs):")
    for dut, d in s["per_dut"].items():
        lines.append(f"  {dut:<13} rms ks error {100 * d['ks_error_rms']:.4f} %, u(ks) "
                     f"{100 * d['u_ks']:.4f} %: " + ", ".join(
                         f"{n} {100 * v:.4f} %" for n, v in d["ks_sources"].items()))
    return "\n".join(lines)


RATIO_COMPONENTS = ("i_dut", "i_std", "stabilisation drift", "photometer non-linearity")


def component_z(outcomes: list[RunOutcome]) -> dict[str, float]:
    """Per component, the rms over the runs of its error against the twin's truth divided by
    the u the budget states for it (about 1 when the u is right; the photometer ratio against
    its components' combined u with the budget's correlation terms)."""
    out = {}
    for name in ("flux_std", "ks", "F", "alpha_v"):
        out[name] = float(np.sqrt(np.mean([_z(o.parts[name], o.u_rel[name]) ** 2
                                           for o in outcomes])))
    out["photometer ratio"] = float(np.sqrt(np.mean([
        _z(o.parts["photometer ratio"], math.sqrt(max(0.0, sum(
            o.u_rel.get(n, 0.0) ** 2 for n in RATIO_COMPONENTS) + o.ratio_correlation_rel2))
           ) ** 2 for o in outcomes])))
    return out


def _z(error: float, u: float) -> float:
    """An error in units of its stated u (infinite when the budget states none)."""
    return error / u if u > 0 else (math.inf if error else 0.0)
