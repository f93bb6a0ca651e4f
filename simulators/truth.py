"""Ground truth of the virtual lab, computed by the twin from its own simulated signals.

Every correction factor is a ratio of photocurrents the lab would produce (``VirtualLab.
photocurrent_of``: the radiosity twin's detector signal through the head's s_rel), per lumen
of each lamp's rated spectrum, never an equation of the analysis:

* ``cv`` = (Φ_DUT/Φ_std)/(i_DUT/i_std), the whole correction (3.3)–(3.4): each lamp mounted
  alone, its own object absorption in the sphere, its own spectrum and distribution;
* ``ks`` = (i_std/Φ_std)/(i_DUT/Φ_DUT) at λ_ref in the empty sphere: the spatial part alone
  ((3.5) approximates it from K and the distributions);
* ``F`` = (i_cal/Φ_cal)/(i_DUT/Φ_DUT) for the two spectra from one isotropic lamp at the
  centre of the empty sphere: the spectral part alone ((3.8) approximates it from s_rel, T_rel);
* ``alpha_v`` = i_aux(reference mounted)/i_aux(DUT mounted) from the auxiliary lamp's
  signals (3.9), (3.13).

cv is the number the daemon's ks·αv·F must reproduce; each DUT's ``cross_term`` (per
standard) = cv/(ks·αv·F) − 1 says how far this sphere is from the factorisation (spectral ×
spatial × absorption) the method assumes. Luminous flux and CCT come from the lab's own
quadrature (``quadrature.py``).

Also the calibration records a real lab would hold (the SRDF resampled on the record grid,
photometer s_rel, sphere T_rel, standard-lamp certificates), labelled ``virtual-lab-truth``:
they are the twin's truth, exact, which the simulator writes beside its station file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import quadrature as quad
from .lamps import ExternalReferenceSource, Lamp, TungstenLamp

if TYPE_CHECKING:  # pragma: no cover
    from .lab import VirtualLab

PROVENANCE_LABEL = "virtual-lab-truth"


def _rated_spectrum(lab: VirtualLab, name: str) -> np.ndarray:
    lamp = lab.lamp(name)
    return lamp.relative_spectrum(lamp.rated_current_a)  # W/nm per lumen


def current_per_lm(lab: VirtualLab, name: str, mounted: str | None) -> float:
    """Noise-free photocurrent per lumen of lamp ``name`` at its rated point, ``mounted`` in
    the sphere (the lamp itself, another object, or None)."""
    return lab.photocurrent_of(name, _rated_spectrum(lab, name), mounted)


def _spatial(lab: VirtualLab, name: str) -> float:
    """Detector irradiance per unit flux of the lamp at λ_ref in the empty sphere."""
    ref = np.array([lab.sphere.reference_wavelength_nm])
    return float(lab.sphere.signal_per_flux(lab._responses[name], 0.0, wavelength_nm=ref)[0])


def spatial_ks(lab: VirtualLab, dut: str, standard: str) -> float:
    """ks = (i_std/Φ_std)/(i_DUT/Φ_DUT) at λ_ref, empty sphere: the spatial part alone."""
    return _spatial(lab, standard) / _spatial(lab, dut)


def spectral_f(lab: VirtualLab, dut: str, calibration: str) -> float:
    """F = (i_cal/Φ_cal)/(i_DUT/Φ_DUT) for the two rated spectra from one isotropic lamp at
    the centre of the empty sphere: the spectral part alone."""
    w = lab.photometer.spectral_weights(lab.sphere.signal_per_flux(lab.sphere.isotropic, 0.0))
    return float((w @ _rated_spectrum(lab, calibration)) / (w @ _rated_spectrum(lab, dut)))


def self_absorption_alpha(lab: VirtualLab, dut: str, reference: str | None) -> float:
    """αv = i_aux(reference mounted)/i_aux(DUT mounted) (3.9); ``reference`` None: the empty
    sphere (3.13). From the auxiliary lamp's simulated signals."""
    aux = lab.lamps_of_kind("auxiliary")
    if not aux:
        return 1.0
    return current_per_lm(lab, aux[0], reference) / current_per_lm(lab, aux[0], dut)


