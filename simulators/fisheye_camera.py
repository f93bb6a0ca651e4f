"""A fisheye camera in a sphere port, rendered from the virtual lab by the twin's own optics.

The twin owns its camera: a lens forward model, the camera's pose in its port and the ray tests
against the objects inside the sphere are written here from their definitions, independently of
the analysis (``spherelab.photometry.camera`` / ``fisheye`` are never imported; the layering test
enforces it), so an error in the analysis' back-projection shows up against the truth instead of
being mirrored in it.

Frames. The lab frame of the sphere model: origin at the centre, x towards φ = 0 (the auxiliary
port), y towards φ = 90°, z up (θ = 0); a direction (θ, φ) is (sinθ cosφ, sinθ sinφ, cosθ). The
camera frame: X right and Y up in the image, Z the optical axis; pixels have their origin at the
top-left pixel centre, x to the right, y down.

Lens (:class:`Lens`). Kannala–Brandt on a fisheye base: a ray at θ from the optical axis is bent
to θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) and lands at r = f·b(θd) from the principal point, b
the base mapping (``equisolid`` 2 sin(x/2), ``equidistant`` x); f differs in x and y (fx, fy px)
and the ray's direction about the axis is kept. Pixels: x = cx + fx·r̂·X/ρ, y = cy − fy·r̂·Y/ρ.
The inverse (pixel → ray) inverts b in closed form and the polynomial by Newton's method.

Pose (:class:`Mount`). The camera sits on the wall in the detector port (θ = 90°, φ = 180°) and
looks through the centre. Unpitched, its X axis is lab +y, Y lab +z, Z lab +x. A pitch α turns
it about its X axis so the axis tilts up by α (the camera moves down the wall by α); a roll γ
then turns X and Y about the optical axis: X = cosγ·X′ − sinγ·Y′, Y = sinγ·X′ + cosγ·Y′.
A pixel's ray leaves the camera at p = −Rs·Z and meets the wall at p + s·d, s = 2Rs (d·Z).

What the camera sees (scene ``sphere``), by the camera's ``render`` param (:data:`RENDERS`):

* ``lab``: each pixel's ray either reaches the wall or hits an occluder first (the
  detector-port baffle between the camera and the centre, the lamp-holder plate, its rod:
  :class:`Disc`, :class:`Rod`, exact ray–disc and ray–solid-cylinder tests). The wall luminance
  comes from the lab in one place (:class:`_WallView`): ``L = ρ(P)/π · (I_direct(θ,φ)/Rs² +
  E_ind)`` — the terms of ``VirtualLab.wall_radiance``, per lamp so the DUT's direct light can
  be taken away where an occluder shadows it; the lab's own shadow cones apply too, so
  unshadowed pixels equal ``wall_radiance`` (tested). Occluders are BaSO4-coated and lit by
  inter-reflected light only: 0.9·ρ/π·E_ind [reconstructed].
* ``radiosity`` (default): the image is the radiosity twin's solution seen through the lens
  (:class:`_TwinScene`): the first surface along each ray is a wall cell or a baffle cell of
  the twin (``SphereTwin.first_hit`` from the camera) or the holder plate / rod
  (:func:`holder_objects`, not meshed by the twin); a wall pixel shows ρ(P)/π·(E_dir(P) +
  H_j − E_j) — the lamp's direct light at the pixel from where the lab puts it, the
  inter-reflected irradiance of its cell from the twin's transfer at x = s·ρ_band — a baffle
  pixel its cell's exitance ρ·H/π. ρ_band: the coating's V(λ)-weighted mean (the camera is
  photopic). docs/instruments.md says what this shows about the pipeline's reference image.

The per-geometry tables are built at the first frame, so a lab process starts without the
delay.

Sensor: electrons = L·k·t·V·PRNU + dark(T)·t, shot noise (Gaussian with variance = mean), read
noise, full-well saturation, ADC to Mono8/12/16 with a black level. Vignetting
V = 1 − 0.35·(θ/90°)² (θ the ray's angle from the axis) and PRNU (1 % r.m.s., fixed) are what
the flat field measures. Dark current doubles every 6.3 °C of sensor temperature = ambient + 6 °C.

The camera as built differs from its datasheet (:func:`datasheet_lens`: an equisolid lens of the
nominal focal length, principal point at the sensor centre, square in its port): the focal
length is 4 % short of nominal, the lens has Kannala–Brandt terms, the principal point is a few
pixels off and the camera is pitched 4° and rolled −5° in its port (:func:`as_built_lens`;
scenario params override each) — enough that the datasheet's lens puts the spot DUT's ks
0.09 % off. Only a calibration, or the records ``spherelab sim
--calibrations all`` derives from this truth (:func:`intrinsics_record`), gets ks right.

Nothing of this reaches the instrument interface: ``info`` reports what a GenICam/V4L2 camera
reports (model, serial, sensor size, pixel formats, features). The truth is read through the
control endpoint (:func:`camera_truth` in ``GET /truth``) — by tests, to judge.

Other scenes: ``dark`` (lens cap on), ``flat_scan`` (the camera looks into the opening of a
uniform integrating sphere at the camera-frame direction (ScanXDeg, ScanYDeg); Publication IV)
and ``checkerboard`` (a planar board at an OpenCV-frame pose, for geometric calibration).

Wire (served on TCP 127.0.0.1; the driver is ``drivers.sim_camera.SimCamera``): one JSON object
per line. ``{"op": "info"}``, ``{"op": "get", "name": N}``, ``{"op": "set", "name": N, "value":
V}``, ``{"op": "grab"}``. Replies are one JSON line ``{"ok": true, ...}`` or
``{"ok": false, "error": "...", "code": "..."}``; a grab's reply line carries ``nbytes``,
``width``, ``height``, ``dtype``, ``meta`` and is followed by the frame's raw little-endian bytes.
"""

from __future__ import annotations

import json
import math
import socket
import socketserver
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from .lab_api import Endpoint

MODEL = "fisheye-sim"
VENDOR = "spherelab virtual lab"
PIXEL_FORMATS = {"Mono8": 8, "Mono12": 12, "Mono16": 16}
SCENES = ("sphere", "dark", "flat_scan", "checkerboard")
RENDERS = ("lab", "radiosity")
BASES = ("equisolid", "equidistant")
_HALF_PI = 0.5 * math.pi


# ---------------------------------------------------------------------------------------------
# the lens


def _base(base: str, x: np.ndarray) -> np.ndarray:
    return 2.0 * np.sin(0.5 * x) if base == "equisolid" else x


def _base_inverse(base: str, r: np.ndarray) -> np.ndarray:
    if base == "equisolid":
        with np.errstate(invalid="ignore"):
            return 2.0 * np.arcsin(np.where(r <= 2.0, 0.5 * r, np.nan))
    return r


