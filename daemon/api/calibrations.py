"""Validation of uploaded calibration records, per kind: shapes, grids, units, ranges.

Each validator takes the JSON payload and returns a summary (what GET /calibrations shows
without the bulk data) or raises :class:`CalibrationInvalid` listing every problem.  The rules
follow what the photometry core needs: an SRDF map on a θ grid spanning 0–180° and a φ grid
spanning 0–360° (3.5); spectral responsivities covering the visible range 380–780 nm (3.8).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from spherelab.photometry.sphere import angular_map_problems

VISIBLE_NM = (380.0, 780.0)
# what a photometer head, a sphere coating and a spectroradiometer can be characterised over:
# a record beyond it is a unit mistake (µm, Å, indices), not data
SPECTRAL_LIMITS_NM = (200.0, 2500.0)


class CalibrationInvalid(ValueError):
    def __init__(self, kind: str, problems: list[tuple[str, str]]):
        self.kind = kind
        self.problems = problems
        super().__init__(
            f"{kind} payload: " + "; ".join(f"{name}: {reason}" for name, reason in problems)
        )


class _P:
    def __init__(self, kind: str, payload: Any):
        self.kind = kind
        self.problems: list[tuple[str, str]] = []
        if not isinstance(payload, dict):
            self.fail("payload", "must be a JSON object")
            self.payload: dict[str, Any] = {}
        else:
            self.payload = payload

    def fail(self, name: str, reason: str) -> None:
        self.problems.append((name, reason))

    def done(self) -> None:
        if self.problems:
            raise CalibrationInvalid(self.kind, self.problems)

    def name(self, key: str, alias: str | None = None) -> str:
        """The field as the client spelt it, for the error message."""
        if key not in self.payload and alias is not None and alias in self.payload:
            return f"payload.{alias}"
        return f"payload.{key}"

    def array(self, key: str, ndim: int, alias: str | None = None) -> np.ndarray | None:
        if key not in self.payload and alias is not None and alias in self.payload:
            key = alias  # the virtual lab's record files name the values by quantity
        name = f"payload.{key}"
        if key not in self.payload:
            self.fail(name, "missing")
            return None
        try:
            arr = np.asarray(self.payload[key], dtype=float)
        except (TypeError, ValueError):
            self.fail(name, f"must be a {ndim}-D array of numbers (rows of equal length)")
            return None
        if arr.ndim != ndim:
            self.fail(name, f"must be {ndim}-D, got {arr.ndim}-D with shape {arr.shape}")
            return None
        if arr.size == 0:
            self.fail(name, "must not be empty")
            return None
        if not np.all(np.isfinite(arr)):
            self.fail(name, "contains NaN or infinite values")
            return None
        return arr

    def number(
        self, key: str, *, positive: bool = True, required: bool = True, alias: str | None = None
    ) -> float | None:
        if key not in self.payload and alias is not None and alias in self.payload:
            key = alias
        name = f"payload.{key}"
        v = self.payload.get(key)
        if v is None:
            if required:
                self.fail(name, "missing; give a number")
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.fail(name, f"must be a finite number, not {v!r}")
            return None
        if positive and v <= 0:
            self.fail(name, f"must be > 0, not {v}")
            return None
        return float(v)

    def unit(self, expected: str) -> None:
        u = self.payload.get("unit", expected)
        if u != expected:
            self.fail("payload.unit", f"must be {expected!r} (got {u!r}); convert before upload")


def _increasing(p: _P, name: str, arr: np.ndarray) -> bool:
    if arr.size < 2 or not np.all(np.diff(arr) > 0):
        p.fail(name, "must be strictly increasing with at least two points")
        return False
    return True


def _angular(kind: str, alias: str, *, strictly_positive: bool
             ) -> Callable[[Any], dict[str, Any]]:
    """A map over the sphere on a (θ, φ) grid: the SRDF (> 0 everywhere) or a lamp's relative
    intensity distribution (≥ 0, not all zero — a goniophotometer record)."""
    return lambda payload: _angular_check(kind, alias, strictly_positive, payload)


def _angular_check(kind: str, alias: str, strictly_positive: bool,
                   payload: Any) -> dict[str, Any]:
    p = _P(kind, payload)
    vkey = "values" if "values" in p.payload or alias not in p.payload else alias
    fields = {"theta_deg": "theta_deg", "phi_deg": "phi_deg", "values": vkey}
    for key in fields.values():
        if key not in p.payload:
            p.fail(f"payload.{key}", "missing")
    p.unit("relative")
    if all(key in p.payload for key in fields.values()):
        # the one check of a map over the sphere (photometry), with the client's field names
        for arg, reason in angular_map_problems(
            p.payload["theta_deg"], p.payload["phi_deg"], p.payload[vkey],
            srdf=strictly_positive,
        ):
            p.fail(f"payload.{fields[arg]}", reason)
    p.done()
    values = np.asarray(p.payload[vkey], dtype=float)
    return {
        "theta_points": len(p.payload["theta_deg"]),
        "phi_points": len(p.payload["phi_deg"]),
        "min": float(values.min()),
        "max": float(values.max()),
        "unit": "relative",
    }


def _spectral(kind: str, alias: str, *, peak_normalised: bool = False
              ) -> Callable[[Any], dict[str, Any]]:
    def check(payload: Any) -> dict[str, Any]:
        p = _P(kind, payload)
        wl = p.array("wavelength_nm", 1)
        values = p.array("values", 1, alias=alias)
        p.unit("relative")
        vname = p.name("values", alias)
        if wl is not None and _increasing(p, "payload.wavelength_nm", wl):
            if wl[0] > VISIBLE_NM[0] or wl[-1] < VISIBLE_NM[1]:
                p.fail(
                    "payload.wavelength_nm",
                    f"must cover {VISIBLE_NM[0]:g}–"
                    f"{VISIBLE_NM[1]:g} nm, got {wl[0]:g}–{wl[-1]:g} nm",
                )
            if wl[0] < SPECTRAL_LIMITS_NM[0] or wl[-1] > SPECTRAL_LIMITS_NM[1]:
                p.fail(
                    "payload.wavelength_nm",
                    f"must lie within {SPECTRAL_LIMITS_NM[0]:g}–{SPECTRAL_LIMITS_NM[1]:g} nm, "
                    f"got {wl[0]:g}–{wl[-1]:g} nm; give wavelengths in nm",
                )
        if values is not None:
            if wl is not None and values.size != wl.size:
                p.fail(vname, f"has {values.size} points, wavelength_nm has {wl.size}")
            if np.any(values < 0):
                p.fail(vname, "must not be negative")
            elif np.max(values) <= 0:
                p.fail(vname, "must not be all zero")
            elif peak_normalised and abs(float(np.max(values)) - 1.0) > 1e-3:
                p.fail(vname, f"must be normalised to its peak (max 1), got max "
                       f"{float(np.max(values)):.6g}; divide by the maximum")
        p.done()
        assert wl is not None
        return {
            "points": int(wl.size),
            "wavelength_nm": [float(wl[0]), float(wl[-1])],
            "unit": "relative",
        }

    return check


def _image_size(p: _P) -> tuple[int, int] | None:
    size = p.payload.get("image_size_px")
    if (
        not isinstance(size, list)
        or len(size) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size)
    ):
        p.fail("payload.image_size_px", "must be [width, height] in pixels, positive integers")
        return None
    return size[0], size[1]


CAMERA_MODELS = (
    "pinhole",
    "equidistant",
    "equisolid",
    "orthographic",
    "stereographic",
    "kannala_brandt",
)


def _camera(payload: Any) -> dict[str, Any]:
    p = _P("camera_intrinsics", payload)
    model = p.payload.get("model")
    if model not in CAMERA_MODELS:
        p.fail("payload.model", f"{model!r} must be one of {', '.join(CAMERA_MODELS)}")
    size = _image_size(p)
    f = p.array("focal_length_px", 1)
    c = p.array("principal_point_px", 1)
    if f is not None and (f.size != 2 or np.any(f <= 0)):
        p.fail("payload.focal_length_px", "must be [fx, fy] > 0 in pixels")
    if c is not None:
        if c.size != 2:
            p.fail("payload.principal_point_px", "must be [cx, cy] in pixels")
        elif size is not None and not (0 <= c[0] <= size[0] and 0 <= c[1] <= size[1]):
            p.fail("payload.principal_point_px", f"{c.tolist()} lies outside the {size} image")
    if "distortion" in p.payload:
        p.array("distortion", 1)
    p.done()
    return {"model": model, "image_size_px": list(size or ())}


def _flat_field(payload: Any) -> dict[str, Any]:
    p = _P("flat_field", payload)
    size = _image_size(p)
    values = p.array("values", 2, alias="flat")
    vname = p.name("values", "flat")
    p.unit("relative")
    if values is not None:
        if size is not None and values.shape != (size[1], size[0]):
            p.fail(
                vname,
                f"shape {values.shape} must be (height, width) = ({size[1]}, {size[0]})",
            )
        # 0 marks a pixel with no response (a fisheye's corners outside its image circle)
        if np.any(values < 0) or not np.any(values > 0):
            p.fail(vname, "flat-field gains must be > 0 (0 only where no light reaches)")
    p.done()
    assert values is not None
    return {
        "image_size_px": list(size or ()),
        "min": float(values.min()),
        "max": float(values.max()),
        "unit": "relative",
    }


def _lamp_certificate(payload: Any) -> dict[str, Any]:
    p = _P("lamp_certificate", payload)
    lamp = p.payload.get("lamp")
    if not isinstance(lamp, str) or not lamp:
        p.fail("payload.lamp", "name the lamp the certificate is for")
    # aliases: the virtual lab's standard_lamp_certificate record (docs/station-file.md)
    flux = p.number("flux_lm", alias="certified_flux_lm")
    cur = p.number("current_a", alias="certified_current_a")
    p.number("voltage_v", required=False, alias="certified_voltage_v")
    u = p.number("u_k2_lm", positive=False, required="certified_flux_lm" not in p.payload)
    if u is not None and u < 0:
        p.fail("payload.u_k2_lm", "an expanded uncertainty cannot be negative")
    if u is not None and flux is not None and u >= flux:
        p.fail("payload.u_k2_lm", f"{u} lm is not smaller than the flux {flux} lm; check units")
    pol = p.payload.get("polarity", "+")
    if pol not in ("+", "-"):
        p.fail("payload.polarity", 'must be "+" or "-" as certified (centre contact polarity)')
    p.done()
    return {"lamp": lamp, "flux_lm": flux, "current_a": cur, "u_k2_lm": u}


def _spectrometer_certificate(payload: Any) -> dict[str, Any]:
    p = _P("spectrometer_certificate", payload)
    wl = p.array("wavelength_nm", 1)
    values = p.array("values", 1, alias="responsivity_rel")
    vname = p.name("values", "responsivity_rel")
    if wl is not None and _increasing(p, "payload.wavelength_nm", wl) and values is not None:
        if values.size != wl.size:
            p.fail(vname, f"has {values.size} points, wavelength_nm has {wl.size}")
        if np.any(values < 0) or np.max(values) <= 0:
            p.fail(vname, "must be ≥ 0 and not all zero")
    if "fwhm_nm" in p.payload:
        p.number("fwhm_nm")
    p.done()
    assert wl is not None
    return {
        "points": int(wl.size),
        "wavelength_nm": [float(wl[0]), float(wl[-1])],
        "instrument": p.payload.get("instrument"),
    }


def _vector(p: _P, name: str, value: Any) -> np.ndarray | None:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        p.fail(name, "must be [x, y, z] in metres (the sphere's frame, centre at 0), finite")
        return None
    return v


def _sphere_geometry(payload: Any) -> dict[str, Any]:
    """The sphere as the lab's drawing declares it (docs/station-file.md): radius, ports on the
    wall, occluders (baffles as discs, the lamp holder as discs and rods) inside it, shadow
    cones of the centre's direct light, the auxiliary lamp (position, baffle) and the wall's
    mean reflectance."""
    p = _P("sphere_geometry", payload)
    rs = p.number("radius_m")
    inside = (rs or 0.0) * (1 + 1e-6)
    names: set[str] = set()

    def items(key: str, shape: str) -> Iterator[tuple[str, dict[str, Any]]]:
        """(its path, the object) for each named object of the list ``payload.<key>``."""
        listed = p.payload.get(key, [])
        if not isinstance(listed, list):
            p.fail(f"payload.{key}", f"must be a list of {shape}")
            return
        for n, item in enumerate(listed):
            base = f"payload.{key}[{n}]"
            if not isinstance(item, dict):
                p.fail(base, "must be an object")
                continue
            named(base, item)
            yield base, item

    def named(base: str, item: Any) -> str | None:
        name = item.get("name")
        if not isinstance(name, str) or not name:
            p.fail(f"{base}.name", "give each item a name (as on the drawing)")
            return None
        if name in names:
            p.fail(f"{base}.name", f"{name!r} is used twice; names must be unique")
        names.add(name)
        return name

    discs: set[str] = set()
    for base, o in items("occluders", "{kind: disc | rod, …}"):
        if o.get("kind") == "disc" and isinstance(o.get("name"), str):
            discs.add(o["name"])
        r = o.get("radius_m")
        if isinstance(r, bool) or not isinstance(r, int | float) or not r > 0:
            p.fail(f"{base}.radius_m", "must be a number > 0 (metres)")
        elif rs is not None and r >= rs:
            p.fail(f"{base}.radius_m", f"{r} m is not smaller than the sphere's {rs} m")
        kind = o.get("kind")
        if kind == "disc":
            c = _vector(p, f"{base}.centre_m", o.get("centre_m"))
            nrm = _vector(p, f"{base}.normal", o.get("normal"))
            if nrm is not None and not np.linalg.norm(nrm) > 0:
                p.fail(f"{base}.normal", "must not be the zero vector")
            if c is not None and rs is not None and np.linalg.norm(c) >= inside:
                p.fail(f"{base}.centre_m", f"lies {np.linalg.norm(c):.4g} m from the centre, "
                       f"outside the {rs} m sphere")
        elif kind == "rod":
            ends = [_vector(p, f"{base}.{k}", o.get(k)) for k in ("start_m", "end_m")]
            for k, e in zip(("start_m", "end_m"), ends, strict=True):
                if e is not None and rs is not None and np.linalg.norm(e) > inside:
                    p.fail(f"{base}.{k}", f"lies {np.linalg.norm(e):.4g} m from the centre, "
                           f"outside the {rs} m sphere")
            if ends[0] is not None and ends[1] is not None and np.allclose(ends[0], ends[1]):
                p.fail(f"{base}.end_m", "equals start_m; a rod needs a length")
        else:
            p.fail(f"{base}.kind", f"{kind!r} must be 'disc' or 'rod'")
    port_area = 0.0
    for base, port in items("ports", "{name, theta_deg, phi_deg, radius_m or radius_deg}"):
        th, ph, r = port.get("theta_deg"), port.get("phi_deg"), port.get("radius_m")
        if isinstance(th, bool) or not isinstance(th, int | float) or not 0 <= th <= 180:
            p.fail(f"{base}.theta_deg", "must be in 0–180° (0 at the top)")
        if isinstance(ph, bool) or not isinstance(ph, int | float) or not -360 <= ph <= 360:
            p.fail(f"{base}.phi_deg", "must be in −360–360°")
        if r is None and "radius_deg" in port:  # the opening as an angle seen from the centre
            rd = port["radius_deg"]
            if isinstance(rd, bool) or not isinstance(rd, int | float) or not 0 < rd < 30:
                p.fail(f"{base}.radius_deg", "must be in (0, 30)° (the opening seen from the "
                       "centre)")
            elif rs is not None:
                port_area += 2 * math.pi * rs * rs * (1 - math.cos(math.radians(rd)))
            continue
        if isinstance(r, bool) or not isinstance(r, int | float) or not r > 0:
            p.fail(f"{base}.radius_m", "must be a number > 0 (the port opening's radius, m; "
                   "or give radius_deg)")
        elif rs is not None:
            if r >= 0.5 * rs:
                p.fail(f"{base}.radius_m", f"{r} m is not a port of a {rs} m sphere; give "
                       "the radius in metres")
            else:
                port_area += math.pi * r * r
    if rs is not None and port_area > 0.1 * 4 * math.pi * rs * rs:
        p.fail("payload.ports", f"the ports take {100 * port_area / (4 * math.pi * rs * rs):.1f} "
               "% of the wall (more than 10 %); check the radii's units")
    for base, c in items("shadows", "{name, theta_deg, phi_deg, radius_deg}"):
        th, rad = c.get("theta_deg"), c.get("radius_deg")
        if isinstance(th, bool) or not isinstance(th, int | float) or not 0 <= th <= 180:
            p.fail(f"{base}.theta_deg", "must be in 0–180°")
        if isinstance(c.get("phi_deg"), bool) or not isinstance(c.get("phi_deg"), int | float):
            p.fail(f"{base}.phi_deg", "must be a number (degrees)")
        if isinstance(rad, bool) or not isinstance(rad, int | float) or not 0 < rad < 90:
            p.fail(f"{base}.radius_deg", "must be in (0, 90)°")
    aux = p.payload.get("auxiliary_lamp")
    if aux is not None:
        # the fisheye pipeline takes this lamp's direct light out of its reference image
        if not isinstance(aux, dict):
            p.fail("payload.auxiliary_lamp", "must be an object {name, position_m, baffle}")
        else:
            if not isinstance(aux.get("name"), str) or not aux["name"]:
                p.fail("payload.auxiliary_lamp.name", "give the lamp's name")
            pos = _vector(p, "payload.auxiliary_lamp.position_m", aux.get("position_m"))
            if pos is not None and rs is not None and not np.linalg.norm(pos) < rs:
                p.fail("payload.auxiliary_lamp.position_m",
                       f"lies {np.linalg.norm(pos):.4g} m from the centre, not inside the "
                       f"{rs} m sphere (the lamp's filament, inside its port)")
            baffle = aux.get("baffle")
            if not isinstance(baffle, str) or baffle not in discs:
                p.fail("payload.auxiliary_lamp.baffle", f"{baffle!r} must name a disc of "
                       "payload.occluders (the baffle between the lamp and the centre)")
    rho = p.payload.get("wall_reflectance")
    if rho is not None and (isinstance(rho, bool) or not isinstance(rho, int | float)
                            or not 0.5 < rho < 1):
        p.fail("payload.wall_reflectance", "must be the coating's mean reflectance, in "
               "(0.5, 1) (a fraction, not %)")
    p.done()
    # every list checked above (done() raised otherwise): the summary counts them
    return {"radius_m": rs} | {key: len(p.payload.get(key, []))
                               for key in ("occluders", "ports", "shadows")}


def _near_one(p: _P, key: str, what: str) -> float | None:
    v = p.number(key)
    if v is not None and not 0.9 < v < 1.1:
        p.fail(f"payload.{key}", f"{v} is not near 1; {what} is a small correction factor "
               "(a ratio, not a percentage)")
    return v


def _std_u(p: _P, key: str, of: float | None, limit_rel: float, unit: str) -> float | None:
    u = p.number(key, positive=False, required=False)
    if u is None:
        p.fail(f"payload.{key}", "missing; give the standard uncertainty (k = 1) in " + unit
               + " (0 if none is stated)")
    elif u < 0:
        p.fail(f"payload.{key}", "a standard uncertainty cannot be negative")
    elif of is not None and u > limit_rel * abs(of):
        p.fail(f"payload.{key}", f"{u} is more than {limit_rel:.0%} of the value {of}; give "
               f"it in {unit} (k = 1)")
    return u


def _external_aperture(payload: Any) -> dict[str, Any]:
    """The absolute method's external source set-up (3.10)–(3.11): the precision aperture's
    area A from its certificate, ka (non-uniform illuminance over it) and β (oblique first
    hit) from the lab's characterisation, each with its standard uncertainty."""
    p = _P("external_aperture", payload)
    area = p.number("area_m2")
    if area is not None and area >= 0.01:
        p.fail("payload.area_m2", f"{area} m² is no precision aperture (a few cm² at most); "
               "give the area in m² (1 cm² = 1e-4 m²)")
    u_area = _std_u(p, "u_area_m2", area, 0.05, "m²")
    ka = _near_one(p, "ka", "ka")
    u_ka = _std_u(p, "u_ka", ka, 0.05, "the factor's own units")
    beta = _near_one(p, "beta", "β")
    u_beta = _std_u(p, "u_beta", beta, 0.05, "the factor's own units")
    # optional: the set-up's geometry, from which K_ext's first-reflection area follows
    # (the port the beam enters by; the lamp's distance behind the aperture or the beam's
    # half-angle; the lamp's emitting radius)
    geometry: dict[str, float | None] = {}
    for key in ("port_theta_deg", "port_phi_deg"):
        geometry[key] = p.number(key, positive=False, required=False)
    th = geometry["port_theta_deg"]
    if th is not None and not 0.0 <= th <= 180.0:
        p.fail("payload.port_theta_deg", f"{th} is no zenith angle; give 0–180°")
    geometry["source_distance_m"] = p.number("source_distance_m", required=False)
    half = p.number("beam_half_angle_deg", positive=False, required=False)
    if half is not None and not 0.0 <= half < 45.0:
        p.fail("payload.beam_half_angle_deg", f"{half}° is no beam's divergence; give the "
               "half-angle in degrees, 0 ≤ α < 45")
    geometry["beam_half_angle_deg"] = half
    for key in ("u_source_distance_m", "u_beam_half_angle_deg", "source_radius_m"):
        v = p.number(key, positive=False, required=False)
        if v is not None and v < 0:
            p.fail(f"payload.{key}", "must be ≥ 0")
        geometry[key] = v
    p.done()
    return {"area_m2": area, "u_area_m2": u_area, "ka": ka, "u_ka": u_ka, "beta": beta,
            "u_beta": u_beta, "source": p.payload.get("source"),
            **{k: v for k, v in geometry.items() if v is not None}}