def pair_truth(lab: VirtualLab, dut: str, standard: str) -> dict[str, float]:
    ks = spatial_ks(lab, dut, standard)
    f = spectral_f(lab, dut, standard)
    alpha = self_absorption_alpha(lab, dut, standard)
    cv = current_per_lm(lab, standard, standard) / current_per_lm(lab, dut, dut)
    return {"ks": ks, "F": f, "alpha_v": alpha, "cv": cv}


def cross_term(factors: dict[str, float]) -> float:
    """cv/(ks·αv·F) − 1: how far this sphere is from the method's factorisation."""
    return factors["cv"] / (factors["ks"] * factors["alpha_v"] * factors["F"]) - 1.0


def absolute_truth(lab: VirtualLab, dut: str, source: str) -> dict[str, float]:
    """The absolute method (3.11)–(3.13) for a DUT against the external reference source:
    ks of the beam's first hit against the DUT (λ_ref, empty sphere, without β), αv against
    the empty sphere, F_DUT against the source's spectrum, the scenario's ka and β, and cv
    from the simulated signals: Φ_DUT = cv·(i_DUT/i_ext)·Φ_ref with Φ_ref = Ev,read·A."""
    ext = lab.lamp(source)
    assert isinstance(ext, ExternalReferenceSource)
    ks = _spatial(lab, source) / _spatial(lab, dut)
    alpha = self_absorption_alpha(lab, dut, None)
    f_dut = spectral_f(lab, dut, source)
    f_ref = reference_head_ratio(lab, source)
    centre_lx = ext.illuminance_lx / ext.ka  # the true illuminance at the aperture centre
    reading_lx = centre_lx * f_ref  # what the reference head reads there (noise-free)
    flux_ref = reading_lx * ext.aperture_area_m2  # (3.10) as the daemon computes it
    # i_ext per lumen entering (its 1/β included), Φ_ref = Φ_in·F_ref/ka
    cv = current_per_lm(lab, source, None) * ext.ka / (f_ref * current_per_lm(lab, dut, dut))
    return {
        "ks": ks,
        "alpha_v": alpha,
        "F_dut": f_dut,
        "F_ref": f_ref,
        "ka": ext.ka,
        "beta": ext.beta,
        "cv": cv,
        "cross_term": cv / (ks * ext.ka * alpha * f_dut / (ext.beta * f_ref)) - 1.0,
        "srdf_ext": lab.srdf_ext(ext),  # over the footprint the beam lights
        "srdf_ext_point": lab.srdf_ext_point(ext),  # a pencil beam along its axis
        "illuminance_reading_lx": reading_lx,
        "aperture_area_m2": ext.aperture_area_m2,
        "flux_ref_lm": flux_ref,
        "flux_in_lm": ext.certified_flux_lm,  # what truly enters at the rated current
    }


def reference_head_ratio(lab: VirtualLab, source: str) -> float:
    """What the reference head reads per true lux of the source's rated spectrum at the
    aperture (its responsivity is for illuminant A): F_ref as (3.11) divides by it, 1 without
    a reference head (an ideal standard photometer)."""
    head = lab.reference_head
    if head is None:
        return 1.0
    e = _rated_spectrum(lab, source)  # W/nm per lumen: the shape is what matters
    return head.current_a(e) / (head.responsivity_a_per_lx * quad.luminous_flux(
        lab.wavelength_nm, e))


def lamp_truth(lab: VirtualLab, name: str, t_s: float) -> dict[str, Any]:
    lamp: Lamp = lab.lamp(name)
    g = lab.sphere.grid
    rated_flux = lamp.rated_flux_lm(t_s)
    out: dict[str, Any] = {
        "kind": lamp.kind,
        "flux_lm": rated_flux,
        "flux_now_lm": lamp.flux_lm(t_s),
        "rated_current_a": lamp.rated_current_a,
        "current_a": lamp.current_a(),
        "open_filament": lamp.open_filament,
        "burn_hours": lamp.burn_hours(t_s),
        "absorption": lamp.absorption,
        "object_factor": lab.sphere.object_factor(lamp.absorption),
        # the rated state's flux from its spectrum and from its distribution (the lab's own
        # quadrature): equal by construction, reported as evidence
        "flux_from_spectrum_lm": quad.luminous_flux(
            lab.wavelength_nm, lamp.rated_spectral_flux_w_per_nm(t_s)),
        "flux_from_intensity_lm": quad.angular_flux(
            g.theta_deg, g.phi_deg, rated_flux * lamp.intensity_per_lm),
    }
    if isinstance(lamp, TungstenLamp):
        out["temperature_k"] = lamp.temperature_k(lamp.rated_current_a)
    return out


