"""The calibration records ``spherelab sim`` writes beside its station file, in two modes.

``certificates`` — only what a lab receives from outside: the standard lamps' certificates
(flux, spectrum, relative intensity), the photometer head's s_rel, the spectroradiometers'
responsivity certificates, the reference photometer's certificate (A/lx, s_rel), and the
declared sphere geometry (the drawing: radius, baffles, lamp holder, ports). Everything else a
lab must measure with the calibration protocols. Also in both modes the ``external_aperture``
record of the absolute method: the aperture's area from its certificate, ka and β a lab's
characterisation — here the twin's values, so the record is labelled ``virtual-lab-truth``
(``provenance.fields`` says which field is which).

``all`` (the quick start's default) — the certificates plus every record the twin derives from
its own truth: the SRDF, the sphere's T_rel, and for each served camera its ``camera_intrinsics``
(the lens and pose as built) and ``flat_field`` (vignetting × PRNU); the sphere geometry is then
the as-built one. Each of these carries ``"label": "virtual-lab-truth"`` in its provenance, so a
result computed with them says so (the record's provenance is in the result's correction
sources, its label in ``provenance.calibrations``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import fisheye_camera as cam
from .truth import calibration_records

if TYPE_CHECKING:  # pragma: no cover
    from .lab import VirtualLab

TRUTH_LABEL = "virtual-lab-truth"
CERTIFICATE_LABEL = "certificate"
DRAWING_LABEL = "drawing"
MODES = ("all", "certificates")
# records a lab receives with its equipment (by record-name prefix)
_CERTIFICATES = ("standard_lamp.", "photometer_s_rel", "spectrometer_certificate.",
                 "reference_photometer")
# records part certificate, part the lab's own characterisation: written in both modes; the
# characterised values here are the twin's (labelled so), the certified ones say so per field
_MIXED = {"external_aperture": {"area_m2": CERTIFICATE_LABEL, "ka": TRUTH_LABEL,
                                "beta": TRUTH_LABEL, "port_theta_deg": DRAWING_LABEL,
                                "port_phi_deg": DRAWING_LABEL, "source_distance_m": DRAWING_LABEL,
                                "source_radius_m": DRAWING_LABEL}}


def _base_provenance(lab: VirtualLab) -> dict[str, Any]:
    return {"source": "spherelab virtual lab", "scenario": lab.scenario.name,
            "scenario_file": str(lab.scenario.file)}


def _labelled(record: dict[str, Any], label: str) -> dict[str, Any]:
    return {**record, "provenance": {**(record.get("provenance") or {}), "label": label}}


def _is_certificate(name: str) -> bool:
    return any(name == p or (p.endswith(".") and name.startswith(p)) for p in _CERTIFICATES)


def auxiliary_lamp_record(lab: VirtualLab) -> dict[str, Any] | None:
    """The auxiliary lamp as the drawing places it: its port, ``inset_m`` inside the wall, in
    the record frame, and the baffle in front of it (the scenario's baffle on the port's
    axis). None when the lab has no auxiliary lamp or no baffle on its axis."""
    lamps = lab.lamps_of_kind("auxiliary")
    if not lamps:
        return None
    lamp = lab.lamp(lamps[0])
    sphere = lab.sphere
    axis = sphere.wall_point(lamp.port_theta_deg, lamp.port_phi_deg) / float(sphere.radius_m)
    baffle = None
    for d in getattr(sphere.twin, "discs", ()):
        c = np.asarray(d.centre, float)
        if np.linalg.norm(np.cross(c / np.linalg.norm(c), axis)) < 1e-6 and c @ axis > 0:
            baffle = str(d.baffle.name)
    if baffle is None:
        return None
    position = sphere.wall_point(lamp.port_theta_deg, lamp.port_phi_deg, lamp.inset_m)
    return {"name": str(lamps[0]), "position_m": cam._record_point(position), "baffle": baffle}


def coating_reflectance(lab: VirtualLab) -> float:
    """The coating's reflectance as its certificate gives it, weighted by V(λ) (the fisheye
    camera is photopic): what the drawing declares as the wall's mean reflectance."""
    from spherelab.photometry import cie  # data only: the V(λ) table

    wl = np.asarray(lab.wavelength_nm, float)
    v = cie.v_lambda(wl)
    return round(float(np.sum(v * lab.sphere.reflectance) / np.sum(v)), 4)


def station_records(lab: VirtualLab, mode: str = "all") -> dict[str, dict[str, Any]]:
    """Record name → record for the station file's ``[calibrations]``."""
    if mode not in MODES:
        raise ValueError(f"--calibrations {mode!r}: use one of {', '.join(MODES)}")
    out: dict[str, dict[str, Any]] = {}
    for name, rec in calibration_records(lab).items():
        if name in _MIXED:
            out[name] = _labelled(rec, TRUTH_LABEL)
            out[name]["provenance"]["fields"] = dict(_MIXED[name])
        elif _is_certificate(name):
            out[name] = _labelled(rec, CERTIFICATE_LABEL)
        elif mode == "all":
            out[name] = _labelled(rec, TRUTH_LABEL)
    geometry = {"kind": "sphere_geometry", **cam.geometry_record(lab)}
    aux = auxiliary_lamp_record(lab)
    served = getattr(lab, "camera_sims", None) or {}
    renders = {getattr(sim, "render_mode", "lab") for sim in list(served.values())[:1]}
    # as built, the ``lab`` render lights the wall with the auxiliary lamp's inter-reflected
    # light only (its direct light taken as baffled everywhere): that sphere has no lamp whose
    # direct light the pipeline should take out. The drawing places the lamp when it lists the
    # lamp's baffle (the lab render's objects do not include it).
    declared = {o["name"] for o in geometry["occluders"] if o["kind"] == "disc"}
    if aux is not None and aux["baffle"] in declared and (mode != "all" or "lab" not in renders):
        geometry["auxiliary_lamp"] = aux
        geometry["wall_reflectance"] = coating_reflectance(lab)
    if mode == "all":
        out["sphere_geometry"] = {**geometry, "provenance": {
            **_base_provenance(lab), "as_built": True, "label": TRUTH_LABEL}}
        # one camera_intrinsics / flat_field slot per station: the first camera's
        for sim in list(served.values())[:1]:
            s = sim.sensor
            prov = {**_base_provenance(lab), "camera": sim.name, "serial": sim.serial,
                    "label": TRUTH_LABEL}
            out["camera_intrinsics"] = {"kind": "camera_intrinsics", "provenance": prov,
                                        **cam.intrinsics_record(sim.lens, sim.mount, s.width,
                                                                s.height)}
            out["flat_field"] = {"kind": "flat_field", "provenance": prov,
                                 **cam.flat_field_record(sim)}
    else:
        out["sphere_geometry"] = {**geometry, "provenance": {
            **_base_provenance(lab), "declared": "the sphere's drawing (nominal positions "
            "and sizes)", "label": DRAWING_LABEL}}
    return out


def write_records(lab: VirtualLab, directory: str | Path, mode: str = "all"
                  ) -> dict[str, Path]:
    """Write every record of ``mode`` as JSON into ``directory``; record name → path."""
    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    paths = {}
    for key, record in station_records(lab, mode).items():
        path = directory / f"{key}.json"
        path.write_text(json.dumps(record), encoding="utf-8")
        paths[key] = path
    return paths