def _reference_photometer(payload: Any) -> dict[str, Any]:
    """The absolute method's reference (illuminance) photometer's certificate: its
    responsivity R in A/lx for the calibration source it names, R's standard uncertainty, the
    head's s_rel (for F_ref, (3.8)), and the station instrument that reads it."""
    problems: list[tuple[str, str]] = []
    summary: dict[str, Any] = {}
    try:
        summary = _spectral("reference_photometer", "s_rel", peak_normalised=True)(payload)
    except CalibrationInvalid as exc:
        problems = list(exc.problems)
    p = _P("reference_photometer", payload)
    p.problems = problems
    r = p.number("responsivity_a_per_lx")
    if r is not None and r > 1e-3:
        p.fail("payload.responsivity_a_per_lx", f"{r} A/lx is no photodiode's; give it in A/lx "
               "(nA/lx × 1e-9)")
    _std_u(p, "u_responsivity_rel", 1.0, 0.1, "relative units (a fraction, not %)")
    source = p.payload.get("calibration_source", "CIE illuminant A")
    if source not in CALIBRATION_ILLUMINANTS:
        p.fail("payload.calibration_source", f"{source!r}: the head's calibration source must "
               f"be one of {', '.join(CALIBRATION_ILLUMINANTS)} (F_ref (3.8) needs its "
               "spectrum)")
    inst = p.payload.get("instrument", "reference_photometer")
    if not isinstance(inst, str) or not inst:
        p.fail("payload.instrument", "name the station's photometer instrument that reads "
               "this head (e.g. \"reference_photometer\")")
    p.done()
    return {**summary, "responsivity_a_per_lx": r, "instrument": inst,
            "calibration_source": source}


# the calibration sources a reference photometer's certificate may name (their spectra are
# known: F_ref (3.8) needs them)
CALIBRATION_ILLUMINANTS = ("CIE illuminant A",)


VALIDATORS: dict[str, Callable[[Any], dict[str, Any]]] = {
    "srdf": _angular("srdf", "srdf", strictly_positive=True),
    "intensity_distribution": _angular("intensity_distribution", "relative_intensity",
                                       strictly_positive=False),
    "photometer_s_rel": _spectral("photometer_s_rel", "s_rel", peak_normalised=True),
    "sphere_t_rel": _spectral("sphere_t_rel", "t_rel"),
    "camera_intrinsics": _camera,
    "flat_field": _flat_field,
    "lamp_certificate": _lamp_certificate,
    "spectrometer_certificate": _spectrometer_certificate,
    "sphere_geometry": _sphere_geometry,
    "external_aperture": _external_aperture,
    "reference_photometer": _reference_photometer,
}


def validate_payload(kind: str, payload: Any) -> dict[str, Any]:
    return VALIDATORS[kind](payload)