def truth(lab: VirtualLab) -> dict[str, Any]:
    """The public truth JSON (plus more keys: sphere, photometer, absolute method)."""
    with lab._lock:
        t = lab.clock.now()
        standards = lab.lamps_of_kind("standard")
        externals = lab.lamps_of_kind("external")
        duts: dict[str, Any] = {}
        for name in lab.lamps_of_kind("dut"):
            lamp = lab.lamp(name)
            spectrum = lamp.rated_spectral_flux_w_per_nm(t)
            vs = {std: pair_truth(lab, name, std) for std in standards}
            entry: dict[str, Any] = {
                "vs": vs,
                "cct_k": quad.cct_k(lab.wavelength_nm, spectrum),
                "cross_term": {std: cross_term(f) for std, f in vs.items()},
            }
            if externals:
                entry["absolute"] = {ext: absolute_truth(lab, name, ext) for ext in externals}
            duts[name] = entry
        s = lab.sphere
        return {
            "scenario": lab.scenario.name,
            "lab_time_s": t,
            "mounted": lab.mounted(),
            "lamps": {name: lamp_truth(lab, name, t) for name in lab.lamps},
            "duts": duts,
            "sphere": {
                "radius_m": s.radius_m,
                "port_fraction": s.port_fraction,
                "reflectance_at_reference": s.reflectance_ref,
                "reference_wavelength_nm": s.reference_wavelength_nm,
                "multiplier": s.multiplier_ref,
                "srdf_min": float(s.srdf.min()),
                "srdf_max": float(s.srdf.max()),
                "mesh_cells": s.twin.mesh.n_cells,
                "features": list(s.feature_names),
            },
            "photometer": {
                "f1_prime": lab.photometer.f1_prime,
                "responsivity_a_per_lm": lab.photometer.responsivity_a_per_lm,
                "dark_current_a": lab.photometer.dark_a,
            },
        }


def true_distribution(lab: VirtualLab, name: str) -> dict[str, Any]:
    """A lamp's true relative intensity distribution (cd per lm, (2.3) integrates to 1) and its
    luminous intensity at the rated point — what a goniophotometer would measure."""
    lamp = lab.lamp(name)
    g = lab.sphere.grid
    rated = lamp.rated_flux_lm(lab.clock.now())
    return {"lamp": name, "theta_deg": g.theta_deg.tolist(), "phi_deg": g.phi_deg.tolist(),
            "relative_intensity": lamp.intensity_per_lm.tolist(),
            "rated_flux_lm": rated}


def true_srdf(lab: VirtualLab) -> dict[str, Any]:
    g = lab.sphere.grid
    return {"theta_deg": g.theta_deg.tolist(), "phi_deg": g.phi_deg.tolist(),
            "srdf": lab.sphere.srdf.tolist(),
            "features": [dict(f) for f in lab.sphere.features]}


# --- calibration records -----------------------------------------------------------------------

def _provenance(lab: VirtualLab) -> dict[str, Any]:
    return {"source": PROVENANCE_LABEL, "scenario": lab.scenario.name,
            "scenario_file": str(lab.scenario.file), "exact": True}