@dataclass(frozen=True)
class Lens:
    """The lens and sensor geometry: base mapping, focal lengths and principal point (px),
    Kannala–Brandt k1…k4, and the half field of view the lens passes."""

    base: str
    focal_x_px: float
    focal_y_px: float
    cx_px: float
    cy_px: float
    kb: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    max_theta_deg: float = 90.0

    def __post_init__(self) -> None:
        if self.base not in BASES:
            raise ValueError(f"lens base {self.base!r} is not one of {BASES}")
        if not (self.focal_x_px > 0 and self.focal_y_px > 0):
            raise ValueError("lens focal lengths must be > 0 px")
        if len(self.kb) != 4:
            raise ValueError("lens kb needs 4 coefficients k1…k4")
        object.__setattr__(self, "kb", tuple(float(k) for k in self.kb))

    def bend(self, theta: np.ndarray) -> np.ndarray:
        """θd of θ (rad)."""
        k1, k2, k3, k4 = self.kb
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def radius(self, theta: np.ndarray) -> np.ndarray:
        """r/f of a ray at θ (rad) from the axis."""
        return _base(self.base, self.bend(theta))

    def unbend(self, theta_d: np.ndarray) -> np.ndarray:
        """θ of θd by Newton's method (the polynomial is monotonic over the field)."""
        k1, k2, k3, k4 = self.kb
        theta_d = np.asarray(theta_d, dtype=float)
        d2 = theta_d * theta_d
        theta = theta_d / (1.0 + d2 * (k1 + d2 * (k2 + d2 * (k3 + d2 * k4))))  # first guess
        for _ in range(30):
            t2 = theta * theta
            f = self.bend(theta) - theta_d
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            step = f / df
            theta = theta - step
            if np.nanmax(np.abs(step), initial=0.0) < 1e-14:
                break
        return theta

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays (..., 3) in the camera frame of pixels (..., 2), and θ (deg) of each;
        NaN where the lens passes no light."""
        a = (pixels[..., 0] - self.cx_px) / self.focal_x_px
        b = -(pixels[..., 1] - self.cy_px) / self.focal_y_px
        r = np.hypot(a, b)
        theta_max = math.radians(self.max_theta_deg)
        theta_d = _base_inverse(self.base, r)
        # only the pixels the field can reach are inverted (the corners of the sensor are dark)
        reach = np.isfinite(theta_d) & (theta_d <= float(self.bend(np.array(theta_max))) + 1e-9)
        theta = np.full(r.shape, np.nan)
        theta[reach] = self.unbend(theta_d[reach])
        ok = np.isfinite(theta) & (theta >= 0) & (theta <= theta_max)
        theta = np.where(ok, theta, np.nan)
        s = np.sin(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            ca = np.where(r > 0, a / r, 0.0)
            cb = np.where(r > 0, b / r, 0.0)
        rays = np.stack([s * ca, s * cb, np.cos(theta)], axis=-1)
        return rays, np.degrees(theta)

    def pixels(self, rays: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of camera-frame directions (..., 3); NaN outside the field."""
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        rho = np.hypot(x, y)
        theta = np.arctan2(rho, z)
        r = self.radius(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(rho > 0, x / rho, 0.0)
            uy = np.where(rho > 0, y / rho, 0.0)
        ok = theta <= math.radians(self.max_theta_deg)
        px = np.where(ok, self.cx_px + self.focal_x_px * r * ux, np.nan)
        py = np.where(ok, self.cy_px - self.focal_y_px * r * uy, np.nan)
        return np.stack([px, py], axis=-1)


@dataclass(frozen=True)
class Mount:
    """The camera in the detector port: sphere radius, pitch and roll (deg)."""

    radius_m: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    @property
    def axes(self) -> np.ndarray:
        """Rows: the camera's X, Y, Z axes in the lab frame."""
        a, g = math.radians(self.pitch_deg), math.radians(self.roll_deg)
        x0 = np.array([0.0, 1.0, 0.0])
        y0 = np.array([0.0, 0.0, 1.0])
        z0 = np.array([1.0, 0.0, 0.0])
        y1 = math.cos(a) * y0 - math.sin(a) * z0  # pitch about X: the axis tilts up by α
        z1 = math.sin(a) * y0 + math.cos(a) * z0
        x = math.cos(g) * x0 - math.sin(g) * y1  # roll about the optical axis
        y = math.sin(g) * x0 + math.cos(g) * y1
        return np.stack([x, y, z1])

    @property
    def position_m(self) -> np.ndarray:
        return -self.radius_m * self.axes[2]

    def to_lab(self, rays_cam: np.ndarray) -> np.ndarray:
        return rays_cam @ self.axes

    def to_camera(self, points_lab: np.ndarray) -> np.ndarray:
        return (points_lab - self.position_m) @ self.axes.T

    def wall_hit(self, rays_lab: np.ndarray) -> np.ndarray:
        """Where rays from the camera meet the wall (lab frame, m)."""
        s = 2.0 * self.radius_m * (rays_lab @ self.axes[2])
        return self.position_m + s[..., None] * rays_lab

    @staticmethod
    def wall_hit_from(origin: np.ndarray, rays_lab: np.ndarray, radius_m: float) -> np.ndarray:
        """Where rays from ``origin`` (on or inside the wall) meet the wall."""
        od = rays_lab @ origin
        t = -od + np.sqrt(np.maximum(od * od - origin @ origin + radius_m ** 2, 0.0))
        return origin + t[..., None] * rays_lab


def nominal_focal_px(width: int, height: int) -> float:
    """The datasheet's focal length in pixels: the equisolid image circle (θ = 90°) fills 98 %
    of the shorter side."""
    return 0.49 * min(width, height) / math.sqrt(2.0)


def datasheet_lens(width: int, height: int) -> tuple[Lens, Mount | None]:
    """What the camera's and lens's datasheets say: an equisolid lens of the nominal focal
    length, square pixels, principal point at the sensor centre (the pose is unknown)."""
    f = nominal_focal_px(width, height)
    return Lens("equisolid", f, f, (width - 1) / 2, (height - 1) / 2), None


AS_BUILT = {"focal_scale": 0.96, "aspect": 1.001, "principal_offset_px": (6.0, -4.0),
            "kb": (0.02, -0.006, 0.001, 0.0), "pitch_deg": 4.0, "roll_deg": -5.0,
            "base": "equisolid"}


def as_built_lens(width: int, height: int, radius_m: float,
                  params: dict[str, Any] | None = None) -> tuple[Lens, Mount]:
    """The camera as it is: the datasheet lens with the deviations of :data:`AS_BUILT` (scaled
    to the sensor), each overridable by the scenario's camera params (``lens_focal_scale``,
    ``lens_aspect``, ``lens_principal_offset_px``, ``lens_kb``, ``lens_base``, ``pitch_deg``,
    ``roll_deg``)."""
    p = {**AS_BUILT, **{k.removeprefix("lens_"): v for k, v in (params or {}).items()
                        if k.startswith("lens_") or k in ("pitch_deg", "roll_deg")}}
    f = nominal_focal_px(width, height) * float(p["focal_scale"])
    dx, dy = (float(v) * min(width, height) / 1024.0 for v in p["principal_offset_px"])
    lens = Lens(str(p["base"]), f, f * float(p["aspect"]), (width - 1) / 2 + dx,
                (height - 1) / 2 + dy, tuple(float(k) for k in p["kb"]))
    return lens, Mount(radius_m, float(p["pitch_deg"]), float(p["roll_deg"]))


# ---------------------------------------------------------------------------------------------
# occluders (lab frame) and the ray tests


@dataclass(frozen=True)
class Disc:
    name: str
    centre_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius_m: float


@dataclass(frozen=True)
class Rod:
    """A solid cylinder of ``radius_m`` along start → end."""

    name: str
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float


def occluders(radius_m: float) -> tuple[Disc | Rod, ...]:
    """The shadow-casting objects of the sphere as built, scaled with its radius
    [reconstructed]: the detector-port baffle (a disc 0.55·Rs from the centre towards the
    detector port, radius 0.06·Rs), the lamp-holder plate (0.22·Rs above the centre, radius
    0.055·Rs: a 14° shadow cap at the top) and its rod up to the wall."""
    r = radius_m
    return (
        Disc("detector baffle", (-0.55 * r, 0.0, 0.0), (1.0, 0.0, 0.0), 0.06 * r),
        Disc("lamp holder plate", (0.0, 0.0, 0.22 * r), (0.0, 0.0, 1.0), 0.055 * r),
        Rod("lamp holder rod", (0.0, 0.0, 0.22 * r), (0.0, 0.0, r), 0.015 * r),
    )


def holder_objects(radius_m: float) -> tuple[Disc | Rod, ...]:
    """The objects of :func:`occluders` that the radiosity twin does not mesh: the lamp-holder
    plate and its rod (the twin's baffles stand for the rest in the ``radiosity`` render)."""
    return tuple(o for o in occluders(radius_m) if o.name != "detector baffle")


def scene_objects(lab: Any) -> tuple[Disc | Rod, ...]:
    """Every shadow-casting object of the ``radiosity`` render: the twin's baffles (as discs,
    where the photometer's twin has them) and :func:`holder_objects`."""
    baffles = tuple(Disc(d.baffle.name, tuple(float(v) for v in d.centre),
                         tuple(float(v) for v in d.normal), float(d.baffle.radius_m))
                    for d in lab.sphere.twin.discs)
    return baffles + holder_objects(float(lab.sphere.radius_m))


def _hits_disc(o: np.ndarray, d: np.ndarray, disc: Disc) -> np.ndarray:
    n = np.asarray(disc.normal, float)
    n = n / np.linalg.norm(n)
    c = np.asarray(disc.centre_m, float)
    dn = d @ n
    facing = np.abs(dn) > 1e-15
    t = float((c - o) @ n) / np.where(facing, dn, 1.0)
    crosses = facing & (t > 1e-9) & (t < 1 - 1e-9)
    p = (o - c) + np.where(crosses, t, 0.0)[..., None] * d
    inside = np.einsum("...i,...i->...", p, p) <= disc.radius_m ** 2
    return crosses & inside


def _hits_rod(o: np.ndarray, d: np.ndarray, rod: Rod) -> np.ndarray:
    """The segment o + t·d, 0 < t < 1, passes through the solid cylinder."""
    a0 = np.asarray(rod.start_m, float)
    axis = np.asarray(rod.end_m, float) - a0
    length = float(np.linalg.norm(axis))
    u = axis / length
    w = o - a0
    du = d @ u
    wu = float(w @ u)
    d_perp = d - du[..., None] * u
    w_perp = w - wu * u
    qa = np.einsum("...i,...i->...", d_perp, d_perp)
    qb = 2.0 * (d_perp @ w_perp)
    qc = float(w_perp @ w_perp) - rod.radius_m ** 2
    disc = qb * qb - 4 * qa * qc
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        t1 = np.where(qa > 0, (-qb - root) / (2 * qa), -np.inf if qc <= 0 else np.inf)
        t2 = np.where(qa > 0, (-qb + root) / (2 * qa), np.inf if qc <= 0 else -np.inf)
    lo = np.maximum(t1, 1e-9)
    hi = np.minimum(t2, 1 - 1e-9)
    # the axial coordinate along the overlap is linear in t: the overlap must reach [0, L]
    s_lo = wu + lo * du
    s_hi = wu + hi * du
    s_min = np.minimum(s_lo, s_hi)
    s_max = np.maximum(s_lo, s_hi)
    return (disc >= 0) & (lo < hi) & (s_max >= 0) & (s_min <= length)


def blocked(origin: np.ndarray, segments: np.ndarray, objects: Sequence[Disc | Rod]
            ) -> np.ndarray:
    """Whether origin → origin + segment (to the wall point) hits any object."""
    o = np.asarray(origin, float).reshape(3)
    out = np.zeros(segments.shape[:-1], bool)
    for obj in objects:
        out |= _hits_disc(o, segments, obj) if isinstance(obj, Disc) else _hits_rod(
            o, segments, obj)
    return out


def _directions(points_lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) in degrees of lab-frame points seen from the centre."""
    x, y, z = points_lab[..., 0], points_lab[..., 1], points_lab[..., 2]
    theta = np.degrees(np.arctan2(np.hypot(x, y), z))
    phi = np.degrees(np.arctan2(y, x)) % 360.0
    return theta, phi


def _unit(theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    th, ph = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)


# ---------------------------------------------------------------------------------------------
# the wall as the lab lights it: the one place the camera reads the lab's radiance terms


class _WallView:
    """The lab's wall luminance terms at fixed wall directions, per lumen of each lamp, so a
    frame is a weighted sum (VirtualLab.wall_radiance's L = ρ/π·(I/Rs² + E_ind))."""

    def __init__(self, lab: Any, theta: np.ndarray, phi: np.ndarray, seen: np.ndarray) -> None:
        self.lab = lab
        self.theta = theta
        self.phi = phi
        sphere = lab.sphere
        mask = getattr(sphere, "direct_light_mask", None)
        self.lab_lit = (mask(theta, phi) > 0) if mask else np.ones(theta.shape, bool)
        rho = np.minimum(sphere.reflectance_map(theta, phi), 0.999)
        self.rho_pi = np.where(seen, rho / math.pi, 0.0)
        self._direct: dict[str, np.ndarray] = {}

    def direct_per_lm(self, lamp_name: str, lit: np.ndarray) -> np.ndarray:
        """ρ/π · I(θ,φ)/Rs² per lumen where the lamp's direct light reaches (``lit``)."""
        if lamp_name not in self._direct:
            g = self.lab.sphere.grid
            interp = RegularGridInterpolator((g.theta_deg, g.phi_deg),
                                             self.lab.lamps[lamp_name].intensity_per_lm)
            pts = np.stack([self.theta.ravel(), self.phi.ravel()], axis=-1)
            i = interp(pts).reshape(self.theta.shape)
            self._direct[lamp_name] = np.where(
                lit & self.lab_lit, self.rho_pi * i / self.lab.sphere.radius_m ** 2, 0.0)
        return self._direct[lamp_name]

    def state(self) -> tuple[list[tuple[str, float, bool]], float]:
        """The lit lamps now (name, flux, mountable) and the inter-reflected illuminance."""
        lab = self.lab
        t = lab.clock.now()
        lamps = []
        total = 0.0
        for name, lamp in lab.lamps.items():
            flux = lamp.flux_lm(t)
            if flux > 0:
                total += flux
                lamps.append((name, flux, bool(lamp.mountable)))
        rs2 = lab.sphere.radius_m ** 2
        m = lab.object_factor(lab.mounted())
        e_ind = total * m * lab.sphere.multiplier_ref / (4 * math.pi * rs2)
        return lamps, e_ind


# ---------------------------------------------------------------------------------------------
# the scene as the twin lights it: the radiosity solution seen along each pixel's ray


def _lamp_source(lab: Any, lamp: Any) -> tuple[Any, np.ndarray | None]:
    """The lamp as the twin's source, as the lab places it (``VirtualLab._lamp_response``):
    (source term or point source, the point source's position; None for the external beam)."""
    from .lamps import AuxiliaryLamp, BeamLamp, ExternalReferenceSource
    from .radiosity import IntensityTable, PointSource

    sphere = lab.sphere
    twin = sphere.twin
    if isinstance(lamp, ExternalReferenceSource):
        origin = sphere.wall_point(lamp.port_theta_deg, lamp.port_phi_deg)
        target = sphere.wall_point(lamp.first_hit_theta_deg, lamp.first_hit_phi_deg)
        return twin.beam(origin, target - origin, 1.0), None
    g = sphere.grid
    position = np.zeros(3)
    table = lamp.intensity_per_lm
    if isinstance(lamp, BeamLamp):  # the lab's stand-in: the same flux, isotropic at the centre
        table = np.full((g.theta_deg.size, g.phi_deg.size), 1.0 / (4 * math.pi))
    elif isinstance(lamp, AuxiliaryLamp):
        position = np.asarray(sphere.wall_point(lamp.port_theta_deg, lamp.port_phi_deg,
                                                lamp.inset_m), float)
    return PointSource(IntensityTable(g.theta_deg, g.phi_deg, table),
                       tuple(float(v) for v in position)), position


class _TwinScene:
    """What each pixel sees, from the lab's radiosity twin (``radiosity.SphereTwin``).

    Per pixel, once per geometry: the first surface along its ray (a wall cell, a cell of one
    of the twin's baffles — ``SphereTwin.first_hit`` from the camera's position — or one of the
    camera-only objects, the holder plate and rod, which the twin does not mesh), the wall
    point and its point-sampled reflectance ρ(P) in the camera's band. Per lamp, once: its
    direct illuminance at every wall pixel, E_dir(P) = I(direction)·cos(incidence)/d² from
    where the lab puts it, zero where a twin baffle or a camera-only object lies between.
    Per lamp and mounted object, once (one LU of the twin's transfer at x = s·ρ_band, s = 1 −
    the object's absorption, as the photometer's signal): the irradiance H = E + G·B of every
    cell. A wall pixel's luminance per lumen is then ρ(P)/π·(E_dir(P) + H_j − E_j) — the
    direct light at the pixel plus the inter-reflected light of its cell, whose cell average is
    the twin's exitance B_j/π — a baffle pixel's is ρ_j·H_j/π of its cell, and a camera-only
    object's 0.9·ρ_band/π times the wall's mean inter-reflected irradiance [reconstructed: a
    coated object lit by the diffuse field]. A frame is a flux-weighted sum of these.

    The band: the camera's response is photopic (its responsivity is per cd/m²), so the
    coating's ρc(λ) enters as its V(λ)-weighted mean ρ_band (λ-independent features multiply
    it, as in the twin)."""

    CACHE = 24  # (lamp, object) luminance maps kept

    def __init__(self, lab: Any, position: np.ndarray, rays_lab: np.ndarray, ok: np.ndarray,
                 objects: Sequence[Disc | Rod]) -> None:
        from spherelab.photometry import cie  # data only: the V(λ) table

        self.lab = lab
        sphere = lab.sphere
        twin = sphere.twin
        self.twin = twin
        self.ok = ok
        wl = np.asarray(lab.wavelength_nm, float)
        v = cie.v_lambda(wl)
        self.rho_band = float(np.sum(v * sphere.reflectance) / np.sum(v))
        n_wall = twin.mesh.n_cells
        rays = rays_lab[ok]
        hit = twin.first_hit(position, rays)
        wall = Mount.wall_hit_from(position, rays, sphere.radius_m)
        on_baffle = hit >= n_wall
        blocked_cam = blocked(position, wall - position, objects)
        self.pix_object = blocked_cam & ~on_baffle  # a twin baffle in front wins (closer: ok)
        self.pix_baffle = on_baffle & ~self.pix_object
        self.pix_wall = ~on_baffle & ~self.pix_object
        self.cell = hit
        self.wall_points = wall
        self.objects = tuple(objects)
        u = wall / np.linalg.norm(wall, axis=-1, keepdims=True)
        rho = twin.reflectance_toward(u, self.rho_band)
        self.rho_px = np.where(self.pix_wall, rho, 0.0)
        self.rho_cells = twin.reflectance(self.rho_band)  # the real exitance: ρ·H
        theta, phi = _directions(wall)
        self.theta = theta
        self.phi = phi
        self._sources: dict[str, tuple[Any, np.ndarray | None, Any]] = {}
        self._direct: dict[str, np.ndarray] = {}
        self._arriving: dict[tuple[str, float], np.ndarray] = {}
        self._maps: dict[tuple[str, float], np.ndarray] = {}

    # per lamp, once
    def _source(self, name: str) -> tuple[Any, np.ndarray | None, Any]:
        if name not in self._sources:
            source, position = _lamp_source(self.lab, self.lab.lamps[name])
            term = source if position is None else self.twin.source_term(source)
            self._sources[name] = (source, position, term)
        return self._sources[name]

    def direct(self, name: str) -> np.ndarray:
        """E_dir per lumen at each wall pixel (the beam's: its cell's, piecewise)."""
        if name not in self._direct:
            source, position, term = self._source(name)
            if position is None:
                e = term.irradiance[self.cell] / term.flux
            else:
                d = self.wall_points - position
                dist2 = np.einsum("...i,...i->...", d, d)
                dist = np.sqrt(dist2)
                normal_in = -self.wall_points / self.lab.sphere.radius_m
                cos_inc = np.maximum(-np.einsum("...i,...i->...", normal_in, d) / dist, 0.0)
                th, ph = _directions(d)
                intensity = source.intensity(th, ph)
                lit = (self.twin.wall_visible_from(position, self.wall_points)
                       & ~blocked(position, d, self.objects))
                e = np.where(lit, intensity * cos_inc / dist2, 0.0) / term.flux
            self._direct[name] = np.where(self.pix_wall, e, 0.0)
        return self._direct[name]

    def arriving(self, name: str, x: float) -> np.ndarray:
        """H per lumen of every twin cell with the transfer at x (solved for every lamp of the
        lab at once: one LU per x)."""
        key = (name, x)
        if key not in self._arriving:
            names = list(self.lab.lamps)
            terms = [self._source(n)[2] for n in names]
            h = self.twin.arriving_many(terms, x)
            for n, row, t in zip(names, h, terms, strict=True):
                self._arriving[(n, x)] = row / t.flux
        return self._arriving[key]

    def luminance_per_lm(self, name: str, x: float) -> np.ndarray:
        """cd/m² per lumen of lamp ``name`` at the in-circle pixels."""
        key = (name, x)
        if key not in self._maps:
            h = self.arriving(name, x)
            _, _, term = self._source(name)
            n_wall = self.twin.mesh.n_cells
            indirect = h - term.irradiance / term.flux  # G·B: the inter-reflected light
            out = np.zeros(self.cell.shape)
            w = self.pix_wall
            out[w] = self.rho_px[w] / math.pi * (self.direct(name)[w] + indirect[self.cell[w]])
            b = self.pix_baffle
            out[b] = self.rho_cells[self.cell[b]] * h[self.cell[b]] / math.pi
            a = self.twin.areas_m2[:n_wall]
            mean_ind = float(np.sum(indirect[:n_wall] * a) / np.sum(a))
            out[self.pix_object] = 0.9 * self.rho_band / math.pi * mean_ind
            if len(self._maps) >= self.CACHE:
                self._maps.pop(next(iter(self._maps)))
            self._maps[key] = out
        return self._maps[key]

    def state(self) -> tuple[list[tuple[str, float]], float]:
        """The lit lamps now (name, flux) and x = s·ρ_band with the mounted object."""
        lab = self.lab
        t = lab.clock.now()
        lamps = [(name, float(lamp.flux_lm(t))) for name, lamp in lab.lamps.items()
                 if lamp.flux_lm(t) > 0]
        mounted = lab.mounted()
        s = 1.0 if mounted is None else 1.0 - float(lab.lamp(mounted).absorption)
        return lamps, round(s * self.rho_band, 12)


# ---------------------------------------------------------------------------------------------
# the camera


@dataclass
class SensorModel:
    width: int = 1024
    height: int = 1024
    full_well_e: float = 20000.0
    read_noise_e: float = 8.0
    dark_current_e_per_s: float = 25.0  # at 25 °C
    responsivity_e_per_cd_m2_s: float = 800.0
    prnu_rel: float = 0.01
    vignetting: float = 0.35
    black_level_fraction: float = 0.01
    self_heating_c: float = 6.0


def _pixel_centres(width: int, height: int, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(width, dtype=float) + dx, np.arange(height, dtype=float) + dy)
    return np.stack([xs, ys], axis=-1)


class FisheyeCameraSim:
    """The device side of one simulated camera: features, scenes, rendering, noise.

    ``lens``/``mount`` the camera as built (default :func:`as_built_lens`); ``render`` how the
    ``sphere`` scene is formed (:data:`RENDERS`; the scenario's camera param ``render``,
    default ``radiosity``); ``objects`` the occluders (default :func:`occluders` of the lab's
    sphere for ``lab``, :func:`holder_objects` beside the twin's own baffles for
    ``radiosity``)."""

    def __init__(self, lab: Any, *, name: str = "fisheye", lens: Lens | None = None,
                 mount: Mount | None = None, sensor: SensorModel | None = None,
                 objects: Sequence[Disc | Rod] | None = None, seed: int = 0,
                 serial: str = "FSH-0001", params: dict[str, Any] | None = None,
                 render: str | None = None) -> None:
        self.lab = lab
        mode = render if render is not None else str((params or {}).get("render", "radiosity"))
        if mode not in RENDERS:
            raise ValueError(f"camera render {mode!r} is not one of {RENDERS}")
        self.render_mode = mode
        self.name = name
        self.serial = serial
        self.sensor = sensor or SensorModel()
        rs = float(lab.sphere.radius_m)
        s = self.sensor
        built_lens, built_mount = as_built_lens(s.width, s.height, rs, params)
        self.lens = lens or built_lens
        self.mount = mount or built_mount
        if mode == "radiosity":
            self.objects = tuple(objects) if objects is not None else holder_objects(rs)
            baffles = tuple(o for o in scene_objects(lab) if o.name not in
                            {h.name for h in holder_objects(rs)})
            self.scene_objects = baffles + self.objects  # what sphere_geometry describes
        else:
            self.objects = tuple(objects) if objects is not None else occluders(rs)
            self.scene_objects = self.objects
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.features: dict[str, Any] = {
            "PixelFormat": "Mono16", "ExposureTime": 20000.0, "Gain": 0.0,
            "OffsetX": 0, "OffsetY": 0, "Width": s.width, "Height": s.height,
            "Scene": "sphere", "ScanXDeg": 0.0, "ScanYDeg": 0.0, "OpeningRadiusDeg": 20.0,
            "OpeningLuminance": 1000.0, "BoardRvec": [0.0, 0.0, 0.0],
            "BoardTvec": [0.0, 0.0, 0.3], "BoardPattern": [9, 6], "BoardSquareM": 0.02,
            "BoardLuminance": 800.0,
        }
        self.frame_id = 0
        self._prepared = False
        self._response: np.ndarray | None = None

    # -- the sensor's own response (cheap: the lens only)
    def _rays(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_ray_cache"):
            s = self.sensor
            self._ray_cache = self.lens.rays(_pixel_centres(s.width, s.height))
        return self._ray_cache

    @property
    def response(self) -> np.ndarray:
        """Vignetting × PRNU per pixel (0 outside the image circle): the truth a flat field
        should recover."""
        if self._response is None:
            with self._lock:
                s = self.sensor
                _, theta_oa = self._rays()
                ok = np.isfinite(theta_oa)
                v = 1.0 - s.vignetting * (np.nan_to_num(theta_oa) / 90.0) ** 2
                prnu = 1.0 + s.prnu_rel * np.random.default_rng(12345).standard_normal(
                    (s.height, s.width))
                self._response = np.where(ok, v * prnu, 0.0)
        return self._response

    # -- per-geometry precomputation (once, at the first frame: a lab process starts fast)
    def _ensure(self) -> None:
        if not self._prepared:
            with self._lock:
                if not self._prepared:
                    self._prepare()
                    self._prepared = True

    def _prepare(self) -> None:
        if self.render_mode == "radiosity":
            self._prepare_radiosity()
        else:
            self._prepare_lab()

    # -- scenes: luminance (cd/m²) per pixel of the full sensor
    def sphere_luminance(self) -> np.ndarray:
        self._ensure()
        if self.render_mode == "radiosity":
            return self._sphere_luminance_radiosity()
        return self._sphere_luminance_lab()

    def _prepare_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Each pixel's ray in the camera frame (kept) and in the lab frame, and which pixels
        are inside the image circle (rays outside it point along the axis, masked later)."""
        rays_cam, theta_oa = self._rays()
        self._ray_cam = rays_cam  # camera frame, Y up
        self._theta_oa = theta_oa
        ok = np.isfinite(theta_oa)
        self._in_circle = ok
        return ok, self.mount.to_lab(np.where(ok[..., None], rays_cam, 0.0))

    def _prepare_lab(self) -> None:
        ok, rays_lab = self._prepare_rays()
        wall = self.mount.wall_hit(rays_lab)
        # pixels outside the circle get a harmless wall point, masked everywhere below
        wall = np.where(ok[..., None], wall, np.array([self.mount.radius_m, 0.0, 0.0]))
        theta, phi = _directions(wall)
        self._theta = np.where(ok, theta, 90.0)
        self._phi = np.where(ok, phi, 0.0)
        pos = self.mount.position_m
        self._occluded = ok & blocked(pos, wall - pos, self.objects)
        self._shadow = ok & blocked(np.zeros(3), wall, self.objects)
        self._wall = _WallView(self.lab, self._theta, self._phi, ok)
        self._lab_lit = self._wall.lab_lit
        self._lit = ok & ~self._shadow & ~self._occluded

    def _sphere_luminance_lab(self) -> np.ndarray:
        view = self._wall
        lamps, e_ind = view.state()
        direct = np.zeros(self._theta.shape)
        for name, flux, mountable in lamps:
            if mountable:
                direct += flux * view.direct_per_lm(name, self._lit)
        wall = direct + view.rho_pi * e_ind
        occluder = 0.9 * self.lab.sphere.reflectance_ref / math.pi * e_ind
        return np.where(self._occluded, occluder, np.where(self._in_circle, wall, 0.0))

    def _prepare_radiosity(self) -> None:
        ok, rays_lab = self._prepare_rays()
        self._scene = _TwinScene(self.lab, self.mount.position_m, rays_lab, ok, self.objects)
        sc = self._scene
        full = np.zeros(ok.shape)
        self._theta = full.copy()
        self._theta[ok] = sc.theta
        self._phi = full.copy()
        self._phi[ok] = sc.phi
        self._wall_px = np.zeros(ok.shape, bool)
        self._wall_px[ok] = sc.pix_wall
        self._occluded = ok & ~self._wall_px  # a baffle or a camera-only object in front

    def _sphere_luminance_radiosity(self) -> np.ndarray:
        sc = self._scene
        lamps, x = sc.state()
        out = np.zeros(self._in_circle.shape)
        if lamps:
            acc = np.zeros(sc.cell.shape)
            for name, flux in lamps:
                acc += flux * sc.luminance_per_lm(name, x)
            out[self._in_circle] = acc
        return out

    def _flat_scan_luminance(self) -> np.ndarray:
        self._ensure()
        f = self.features
        # on the lab's rotation stage the opening's direction is where the stage turned the
        # camera (the lab's side), not the features
        held = getattr(self.lab, "camera_scan_deg", lambda: None)()
        sx, sy = held if held is not None else (f["ScanXDeg"], f["ScanYDeg"])
        ax, ay = math.radians(sx), math.radians(sy)
        d = np.array([math.sin(ax) * math.cos(ay), math.sin(ay), math.cos(ax) * math.cos(ay)])
        cosang = np.nan_to_num(self._ray_cam @ d, nan=-1.0)
        inside = cosang >= math.cos(math.radians(f["OpeningRadiusDeg"]))
        return np.where(inside & self._in_circle, float(f["OpeningLuminance"]), 0.0)

    def _checkerboard_luminance(self) -> np.ndarray:
        import cv2  # the Rodrigues formula; the simulator's only OpenCV use

        f = dict(self.features)
        view = getattr(self.lab, "camera_view", lambda: None)()
        if view and view.get("board_rvec") is not None:
            f["BoardRvec"], f["BoardTvec"] = view["board_rvec"], view["board_tvec"]
        rot, _ = cv2.Rodrigues(np.asarray(f["BoardRvec"], float))
        tvec = np.asarray(f["BoardTvec"], float)
        cols, rows = (int(v) for v in f["BoardPattern"])
        sq = float(f["BoardSquareM"])
        # 2×2 sub-pixel rays for anti-aliased edges: offsets around the pixel centre
        s = self.sensor
        out = np.zeros((s.height, s.width))
        n = rot[:, 2]
        for ray in self._subpixel_rays():
            with np.errstate(invalid="ignore", divide="ignore"):
                lam = (n @ tvec) / (ray @ n)
            p = lam[..., None] * ray - tvec
            u = p @ rot  # board coordinates
            bx, by = u[..., 0] / sq, u[..., 1] / sq
            on = (lam > 0) & (bx >= -1) & (bx < cols) & (by >= -1) & (by < rows)
            white = ((np.floor(bx) + np.floor(by)) % 2 == 0)
            val = np.where(on, np.where(white, 1.0, 0.08), 0.35)
            out += np.nan_to_num(val, nan=0.0)
        return np.where(self._in_circle, out / 4.0 * float(f["BoardLuminance"]), 0.0)

    def _subpixel_rays(self) -> list[np.ndarray]:
        """Rays of four sub-pixel points per pixel in OpenCV's camera frame (y down), once."""
        if not hasattr(self, "_sub_rays"):
            s = self.sensor
            rays = []
            for dx in (-0.25, 0.25):
                for dy in (-0.25, 0.25):
                    ray, _ = self.lens.rays(_pixel_centres(s.width, s.height, dx, dy))
                    rays.append(ray * np.array([1.0, -1.0, 1.0]))
            self._sub_rays = rays
        return self._sub_rays

    def luminance(self) -> np.ndarray:
        self._ensure()
        # what is in front of the lens is the lab's (the operator's target, the flat-field
        # source), set on its control side; the Scene feature only where the lab says nothing
        # (the lens cap, Scene "dark", still wins)
        view = getattr(self.lab, "camera_view", lambda: None)()
        scene = self.features["Scene"]
        if view and scene != "dark":
            scene = view["scene"]
        if scene == "sphere":
            return self.sphere_luminance()
        if scene == "flat_scan":
            return self._flat_scan_luminance()
        if scene == "checkerboard":
            return self._checkerboard_luminance()
        return np.zeros(self._theta.shape)

    # -- geometry truth, for the records and the tests that judge
    def project_directions(self, theta_deg: Any, phi_deg: Any) -> np.ndarray:
        """Pixels (..., 2) where the camera images the wall point in direction (θ, φ) from the
        centre (NaN where it does not)."""
        wall = self.mount.radius_m * _unit(np.asarray(theta_deg, float),
                                           np.asarray(phi_deg, float))
        cam = self.mount.to_camera(wall)
        with np.errstate(invalid="ignore"):
            return self.lens.pixels(cam / np.linalg.norm(cam, axis=-1, keepdims=True))

    # -- sensor
    def sensor_temperature_c(self) -> float:
        ambient = self.lab.ambient()[0] if hasattr(self.lab, "ambient") else 25.0
        return float(ambient + self.sensor.self_heating_c)

    def full_scale_adu(self) -> int:
        return 2 ** PIXEL_FORMATS[self.features["PixelFormat"]] - 1

    def adu_per_electron(self) -> float:
        return self.full_scale_adu() / self.sensor.full_well_e * 10 ** (self.features["Gain"] / 20)

    def render(self) -> tuple[np.ndarray, dict[str, Any]]:
        """One frame of the current region, as the sensor would deliver it, and its metadata."""
        with self._lock:
            s = self.sensor
            f = self.features
            t_s = f["ExposureTime"] * 1e-6
            temp = self.sensor_temperature_c()
            dark = s.dark_current_e_per_s * 2 ** ((temp - 25.0) / 6.3)
            mean_e = self.luminance() * s.responsivity_e_per_cd_m2_s * t_s * self.response
            mean_e = mean_e + dark * t_s
            x0, y0, w, h = (int(f["OffsetX"]), int(f["OffsetY"]), int(f["Width"]),
                            int(f["Height"]))
            mean_e = mean_e[y0:y0 + h, x0:x0 + w]
            e = mean_e + np.sqrt(mean_e + s.read_noise_e ** 2) * self._rng.standard_normal(
                mean_e.shape)
            e = np.clip(e, 0.0, s.full_well_e)
            full = self.full_scale_adu()
            adu = e * self.adu_per_electron() + s.black_level_fraction * full
            data = np.clip(np.rint(adu), 0, full).astype(np.uint8 if full == 255 else np.uint16)
            self.frame_id += 1
            meta = {"exposure_us": f["ExposureTime"], "gain_db": f["Gain"],
                    "timestamp_s": float(self.lab.clock.now()), "temperature_c": temp,
                    "frame_id": self.frame_id, "pixel_format": f["PixelFormat"]}
            return data, meta

    # -- features
    _LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
               "ExposureTime": (10.0, 10e6), "Gain": (0.0, 24.0), "ScanXDeg": (-95.0, 95.0),
               "ScanYDeg": (-95.0, 95.0), "OpeningRadiusDeg": (1.0, 60.0),
               "OpeningLuminance": (0.0, 1e6), "BoardSquareM": (1e-4, 1.0),
               "BoardLuminance": (0.0, 1e6)}

    def get(self, name: str) -> Any:
        if name == "DeviceTemperature":
            return self.sensor_temperature_c()
        if name in ("SensorWidth", "SensorHeight"):
            return self.sensor.width if name == "SensorWidth" else self.sensor.height
        if name in ("DeviceModelName", "DeviceSerialNumber", "DeviceVendorName"):
            return {"DeviceModelName": MODEL, "DeviceSerialNumber": self.serial,
                    "DeviceVendorName": VENDOR}[name]
        if name not in self.features:
            raise KeyError(name)
        return self.features[name]

    def set(self, name: str, value: Any) -> None:
        with self._lock:
            if name not in self.features:
                raise KeyError(name)
            if name == "PixelFormat":
                if value not in PIXEL_FORMATS:
                    raise ValueError(f"PixelFormat {value!r} not one of {list(PIXEL_FORMATS)}")
            elif name == "Scene":
                if value not in SCENES:
                    raise ValueError(f"Scene {value!r} not one of {SCENES}")
            elif name in self._LIMITS:
                lo, hi = self._LIMITS[name]
                value = float(value)
                if not lo <= value <= hi:
                    raise ValueError(f"{name} {value} outside [{lo}, {hi}]")
            elif name in ("OffsetX", "OffsetY", "Width", "Height"):
                value = int(value)
                trial = dict(self.features, **{name: value})
                if (trial["Width"] < 1 or trial["Height"] < 1 or trial["OffsetX"] < 0
                        or trial["OffsetY"] < 0
                        or trial["OffsetX"] + trial["Width"] > self.sensor.width
                        or trial["OffsetY"] + trial["Height"] > self.sensor.height):
                    raise ValueError(f"region {name}={value} leaves the "
                                     f"{self.sensor.width}×{self.sensor.height} sensor")
            self.features[name] = value

    def info(self) -> dict[str, Any]:
        """What a GenICam/V4L2 camera reports about itself: identity, sensor, formats,
        features. No lens model, pose, geometry or flat field (those are the truth)."""
        return {"model": MODEL, "vendor": VENDOR, "serial": self.serial, "name": self.name,
                "sensor_width": self.sensor.width, "sensor_height": self.sensor.height,
                "pixel_formats": list(PIXEL_FORMATS), "features": dict(self.features)}


# ---------------------------------------------------------------------------------------------
# truth and the records derived from it (the control endpoint and `sim --calibrations all`)

# the record frame of camera_intrinsics / sphere_geometry (docs/calibrations.md): world X is the
# lab's −y, world Y the lab's x, world Z the lab's z
_TO_RECORD = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _record_point(p: Sequence[float]) -> list[float]:
    return [float(v) for v in _TO_RECORD @ np.asarray(p, float)]


def fit_kannala_brandt(lens: Lens, n: int = 400) -> tuple[float, float, float, float]:
    """κ1…κ4 of the equidistant-base Kannala–Brandt polynomial r/f = θ(1 + κ1θ² + …) that
    reproduces the lens's r/f(θ) over its field (least squares; exact for an equidistant base,
    to ~1e-8 rad for the equisolid one)."""
    if lens.base == "equidistant":
        return lens.kb
    theta = np.linspace(1e-3, math.radians(lens.max_theta_deg), n)
    y = lens.radius(theta) / theta - 1.0
    t2 = theta * theta
    a = np.stack([t2, t2**2, t2**3, t2**4], axis=-1)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return tuple(float(c) for c in coef)  # type: ignore[return-value]


def intrinsics_record(lens: Lens, mount: Mount, width: int, height: int) -> dict[str, Any]:
    """The camera_intrinsics record of a lens and pose, in the record's keys (mapping,
    focal_x_px, …, kb, pitch_deg, roll_deg; docs/calibrations.md) and the upload's (model,
    image_size_px, focal_length_px, principal_point_px, distortion)."""
    kb = list(fit_kannala_brandt(lens))
    return {
        "mapping": "kannala_brandt", "focal_x_px": lens.focal_x_px,
        "focal_y_px": lens.focal_y_px, "cx_px": lens.cx_px, "cy_px": lens.cy_px,
        "skew_px": 0.0, "kb": kb, "pitch_deg": mount.pitch_deg, "roll_deg": mount.roll_deg,
        "sphere_radius_m": mount.radius_m, "max_theta_oa_deg": lens.max_theta_deg,
        "model": "kannala_brandt", "image_size_px": [int(width), int(height)],
        "focal_length_px": [lens.focal_x_px, lens.focal_y_px],
        "principal_point_px": [lens.cx_px, lens.cy_px], "distortion": kb,
    }


def geometry_record(lab: Any, objects: Sequence[Disc | Rod] | None = None) -> dict[str, Any]:
    """The sphere_geometry record: radius, occluders (discs, rods) in the record frame, the
    wall regions behind baffles (shadow cones) and the ports' nominal positions and sizes."""
    sphere = lab.sphere
    rs = float(sphere.radius_m)
    out = []
    if objects is None:  # the objects the lab's (first) camera renders, as the sphere has them
        sims = list(cameras(lab).values())
        objects = sims[0].scene_objects if sims else occluders(rs)
    for o in objects:
        if isinstance(o, Disc):
            out.append({"kind": "disc", "name": o.name, "centre_m": _record_point(o.centre_m),
                        "normal": _record_point(o.normal), "radius_m": o.radius_m})
        else:
            out.append({"kind": "rod", "name": o.name, "start_m": _record_point(o.start_m),
                        "end_m": _record_point(o.end_m), "radius_m": o.radius_m})
    shadows = [{"name": str(s.name), "theta_deg": float(s.theta_deg),
                "phi_deg": float(s.phi_deg), "radius_deg": float(s.radius_deg)}
               for s in getattr(sphere, "shadows", ())]
    # the wall's features as the scenario declares them (dicts with their ``shape``)
    ports = [{"name": str(f["name"]), "theta_deg": float(f["theta_deg"]),
              "phi_deg": float(f["phi_deg"]), "radius_deg": float(f["radius_deg"])}
             for f in getattr(sphere, "features", ()) if f.get("shape") == "port"]
    return {"radius_m": rs, "occluders": out, "shadows": shadows, "ports": ports}


def flat_field_record(sim: FisheyeCameraSim) -> dict[str, Any]:
    """The flat_field record: the sensor's relative response (vignetting × PRNU), mean 1 over
    the image circle, 0 outside it."""
    resp = sim.response
    flat = resp / resp[resp > 0].mean()
    return {"image_size_px": [sim.sensor.width, sim.sensor.height], "unit": "relative",
            "flat": np.round(flat, 4).tolist()}


def _downsample(image: np.ndarray, max_side: int) -> tuple[np.ndarray, int]:
    h, w = image.shape
    k = max(1, math.ceil(max(h, w) / max_side))
    hh, ww = h // k * k, w // k * k
    return image[:hh, :ww].reshape(hh // k, k, ww // k, k).mean(axis=(1, 3)), k


def camera_truth(sim: FisheyeCameraSim, flat_max_side: int = 64) -> dict[str, Any]:
    """The camera as built (for ``GET /truth``): lens, pose, the intrinsics record they imply,
    the datasheet values a lab starts from, and the flat field (block means of
    ``binning``² pixels when the sensor is larger than ``flat_max_side``)."""
    s = sim.sensor
    lens, mount = sim.lens, sim.mount
    nominal, _ = datasheet_lens(s.width, s.height)
    flat, k = _downsample(sim.response, flat_max_side)
    return {
        "lens": {"base": lens.base, "focal_x_px": lens.focal_x_px,
                 "focal_y_px": lens.focal_y_px, "cx_px": lens.cx_px, "cy_px": lens.cy_px,
                 "kb": list(lens.kb), "max_theta_deg": lens.max_theta_deg},
        "pose": {"pitch_deg": mount.pitch_deg, "roll_deg": mount.roll_deg,
                 "sphere_radius_m": mount.radius_m},
        "intrinsics": intrinsics_record(lens, mount, s.width, s.height),
        "datasheet": {"base": nominal.base, "focal_px": nominal.focal_x_px,
                      "cx_px": nominal.cx_px, "cy_px": nominal.cy_px},
        "sensor": {"width": s.width, "height": s.height, "prnu_rel": s.prnu_rel,
                   "vignetting": s.vignetting},
        "flat_field": {"binning": k, "shape": list(flat.shape),
                       "values": np.round(flat, 6).tolist()},
    }


def camera_specs(lab: Any) -> list[tuple[str, dict[str, Any]]]:
    """(name, params) of every ``kind = "camera"`` instrument, or one ``fisheye`` camera in
    the detector port when the scenario declares none."""
    specs = [(s.name, dict(s.params)) for s in lab.instruments if s.kind == "camera"]
    return specs or [("fisheye", {})]


def build_camera(lab: Any, name: str, params: dict[str, Any]) -> FisheyeCameraSim:
    """The camera a scenario declares (params ``width``, ``height``, ``seed``, ``serial`` and
    the lens overrides of :func:`as_built_lens`)."""
    p = dict(params)
    sensor = SensorModel(width=int(p.get("width", 1024)), height=int(p.get("height", 1024)))
    return FisheyeCameraSim(lab, name=name, sensor=sensor, seed=int(p.get("seed", 0)),
                            serial=str(p.get("serial", "FSH-0001")), params=p)


def cameras(lab: Any) -> dict[str, FisheyeCameraSim]:
    """The lab's cameras: the ones its servers run, else the ones its scenario declares, built
    as the servers would build them (the scenario fixes them)."""
    served = getattr(lab, "camera_sims", None)
    if served is None:
        declared = getattr(lab, "_declared_camera_sims", None)
        if declared is None:
            declared = {s.name: build_camera(lab, s.name, dict(s.params))
                        for s in lab.instruments if s.kind == "camera"}
            lab._declared_camera_sims = declared
        served = declared
    return dict(served)


# ---------------------------------------------------------------------------------------------
# the wire


class _Handler(socketserver.StreamRequestHandler):
    server: _Server

    def handle(self) -> None:
        sim = self.server.sim
        while True:
            line = self.rfile.readline()
            if not line:
                return
            try:
                req = json.loads(line)
                op = req["op"]
            except (ValueError, KeyError, TypeError):
                self._send({"ok": False, "code": "bad_request",
                            "error": "send one JSON object per line with an 'op'"})
                continue
            if op == "grab" and not self._fault():
                return
            try:
                if op == "info":
                    self._send({"ok": True, **sim.info()})
                elif op == "get":
                    self._send({"ok": True, "value": sim.get(req["name"])})
                elif op == "set":
                    sim.set(req["name"], req["value"])
                    self._send({"ok": True})
                elif op == "grab":
                    data, meta = sim.render()
                    raw = data.astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
                    self._send({"ok": True, "width": data.shape[1], "height": data.shape[0],
                                "dtype": data.dtype.name, "nbytes": len(raw), "meta": meta})
                    self.wfile.write(raw)
                    self.wfile.flush()
                else:
                    self._send({"ok": False, "code": "bad_request", "error": f"unknown op {op!r}"})
            except KeyError as exc:
                self._send({"ok": False, "code": "unknown_feature",
                            "error": f"no feature {exc.args[0]!r}"})
            except (ValueError, TypeError) as exc:
                self._send({"ok": False, "code": "bad_value", "error": str(exc)})

    def _fault(self) -> bool:
        """Apply a pending fault to this grab; False closes the connection."""
        take = getattr(self.server.lab, "take_fault", None)
        fault = take(self.server.sim.name) if take else None
        if fault is None:
            return True
        if fault.kind == "delay":
            time.sleep(float(fault.params.get("seconds", 1.0)))
            return True
        if fault.kind == "timeout":
            time.sleep(float(fault.params.get("seconds", 5.0)))
            return True
        if fault.kind == "garbage":
            self.wfile.write(b"\x00\xffgarbage\n")
            return True
        # disconnect / permanent: the link drops
        self.connection.shutdown(socket.SHUT_RDWR)
        return False

    def _send(self, obj: dict[str, Any]) -> None:
        self.wfile.write(json.dumps(obj).encode() + b"\n")
        self.wfile.flush()


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, sim: FisheyeCameraSim, lab: Any, port: int = 0) -> None:
        self.sim = sim
        self.lab = lab
        super().__init__(("127.0.0.1", port), _Handler)


def _warm_up(sim: FisheyeCameraSim) -> None:
    """The radiosity render's per-geometry tables and its first transfer (every lamp's source
    term, one LU), built beside the server so the first grab does not wait seconds for them."""
    with sim._lock:
        sim._ensure()
        sc = sim._scene
        lamps = list(sim.lab.lamps)
        if lamps:
            sc.arriving(lamps[0], sc.state()[1])


def serve(sim: FisheyeCameraSim, port: int = 0) -> tuple[str, Any]:
    """Serve ``sim`` on 127.0.0.1; returns (``sim://127.0.0.1:PORT``, close callable)."""
    if sim.render_mode == "radiosity":
        threading.Thread(target=_warm_up, args=(sim,), name=f"camera-{sim.name}-warm-up",
                         daemon=True).start()
    server = _Server(sim, sim.lab, port)
    thread = threading.Thread(target=server.serve_forever, name=f"camera-{sim.name}",
                              daemon=True)
    thread.start()

    def close() -> None:
        server.shutdown()
        server.server_close()

    return f"sim://127.0.0.1:{server.server_address[1]}", close


def start_servers(lab: Any) -> list[Endpoint]:
    """Serve every ``kind = "camera"`` instrument of the scenario (params ``width``, ``height``,
    ``tcp_port``, ``seed``, ``serial``, lens overrides); a scenario without one gets one camera
    named ``fisheye`` in the detector port, so the fisheye protocol always has a camera in the
    virtual lab. The served cameras are kept on the lab (``lab.camera_sims``) for the truth."""
    endpoints = []
    served = {}
    for name, p in camera_specs(lab):
        sim = build_camera(lab, name, p)
        url, close = serve(sim, int(p.get("tcp_port", 0)))
        served[name] = sim
        endpoints.append(Endpoint(name=name, kind="camera", driver="sim-camera", transport=url,
                                  extra={"model": MODEL}, close=close))
    lab.camera_sims = served
    return endpoints