def calibration_records(lab: VirtualLab) -> dict[str, dict[str, Any]]:
    """What a lab keeps on file, keyed by record name (``standard_lamp.NAME`` per lamp)."""
    s = lab.sphere
    wl = lab.wavelength_nm.tolist()
    records: dict[str, dict[str, Any]] = {
        "srdf": {
            "kind": "srdf", "provenance": _provenance(lab),
            "theta_deg": s.grid.theta_deg.tolist(), "phi_deg": s.grid.phi_deg.tolist(),
            "srdf": np.round(s.srdf, 9).tolist(),
        },
        "photometer_s_rel": {
            "kind": "photometer_s_rel", "provenance": _provenance(lab),
            "wavelength_nm": wl, "s_rel": lab.photometer.s_rel.tolist(),
            "f1_prime": lab.photometer.f1_prime,
        },
        "sphere_t_rel": {
            "kind": "sphere_t_rel", "provenance": _provenance(lab),
            "wavelength_nm": wl, "t_rel": s.t_rel.tolist(),
        },
    }
    for name in lab.lamps_of_kind("standard"):
        lamp = lab.lamp(name)
        assert isinstance(lamp, TungstenLamp)
        records[f"standard_lamp.{name}"] = {
            "kind": "standard_lamp_certificate", "provenance": _provenance(lab),
            "lamp": name,
            "certified_current_a": lamp.certified_current_a,
            "certified_voltage_v": lamp.certified_voltage_v,
            "certified_flux_lm": lamp.certified_flux_lm,
            "certified_temperature_k": lamp.certified_temperature_k,
            "polarity": lamp.polarity,
            "certified_burn_hours": lamp.certified_burn_hours,
            "max_burn_hours": lamp.max_burn_hours,
            "max_step_a": lamp.max_step_a,
            "warmup_tau_s": lamp.warmup_tau_s,
            "wavelength_nm": wl,
            "relative_spectrum": lamp.relative_spectrum(lamp.certified_current_a).tolist(),
            "theta_deg": s.grid.theta_deg.tolist(), "phi_deg": s.grid.phi_deg.tolist(),
            "relative_intensity": np.round(lamp.intensity_per_lm, 12).tolist(),
        }
    # the spectroradiometer's maker's certificate (relative responsivity, slit): with a standard
    # lamp it gives the sphere's T_rel (photometry.spectroradiometry)
    from .ocean import spectrometer_certificate  # the Ocean firmware model owns its optics

    for spec in lab.instruments:
        if spec.kind == "spectrometer":
            record = spectrometer_certificate(spec)
            record["provenance"] = _provenance(lab)
            records[f"spectrometer_certificate.{spec.name}"] = record
    head = lab.reference_head
    if head is not None:
        # the illuminance head's calibration certificate: R (A/lx) for CIE illuminant A with
        # its standard uncertainty, and the head's s_rel
        served = [s.name for s in lab.instruments if s.kind == "photometer"
                  and s.params.get("head") == "reference"]
        records["reference_photometer"] = {
            "kind": "reference_photometer", "provenance": _provenance(lab),
            "instrument": served[0] if served else "reference_photometer",
            "serial": head.serial,
            "responsivity_a_per_lx": head.responsivity_a_per_lx,
            "u_responsivity_rel": head.responsivity_u_rel,
            "calibration_source": "CIE illuminant A",
            "wavelength_nm": wl, "s_rel": head.s_rel.tolist(), "f1_prime": head.f1_prime,
        }
    for name in lab.lamps_of_kind("external"):
        ext = lab.lamp(name)
        assert isinstance(ext, ExternalReferenceSource)
        # the aperture's area (its calibration certificate) and the set-up's ka and β (a lab
        # characterisation; here the twin's own values)
        records["external_aperture"] = {
            "kind": "external_aperture", "provenance": _provenance(lab), "source": name,
            "area_m2": ext.aperture_area_m2, "u_area_m2": ext.aperture_area_u_m2,
            "ka": ext.ka, "u_ka": ext.ka_u, "beta": ext.beta, "u_beta": ext.beta_u,
            # the set-up's geometry (the drawing): the port the beam enters by, the lamp's
            # distance behind the aperture and its emitting radius — its footprint follows
            "port_theta_deg": ext.port_theta_deg, "port_phi_deg": ext.port_phi_deg,
            "source_distance_m": ext.source_distance_m,
            "u_source_distance_m": ext.source_distance_u_m,
            "source_radius_m": ext.source_radius_m,
        }
    return records


def write_calibration_records(lab: VirtualLab, directory: str | Path) -> dict[str, Path]:
    """Write every record as JSON into ``directory``; returns record name → absolute path."""
    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    paths = {}
    for key, record in calibration_records(lab).items():
        path = directory / f"{key}.json"
        path.write_text(json.dumps(record), encoding="utf-8")
        paths[key] = path
    return paths
