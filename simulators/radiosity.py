"""The independent twin's sphere: radiosity on a meshed wall, with its own SRDF and ks.

The virtual lab's photometer signal and its truth come from here (``sphere_model.py`` builds
the twin from the scenario, docs/decisions/0014), so a bug in the analysis' (3.5) or in its
quadrature cannot be mirrored in the truth. This module computes from the physics of light in
a sphere and nothing of ``spherelab.photometry``:

* **Wall.** An equal-area mesh of the sphere (``wall_mesh.WallMesh``; why that mesh is said
  there). Each cell's reflectance is an *area average* over sub-cells of named wall features:
  the coating's ρ(λ) times the product of factors (``Spot`` stains or worn coating, the
  hemisphere ``Seam``, ``Dust`` on the lower half), replaced inside a ``Port`` (its own
  reflectance, the rest leaves the sphere) or a ``Patch`` (its own reflectance, the rest is
  absorbed: the lamp holder, see ``lamp_holder``).
* **Baffles.** Discs (``Baffle``) meshed on both sides with their own two-sided reflectance;
  they take part in the inter-reflections and block light along every segment that crosses them
  (ray–disc tests): source → wall, wall ↔ wall, wall → detector.
* **Form factors.** The general point-to-point kernel cosθi·cosθj/(π r²)·A_j (``point_kernel``).
  For two points on a sphere cosθi = cosθj = r/(2R), so the kernel is the constant 1/(4πR²) —
  the classical reason a sphere integrates. Between wall cells the twin uses that constant
  times the ray–disc visibility of the cell centres; to and from baffle cells the general
  kernel. Each emitter's row is normalised to 1, so every watt that leaves a cell arrives
  somewhere and energy is conserved exactly whatever the mesh error of a row (rows that no
  baffle touches already sum to 1 to rounding).
* **Solver.** Radiosity B = ρ∘(E + G·B), G the gathering matrix (G_jk = F_kj·A_k/A_j), solved
  as (I − diag(ρ)·G)·B = ρ∘E with one LU factorisation per geometry and wavelength (the
  last ``LU_CACHE`` kept); any new source term is then two triangular solves, O(n²).
  ``signal_spectrum`` gives a lamp's signal at many wavelengths from each wavelength's beam
  responses (below), so an LU is needed once per wavelength, not per lamp.
* **Source.** A point source of intensity I(θ,φ) (cd, or W/sr: the twin is unit-agnostic; θ, φ
  in the sphere's axes) anywhere inside the sphere. Each cell's direct irradiance
  E_j = I(direction)·cos(incidence)/d² is averaged over sub-cells, with baffle occlusion per
  sub-cell, so the direct flux Σ E_j·A_j is a quadrature of ∫I dΩ whose error shrinks with the
  sub-cells (``PointSource``; a ``beam`` deposits a collimated flux where it first hits; ``rays``
  spreads a beam of finite cross-section, sampled by equal-flux rays, over the cells each ray
  first hits — the external source's beam through its precision aperture,
  ``aperture_beam_rays``, lights its real footprint).
* **Detector.** The photometer head in its port: irradiance on the port plane,
  Σ_j (B_j/π)·cosθd·cosθj/r²·A_j over the cells inside its field of view (a cone about its
  axis) that it can see past the baffles, sub-sampled like the source term; plus the source's
  direct light unless a baffle blocks it (``Detector.ideal_shield`` is the textbook limit of a
  shield that casts no shadow, for closed forms).
* **Camera hook.** ``RadiositySolution.wall_radiance(θ, φ)``: B_j/π of the cell in that
  direction from the centre; ``RadiositySolution.radiance_along(origin, rays)``: B_j/π of the
  first wall or baffle cell along each ray from a camera in its port — for the fisheye
  renderer to sample per pixel. ``SphereTwin.reflectance_toward`` (ρ point-sampled),
  ``wall_visible_from`` (the direct light's baffle test) and ``arriving_many`` (H of several
  source terms from one LU) are what the camera's ``radiosity`` render uses.
* **Truth.** ``SphereTwin.beam_response`` is the detector signal per watt (lumen) deposited
  in each cell — one transposed solve gives all cells at once (the adjoint of the radiosity
  system). ``SphereTwin.srdf`` is the response to a narrow beam from the centre towards each
  wall cell (the first cell the beam hits, wall or baffle), normalised to its mean over
  directions — the dissertation's K(θ,φ) as §3.2 measures it by scanning the wall with a spot
  source. ``SphereTwin.spatial_correction`` is ks = (i_std/Φ_std)/(i_DUT/Φ_DUT) from simulated
  signals: the quantity (3.5) approximates, Φ_DUT = ks·(i_DUT/i_std)·Φ_std (a DUT that beams
  onto a dark part of the wall reads low per lumen, so its ks is > 1).

Standard integrating-sphere theory (Labsphere, "Integrating Sphere Theory and Applications",
technical guide): for a sphere of reflectance ρ and port fraction f the wall radiance is
L = Φ/(π·A_s) · ρ/(1 − ρ(1 − f)); the tests check the twin against that and against the sphere
multiplier 1/(1 − ρ) of a closed sphere.

Not modelled here: the lamp's own body and mounted objects (``sphere_model.py`` adds them as
an absorbing body at the centre), specular or non-Lambertian reflection, baffles that
intersect each other or the wall (not checked: keep them apart), a lamp frame rotated against
the sphere's axes.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.linalg import lu_factor, lu_solve

from .wall_mesh import DiscMesh, WallMesh, angles_deg, directions

__all__ = [
    "Baffle",
    "Detector",
    "Dust",
    "IntensityTable",
    "Patch",
    "PointSource",
    "Port",
    "RadiositySolution",
    "Reflectance",
    "Seam",
    "SourceTerm",
    "SphereTwin",
    "Spot",
    "TwinError",
    "Wall",
    "aperture_beam_rays",
    "lamp_holder",
    "point_kernel",
]


class TwinError(ValueError):
    """The twin was given a geometry or input it cannot model; the message says what to fix."""


# --- reflectance ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Reflectance:
    """A reflectance factor: neutral (one number) or spectral (values on a wavelength grid,
    linearly interpolated, held constant beyond its ends)."""

    wavelength_nm: tuple[float, ...]
    values: tuple[float, ...]

    @classmethod
    def neutral(cls, value: float) -> Reflectance:
        return cls.spectral([555.0], [value])

    @classmethod
    def spectral(cls, wavelength_nm: Sequence[float], values: Sequence[float]) -> Reflectance:
        wl = np.asarray(wavelength_nm, float).ravel()
        v = np.asarray(values, float).ravel()
        if wl.shape != v.shape or wl.size == 0:
            raise TwinError(f"a spectral reflectance needs as many values as wavelengths, got "
                            f"{v.size} values for {wl.size} wavelengths")
        if np.any(np.diff(wl) <= 0):
            raise TwinError("reflectance wavelengths must increase strictly")
        if np.any((v < 0) | (v > 1)) or not np.all(np.isfinite(v)):
            raise TwinError(f"a reflectance factor lies in [0, 1], got {v.min()}…{v.max()}")
        return cls(tuple(wl.tolist()), tuple(v.tolist()))

    def at(self, wavelength_nm: float) -> float:
        return float(np.interp(wavelength_nm, self.wavelength_nm, self.values))


def _reflectance(value: Any) -> Reflectance:
    if isinstance(value, Reflectance):
        return value
    if isinstance(value, (int, float)):
        return Reflectance.neutral(float(value))
    wl, v = value
    return Reflectance.spectral(wl, v)


# --- wall features ----------------------------------------------------------------------------
def _cap(theta_deg: float, phi_deg: float, radius_deg: float, u: np.ndarray) -> np.ndarray:
    axis = directions(theta_deg, phi_deg)
    return u @ axis >= math.cos(math.radians(radius_deg))


@dataclass(frozen=True)
class Port:
    """An opening of angular radius ``radius_deg`` (a cap seen from the centre) at (θ, φ).
    ``reflectance``: what the port's contents reflect back diffusely (0 for an open port or a
    black detector head); the rest leaves the sphere."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float
    reflectance: Reflectance | float = 0.0

    def inside(self, u: np.ndarray) -> np.ndarray:
        return _cap(self.theta_deg, self.phi_deg, self.radius_deg, u)


@dataclass(frozen=True)
class Patch:
    """A wall region with its own reflectance instead of the coating's (the lamp holder's foot,
    a plate); what it does not reflect it absorbs."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float
    reflectance: Reflectance | float

    def inside(self, u: np.ndarray) -> np.ndarray:
        return _cap(self.theta_deg, self.phi_deg, self.radius_deg, u)


def lamp_holder(radius_deg: float = 10.0, reflectance: Reflectance | float = 0.5,
                name: str = "lamp holder") -> Patch:
    """The lamp holder where it meets the wall at the top (θ = 0): a patch of its own,
    darker than the coating."""
    return Patch(name, 0.0, 0.0, radius_deg, reflectance)


@dataclass(frozen=True)
class Spot:
    """A hard-edged cap where the coating's reflectance is multiplied by ``factor`` (< 1: a
    stain or worn coating, > 1: fresher coating)."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float
    factor: float

    def factor_at(self, u: np.ndarray) -> np.ndarray:
        return np.where(_cap(self.theta_deg, self.phi_deg, self.radius_deg, u), self.factor,
                        1.0)


@dataclass(frozen=True)
class Seam:
    """The joint of the two hemispheres: a band of half-width ``half_width_deg`` (degrees of
    arc) about the great circle whose pole is (``pole_theta_deg``, ``pole_phi_deg``), where
    the coating is multiplied by ``factor``. The pole at θ = 90°, φ = 0° gives the seam through
    φ = ±90° of the reference sphere (Fig. 3.2)."""

    name: str
    half_width_deg: float
    factor: float
    pole_theta_deg: float = 90.0
    pole_phi_deg: float = 0.0

    def factor_at(self, u: np.ndarray) -> np.ndarray:
        pole = directions(self.pole_theta_deg, self.pole_phi_deg)
        near = np.abs(u @ pole) <= math.sin(math.radians(self.half_width_deg))
        return np.where(near, self.factor, 1.0)


@dataclass(frozen=True)
class Dust:
    """Dust settles on surfaces that face up: on the lower hemisphere the inward normal's
    upward component is −cosθ, so the coating is multiplied by 1 − depth·max(0, −cosθ) —
    unchanged at the equator, lowest (1 − depth) at the bottom."""

    name: str
    depth: float

    def factor_at(self, u: np.ndarray) -> np.ndarray:
        return 1.0 - self.depth * np.maximum(0.0, -u[..., 2])


WallFeature = Port | Patch | Spot | Seam | Dust


@dataclass(frozen=True)
class Wall:
    """The coating and the named features on it. Ports and patches replace the coating where
    they lie (the first listed wins where two overlap); the other features multiply it."""

    coating: Reflectance | float
    features: tuple[WallFeature, ...] = ()


# --- baffles, detector, sources ---------------------------------------------------------------
@dataclass(frozen=True)
class Baffle:
    """A disc of ``radius_m`` centred at ``centre_m`` (metres from the sphere centre) with unit
    ``normal``; both sides reflect diffusely with ``reflectance``."""

    name: str
    centre_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius_m: float
    reflectance: Reflectance | float

    @classmethod
    def facing(cls, name: str, theta_deg: float, phi_deg: float, distance_m: float,
               radius_m: float, reflectance: Reflectance | float) -> Baffle:
        """A disc on the line from the centre towards (θ, φ), ``distance_m`` from the centre,
        square to that line: where a baffle stands to hide a port from a lamp at the centre."""
        axis = directions(theta_deg, phi_deg)
        return cls(name, tuple((distance_m * axis).tolist()), tuple(axis.tolist()),
                   radius_m, reflectance)


@dataclass(frozen=True)
class Detector:
    """The photometer head at the wall point (θ, φ), its cosine-corrected surface in the port
    plane. It sees the cells inside a cone of ``fov_half_angle_deg`` about its axis (towards
    ``aim_m``, the centre by default). ``ideal_shield``: the textbook shield that hides the
    source from the head but casts no shadow and reflects nothing (for closed forms; a real
    shield is a ``Baffle``)."""

    theta_deg: float
    phi_deg: float
    fov_half_angle_deg: float = 90.0
    aim_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ideal_shield: bool = False


class IntensityTable:
    """I(θ, φ) from a table on a (θ, φ) grid in degrees (θ over 0…180°, φ over a period:
    closed 0…360° or stopping short of 360°), bilinear, periodic in φ."""

    def __init__(self, theta_deg: Any, phi_deg: Any, values: Any) -> None:
        th = np.asarray(theta_deg, float)
        ph = np.asarray(phi_deg, float)
        v = np.asarray(values, float)
        if v.shape != (th.size, ph.size):
            raise TwinError(f"intensity table shape {v.shape} does not match the grid "
                            f"({th.size}, {ph.size})")
        if abs(th[0]) > 1e-9 or abs(th[-1] - 180.0) > 1e-9:
            raise TwinError("an intensity table's θ grid must run from 0° to 180°")
        if ph[-1] - ph[0] < 360.0 - 1e-9:  # open period: close it with the first column
            ph = np.append(ph, ph[0] + 360.0)
            v = np.concatenate([v, v[:, :1]], axis=1)
        self._phi0 = float(ph[0])
        self._interp = RegularGridInterpolator((th, ph), v)

    def __call__(self, theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
        th, ph = np.broadcast_arrays(np.asarray(theta_deg, float),
                                     (np.asarray(phi_deg, float) - self._phi0) % 360.0
                                     + self._phi0)
        pts = np.stack([np.clip(th.ravel(), 0.0, 180.0), ph.ravel()], axis=-1)
        return self._interp(pts).reshape(th.shape)


@dataclass(frozen=True)
class PointSource:
    """A lamp as a point at ``position_m`` with intensity I(θ, φ) (a callable of arrays of θ
    and φ in degrees, the sphere's axes; e.g. an ``IntensityTable``)."""

    intensity: Callable[[np.ndarray, np.ndarray], np.ndarray]
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SourceTerm:
    """Direct irradiance on every cell (wall cells first, then each baffle's front and back
    cells) and on the detector, and the flux it carries (Σ E_j·A_j)."""

    irradiance: np.ndarray
    detector_direct: float
    flux: float


def _sunflower(n: int, radius: float) -> np.ndarray:
    """``n`` points (n, 2) spread evenly (equal area each) over a disc of ``radius``."""
    k = np.arange(n) + 0.5
    r = radius * np.sqrt(k / n)
    a = k * math.pi * (3.0 - math.sqrt(5.0))  # the golden angle
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)


def aperture_beam_rays(aperture_centre_m: Any, towards_m: Any, aperture_radius_m: float,
                       source_distance_m: float, source_radius_m: float = 0.0, *,
                       n_aperture: int = 4096, n_source: int = 16
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Rays (origins, vectors; (n, 3) each, equal flux) of the external source's beam: a lamp
    of emitting radius ``source_radius_m`` (0: a point) ``source_distance_m`` behind a
    precision aperture of ``aperture_radius_m`` centred at ``aperture_centre_m``, both square
    to the axis towards ``towards_m``. Every lamp point sends a ray through every aperture
    point (the aperture's illuminance taken as uniform, as ka ≈ 1 says), so the beam diverges
    as the aperture and the lamp's distance set: its spot on the far wall grows with the
    chord and has a penumbra of the lamp's size."""
    c = np.asarray(aperture_centre_m, float)
    axis = np.asarray(towards_m, float) - c
    axis = axis / np.linalg.norm(axis)
    if not (aperture_radius_m > 0 and source_distance_m > 0 and source_radius_m >= 0):
        raise TwinError("the external beam needs an aperture radius > 0, a lamp distance > 0 "
                        "and a lamp radius ≥ 0 (metres)")
    u, v = _frame(axis)
    ap = _sunflower(int(n_aperture), float(aperture_radius_m))
    src = (_sunflower(int(n_source), float(source_radius_m)) if source_radius_m > 0
           else np.zeros((1, 2)))
    aperture = c + ap[:, :1] * u + ap[:, 1:] * v  # (na, 3)
    lamp = c - source_distance_m * axis + src[:, :1] * u + src[:, 1:] * v  # (ns, 3)
    vectors = (aperture[None, :, :] - lamp[:, None, :]).reshape(-1, 3)
    origins = np.broadcast_to(aperture[None, :, :], (lamp.shape[0], *aperture.shape))
    return np.ascontiguousarray(origins.reshape(-1, 3)), vectors


def point_kernel(p_i: np.ndarray, n_i: np.ndarray, p_j: np.ndarray,
                 n_j: np.ndarray) -> np.ndarray:
    """Differential form factor density cosθi·cosθj/(π r²) between points p_i, p_j with unit
    normals n_i, n_j (broadcasting over leading axes; 0 where either faces away)."""
    d = np.asarray(p_j, float) - np.asarray(p_i, float)
    r2 = np.sum(d * d, axis=-1)
    r = np.sqrt(r2)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_i = np.sum(n_i * d, axis=-1) / r
        cos_j = -np.sum(n_j * d, axis=-1) / r
        k = np.maximum(cos_i, 0.0) * np.maximum(cos_j, 0.0) / (math.pi * r2)
    return np.where(r2 > 0.0, k, 0.0)


def _kernel_block(p: np.ndarray, n_p: np.ndarray, q: np.ndarray,
                  n_q: np.ndarray) -> np.ndarray:
    """``point_kernel`` for every pair of rows of p (n, 3) and q (m, 3), as an (n, m) array,
    through matrix products instead of (n, m, 3) temporaries (r ≥ 1 mm here, so the
    expansion r² = |p|² + |q|² − 2p·q loses nothing that matters)."""
    r2 = np.sum(p * p, axis=1)[:, None] + np.sum(q * q, axis=1)[None, :] - 2.0 * (p @ q.T)
    np.maximum(r2, 0.0, out=r2)
    cos_p = n_p @ q.T - np.sum(n_p * p, axis=1)[:, None]  # n_p·(q − p), times r
    cos_q = p @ n_q.T - np.sum(n_q * q, axis=1)[None, :]  # n_q·(p − q), times r
    np.maximum(cos_p, 0.0, out=cos_p)
    np.maximum(cos_q, 0.0, out=cos_q)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = cos_p * cos_q / (math.pi * r2 * r2)
    k[r2 == 0.0] = 0.0
    return k


# --- the twin -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Disc:
    baffle: Baffle
    mesh: DiscMesh
    centre: np.ndarray
    normal: np.ndarray
    u: np.ndarray
    v: np.ndarray
    reflectance: Reflectance

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        return self.centre + xy[..., :1] * self.u + xy[..., 1:2] * self.v

    def local(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(height above the plane, x, y) of points p (..., 3)."""
        a = p - self.centre
        return a @ self.normal, a @ self.u, a @ self.v


def _frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


@dataclass
class _Group:
    """A set of cells from one surface: the wall, or one side of one baffle."""

    owner: int  # −1 the wall, else the baffle's index
    start: int
    count: int
    points: np.ndarray  # (count, 3) cell centres
    normals: np.ndarray  # (count, 3)
    sub_points: np.ndarray  # (count, s², 3)
    sub_normals: np.ndarray  # (count, s², 3): on the wall each sub-cell's own inward normal


@dataclass(frozen=True)
class RadiositySolution:
    """One source term solved at one wavelength."""

    twin: SphereTwin
    wavelength_nm: float
    source: SourceTerm
    radiosity: np.ndarray  # B, exitance of every cell (lm/m² for an intensity in cd)
    irradiance: np.ndarray  # H = E + G·B, everything arriving at each cell
    signal_indirect: float  # detector irradiance from the cells it sees
    signal: float  # plus the source's direct light on the detector

    @property
    def cell_radiance(self) -> np.ndarray:
        """Lambertian radiance B_j/π of every cell."""
        return self.radiosity / math.pi

    def wall_radiance(self, theta_deg: Any, phi_deg: Any) -> np.ndarray:
        """B/π of the wall cell in direction (θ, φ) from the sphere centre — what a camera
        pixel that maps to that wall point sees (baffles in front of it are the renderer's
        business: ``SphereTwin.first_hit`` finds them)."""
        idx = self.twin.mesh.cell_of(theta_deg, phi_deg)
        return self.cell_radiance[idx]

    def radiance_along(self, origin_m: Any, vectors: Any) -> np.ndarray:
        """B/π of the first surface (wall or baffle) that rays from ``origin_m`` along
        ``vectors`` (..., 3) meet — a camera in a port sampling its pixels' rays."""
        return self.cell_radiance[self.twin.first_hit(origin_m, vectors)]

    @property
    def wall_irradiance(self) -> np.ndarray:
        return self.irradiance[: self.twin.mesh.n_cells]

    def power_balance(self) -> dict[str, float]:
        """Where the source's flux goes: absorbed by the wall coating, patches and baffles, and
        lost through ports (the part of the light reaching a port that it does not reflect)."""
        t = self.twin
        a = t.areas_m2
        arriving = self.irradiance * a
        leaving = self.radiosity * a
        n = t.mesh.n_cells
        lost = 0.0
        for k, port in enumerate(t.ports):
            rho = _reflectance(port.reflectance).at(self.wavelength_nm)
            lost += float(np.sum(t.port_coverage[k] * (1.0 - rho) * arriving[:n]))
        absorbed = float(np.sum(arriving - leaving)) - lost
        return {"source_flux": self.source.flux, "absorbed": absorbed,
                "lost_through_ports": lost}


class SphereTwin:
    """Geometry (form factors, detector weights) built once; a cached LU per wavelength."""

    LU_CACHE = 4  # wavelengths whose factorisation is kept

    def __init__(self, mesh: WallMesh, wall: Wall, detector: Detector, *,
                 baffles: Sequence[Baffle] = (), subcells: int = 4, feature_subcells: int = 10,
                 baffle_rings: int = 6) -> None:
        self.mesh = mesh
        self.wall = wall
        self.detector = detector
        self.subcells = int(subcells)
        r = mesh.radius_m
        self._coating = _reflectance(wall.coating)
        self._wall_properties(feature_subcells)
        # baffles
        self.discs: list[_Disc] = []
        for b in baffles:
            c = np.asarray(b.centre_m, float)
            n = np.asarray(b.normal, float)
            if np.linalg.norm(n) == 0:
                raise TwinError(f"baffle {b.name!r} needs a non-zero normal")
            n = n / np.linalg.norm(n)
            if not b.radius_m > 0 or np.linalg.norm(c) + b.radius_m >= r:
                raise TwinError(f"baffle {b.name!r} (centre {np.linalg.norm(c):.3f} m from the "
                                f"centre, radius {b.radius_m} m) must lie inside the sphere of "
                                f"radius {r} m; move it inwards or make it smaller")
            u, v = _frame(n)
            self.discs.append(_Disc(b, DiscMesh.for_disc(b.radius_m, baffle_rings), c, n, u, v,
                                    _reflectance(b.reflectance)))
        self._build_groups()
        self._detector_geometry()
        self._form_factors()
        self._detector_weights()
        # one LU is an n × n array (≈ 100 MB at 3600 cells): keep the last few wavelengths
        self._lu: OrderedDict[float, Any] = OrderedDict()
        self._adjoint: dict[float, np.ndarray] = {}

    # --- wall reflectance ---------------------------------------------------------------------
    def _wall_properties(self, s: int) -> None:
        u = self.mesh.subcell_directions(s)  # (N, s², 3)
        free = np.ones(u.shape[:2], bool)
        self.ports = [f for f in self.wall.features if isinstance(f, Port)]
        self.patches = [f for f in self.wall.features if isinstance(f, Patch)]
        self.port_coverage = np.zeros((len(self.ports), self.mesh.n_cells))
        self.patch_coverage = np.zeros((len(self.patches), self.mesh.n_cells))
        for f in self.wall.features:
            if isinstance(f, (Port, Patch)):
                inside = f.inside(u) & free
                free &= ~inside
                if isinstance(f, Port):
                    self.port_coverage[self.ports.index(f)] = inside.mean(axis=1)
                else:
                    self.patch_coverage[self.patches.index(f)] = inside.mean(axis=1)
        factor = np.ones(u.shape[:2])
        for f in self.wall.features:
            if isinstance(f, (Spot, Seam, Dust)):
                factor = factor * f.factor_at(u)
        if np.any(factor < 0):
            raise TwinError("wall features multiply the coating to a negative reflectance; "
                            "check the factors and the dust depth (≤ 1)")
        # ρ_j(λ) = coating_share_j·ρ_coat(λ) + Σ_k coverage_kj·ρ_k(λ)
        self.coating_share = np.where(free, factor, 0.0).mean(axis=1)

    @property
    def port_fraction(self) -> float:
        """Open-port area over the wall area, as meshed (area-averaged coverage)."""
        return float(self.port_coverage.sum() / self.mesh.n_cells)

    def reflectance(self, wavelength_nm: float) -> np.ndarray:
        """ρ of every cell (wall cells, then each baffle's front and back cells) at λ."""
        rho = self.coating_share * self._coating.at(wavelength_nm)
        for k, f in enumerate(self.ports):
            rho = rho + self.port_coverage[k] * _reflectance(f.reflectance).at(wavelength_nm)
        for k, f in enumerate(self.patches):
            rho = rho + self.patch_coverage[k] * _reflectance(f.reflectance).at(wavelength_nm)
        if np.max(rho) > 1.0 + 1e-12:
            c = int(np.argmax(rho))
            th, ph = angles_deg(self.mesh.centres[c])
            raise TwinError(f"the wall reflects more than it receives at θ={th:.1f}°, "
                            f"φ={ph:.1f}° (ρ = {rho[c]:.4f} at {wavelength_nm} nm): lower the "
                            f"factors of the features there or the coating")
        parts = [rho]
        for d in self.discs:
            parts.append(np.full(2 * d.mesh.n_cells, d.reflectance.at(wavelength_nm)))
        return np.concatenate(parts)

    # --- geometry -----------------------------------------------------------------------------
    def _build_groups(self) -> None:
        m = self.mesh
        s = self.subcells
        sub = m.subcell_directions(s)
        self.groups = [_Group(-1, 0, m.n_cells, m.points_m, m.normals, m.radius_m * sub, -sub)]
        areas = [m.areas_m2]
        start = m.n_cells
        for b, d in enumerate(self.discs):
            centres = d.to_world(d.mesh.subcell_points(1)[:, 0, :])
            subs = d.to_world(d.mesh.subcell_points(s))
            for side in (1.0, -1.0):
                normal = np.broadcast_to(side * d.normal, centres.shape)
                self.groups.append(_Group(b, start, d.mesh.n_cells, centres, normal, subs,
                                          np.broadcast_to(side * d.normal, subs.shape)))
                areas.append(np.full(d.mesh.n_cells, d.mesh.cell_area_m2))
                start += d.mesh.n_cells
        self.areas_m2 = np.concatenate(areas)
        self.n_cells = start

    def _visible(self, p: np.ndarray, q: np.ndarray, owner_p: int, owner_q: int,
                 chunk: int = 256) -> np.ndarray:
        """Bool (len p, len q): the segment p_i → q_j crosses no baffle (a surface never
        blocks the light it emits or receives itself)."""
        out = np.ones((len(p), len(q)), bool)
        for b, d in enumerate(self.discs):
            if b in (owner_p, owner_q):
                continue
            hp, xp, yp = d.local(p)
            hq, xq, yq = d.local(q)
            r2 = d.mesh.radius_m**2
            for i0 in range(0, len(p), chunk):
                sl = slice(i0, i0 + chunk)
                a = hp[sl, None]
                cross = a * hq[None, :] < 0.0
                if not cross.any():
                    continue
                with np.errstate(invalid="ignore", divide="ignore"):
                    t = a / (a - hq[None, :])  # nan only where nothing crosses
                    x = xp[sl, None] + t * (xq[None, :] - xp[sl, None])
                    y = yp[sl, None] + t * (yq[None, :] - yp[sl, None])
                    out[sl] &= ~(cross & (x * x + y * y < r2))
        return out

    def _form_factors(self) -> None:
        """The gathering matrix G (G_jk = F_kj·A_k/A_j, H = E + G·B) from the emitting form
        factors F (row: emitter, column: receiver) normalised to Σ_j F_kj = 1.

        Built as Fᵀ directly — the receiver's block row from the emitter's cells — so the
        n × n array is never transposed: the kernel and the visibility are symmetric in the
        pair, and F's row sums are Fᵀ's column sums."""
        n = self.n_cells
        ft = np.zeros((n, n))
        rr = self.mesh.radius_m
        for gj in self.groups:  # receivers: the rows of Fᵀ
            rows = slice(gj.start, gj.start + gj.count)
            a_j = self.areas_m2[rows][:, None]
            for gk in self.groups:  # emitters: its columns
                if gj.owner == gk.owner and gj.owner >= 0:
                    continue  # a flat disc side sees neither itself nor its other side
                cols = slice(gk.start, gk.start + gk.count)
                vis = self._visible(gj.points, gk.points, gj.owner, gk.owner)
                if gj.owner == -1 and gk.owner == -1:
                    # on the sphere the kernel is 1/(4πR²) exactly (self-view included)
                    ft[rows, cols] = vis * (a_j / (4.0 * math.pi * rr**2))
                else:
                    block = _kernel_block(gj.points, gj.normals, gk.points, gk.normals)
                    block *= vis
                    block *= a_j
                    ft[rows, cols] = block
        sums = ft.sum(axis=0)  # Σ_j F_kj per emitter k
        if np.any(sums <= 0):  # pragma: no cover - every cell sees some wall
            raise TwinError("a cell sees nothing; check that no baffle encloses another")
        self.row_sums_raw = sums  # before normalisation: 1 up to the mesh error of each row
        a = self.areas_m2
        ft *= (a / sums)[None, :]  # normalise F's rows and weight by the emitter's area …
        ft /= a[:, None]  # … over the receiver's
        self.gather = ft

    def _detector_geometry(self) -> None:
        det = self.detector
        rr = self.mesh.radius_m
        if not 0.0 < det.fov_half_angle_deg <= 90.0:
            raise TwinError(f"the detector's field of view is a half-angle in (0°, 90°], got "
                            f"{det.fov_half_angle_deg}°")
        self.detector_point = rr * directions(det.theta_deg, det.phi_deg)
        self.detector_normal = -self.detector_point / rr
        axis = np.asarray(det.aim_m, float) - self.detector_point
        if np.linalg.norm(axis) == 0 or axis @ self.detector_normal <= 0:
            raise TwinError("the detector must aim at a point inside the sphere, in front of "
                            "its port")
        self.detector_axis = axis / np.linalg.norm(axis)
        self._cos_fov = math.cos(math.radians(det.fov_half_angle_deg))

    def _detector_weights(self) -> None:
        """w_j: detector irradiance per unit exitance B_j of cell j (sub-sampled kernel)."""
        w = np.zeros(self.n_cells)
        pd = self.detector_point
        nd = self.detector_normal
        tiny = 1e-9 * self.mesh.radius_m
        for g in self.groups:
            q = g.sub_points.reshape(-1, 3)
            nq = g.sub_normals.reshape(-1, 3)
            d = q - pd
            dist = np.linalg.norm(d, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                in_fov = (d @ self.detector_axis) / dist >= self._cos_fov - 1e-12
            k = point_kernel(pd, nd, q, nq)
            vis = self._visible(pd[None, :], q, -1, g.owner)[0]
            k = np.where((dist > tiny) & in_fov & vis, k, 0.0)
            w[g.start:g.start + g.count] = (k.reshape(g.count, -1).mean(axis=1)
                                            * self.areas_m2[g.start:g.start + g.count])
        self.detector_weights = w

    # --- sources ------------------------------------------------------------------------------
    def _check_inside(self, p: np.ndarray, what: str, *, wall_ok: bool = False) -> None:
        rr = self.mesh.radius_m
        if np.linalg.norm(p) > rr * (1.0 + 1e-9) or (not wall_ok and np.linalg.norm(p) >= rr):
            raise TwinError(f"{what} at {np.round(p, 4).tolist()} m is not inside the sphere "
                            f"of radius {rr} m")
        for d in self.discs:
            h, x, y = d.local(p)
            if abs(h) < 1e-9 * self.mesh.radius_m and x * x + y * y <= d.mesh.radius_m**2:
                raise TwinError(f"{what} lies on baffle {d.baffle.name!r}; move it off the "
                                f"disc")

    def _check_inside_many(self, p: np.ndarray, what: str) -> None:
        """``_check_inside`` (the wall allowed) for many points (n, 3) at once."""
        rr = self.mesh.radius_m
        bad = np.linalg.norm(p, axis=1) > rr * (1.0 + 1e-9)
        for d in self.discs:
            h, x, y = d.local(p)
            bad |= (np.abs(h) < 1e-9 * rr) & (x * x + y * y <= d.mesh.radius_m**2)
        if bad.any():
            self._check_inside(p[int(np.argmax(bad))], what, wall_ok=True)

    def source_term(self, source: PointSource) -> SourceTerm:
        """Direct irradiance of a point source on every cell (sub-cell average, baffles
        occlude) and on the detector."""
        s = np.asarray(source.position_m, float)
        self._check_inside(s, "the source")
        e = np.zeros(self.n_cells)
        for g in self.groups:
            q = g.sub_points.reshape(-1, 3)
            nq = g.sub_normals.reshape(-1, 3)
            d = q - s
            dist2 = np.sum(d * d, axis=1)
            dist = np.sqrt(dist2)
            cos_inc = -np.sum(nq * d, axis=1) / dist
            th, ph = angles_deg(d)
            intensity = np.asarray(source.intensity(th, ph), float)
            if intensity.shape != th.shape or not np.all(np.isfinite(intensity) & (intensity >= 0)):
                raise TwinError("a source's intensity must be a finite, non-negative array of "
                                "the shape of its (θ, φ) arguments")
            vis = self._visible(s[None, :], q, -1, g.owner)[0]
            irr = np.where(vis, intensity * np.maximum(cos_inc, 0.0) / dist2, 0.0)
            e[g.start:g.start + g.count] = irr.reshape(g.count, -1).mean(axis=1)
        direct = 0.0
        if not self.detector.ideal_shield:
            d = self.detector_point - s
            dist = float(np.linalg.norm(d))
            cos_d = float(-(self.detector_normal @ d) / dist)
            in_fov = float(-(self.detector_axis @ d) / dist) >= self._cos_fov - 1e-12
            vis = bool(self._visible(s[None, :], self.detector_point[None, :], -1, -1)[0, 0])
            if in_fov and vis and cos_d > 0:
                th, ph = angles_deg(d)
                direct = float(np.asarray(source.intensity(np.atleast_1d(th),
                                                           np.atleast_1d(ph)))[0])
                direct *= cos_d / dist**2
        return SourceTerm(e, direct, float(np.sum(e * self.areas_m2)))

    def first_hit(self, origin_m: Any, vectors: Any) -> np.ndarray:
        """Index of the first cell (wall or baffle side) hit by rays from ``origin_m`` (inside
        the sphere or on its wall: a camera or the external beam's port; one point (3,) for
        every ray, or one per ray (..., 3)) along ``vectors`` (..., 3)."""
        dv = np.asarray(vectors, float)
        dv = dv / np.linalg.norm(dv, axis=-1, keepdims=True)
        o = np.asarray(origin_m, float)
        if o.ndim == 1:
            self._check_inside(o, "the ray origin", wall_ok=True)
        else:
            self._check_inside_many(o.reshape(-1, 3), "a ray origin")
        o = np.broadcast_to(o, dv.shape)
        od = np.sum(dv * o, axis=-1)
        t_wall = -od + np.sqrt(np.maximum(od**2 - np.sum(o * o, axis=-1)
                                          + self.mesh.radius_m**2, 0.0))
        hit = self.mesh.cell_of_direction(o + t_wall[..., None] * dv)
        t_best = t_wall
        for b, d in enumerate(self.discs):
            denom = dv @ d.normal
            with np.errstate(invalid="ignore", divide="ignore"):
                t = ((d.centre - o) @ d.normal) / denom
            x = (o - d.centre) @ d.u + t * (dv @ d.u)
            y = (o - d.centre) @ d.v + t * (dv @ d.v)
            on = (t > 0) & (t < t_best) & (x * x + y * y < d.mesh.radius_m**2)
            # the side that faces the origin: front (+normal) if the origin is above the plane
            front = ((o - d.centre) @ d.normal) > 0
            cell = np.where(front, self.groups[1 + 2 * b].start,
                            self.groups[2 + 2 * b].start) + d.mesh.cell_of(
                np.where(on, x, 0.0), np.where(on, y, 0.0))
            # rays parallel to the disc have no crossing (NaN): they are not `on`; index them at 0
            hit = np.where(on, cell, hit)
            t_best = np.where(on, t, t_best)
        return hit

    def beam(self, origin_m: Any, direction: Any, flux: float) -> SourceTerm:
        """A narrow collimated beam from ``origin_m``: all its flux lands in the first cell it
        hits (one step of an SRDF scan; the external beam's pencil limit)."""
        k = int(self.first_hit(origin_m, np.asarray(direction, float)[None, :])[0])
        e = np.zeros(self.n_cells)
        e[k] = flux / self.areas_m2[k]
        return SourceTerm(e, 0.0, float(flux))

    def entry_points(self, origins_m: Any, vectors: Any) -> np.ndarray:
        """Where rays from ``origins_m`` (..., 3; outside the sphere, e.g. in a precision
        aperture's plane beyond its port, or inside it) along ``vectors`` enter the sphere: the
        near crossing of its wall for an origin outside, the origin itself inside. The port's
        rim is not traced: the aperture, not the port, limits the beam."""
        dv = np.asarray(vectors, float)
        dv = dv / np.linalg.norm(dv, axis=-1, keepdims=True)
        o = np.broadcast_to(np.asarray(origins_m, float), dv.shape)
        rr = self.mesh.radius_m
        od = np.sum(dv * o, axis=-1)
        disc = od**2 - np.sum(o * o, axis=-1) + rr**2
        t_far = -od + np.sqrt(np.maximum(disc, 0.0))
        if np.any(disc <= 0.0) or np.any(t_far <= 0.0):
            raise TwinError("a ray of the beam misses the sphere; aim the beam through its port "
                            "at the wall")
        t_near = np.maximum(-od - np.sqrt(np.maximum(disc, 0.0)), 0.0)
        p = o + t_near[..., None] * dv
        outside = np.sum(o * o, axis=-1) > rr**2
        # on the wall to rounding: the ray origins first_hit checks
        p = np.where(outside[..., None], rr * p / np.linalg.norm(p, axis=-1, keepdims=True), p)
        return p

    def rays(self, origins_m: Any, vectors: Any, flux: float) -> SourceTerm:
        """A beam of finite cross-section sampled by rays (equal flux each) from ``origins_m``
        along ``vectors`` (..., 3): each ray's share lands in the first cell it hits inside
        the sphere (``entry_points``), so the beam lights its real footprint."""
        dv = np.asarray(vectors, float).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins_m, float), np.asarray(vectors).shape)
        entry = self.entry_points(o.reshape(-1, 3), dv)
        hit = self.first_hit(entry, dv)
        deposited = np.bincount(hit, minlength=self.n_cells) * (float(flux) / hit.size)
        return SourceTerm(deposited / self.areas_m2, 0.0, float(flux))

    # --- for the camera: point-sampled reflectance, visibility, several solves at once -------
    def reflectance_toward(self, u: Any, wavelength_nm: float) -> np.ndarray:
        """ρ of the wall at unit directions ``u`` (..., 3) from the centre, point-sampled (a
        cell's ρ is the area average of this over its sub-cells): a port's or patch's where
        one lies (the first listed wins), else the coating's times the other features'."""
        u = np.asarray(u, float)
        rho = np.zeros(u.shape[:-1])
        free = np.ones(u.shape[:-1], bool)
        for f in self.wall.features:
            if isinstance(f, (Port, Patch)):
                inside = f.inside(u) & free
                rho = np.where(inside, _reflectance(f.reflectance).at(wavelength_nm), rho)
                free &= ~inside
        factor = np.ones(u.shape[:-1])
        for f in self.wall.features:
            if isinstance(f, (Spot, Seam, Dust)):
                factor = factor * f.factor_at(u)
        return np.where(free, factor * self._coating.at(wavelength_nm), rho)

    def wall_visible_from(self, point_m: Any, wall_points_m: Any) -> np.ndarray:
        """Bool per wall point (..., 3): the segment from ``point_m`` (a source inside the
        sphere) to it crosses no baffle — the test ``source_term``'s direct light uses."""
        q = np.asarray(wall_points_m, float)
        vis = self._visible(np.asarray(point_m, float)[None, :], q.reshape(-1, 3), -1, -1)[0]
        return vis.reshape(q.shape[:-1])

    def arriving_many(self, terms: Sequence[SourceTerm], wavelength_nm: float) -> np.ndarray:
        """H = E + G·B of every cell (columns) for each source term (rows), from one LU that
        the twin's cache does not keep (a camera needs one per mounted object, once)."""
        rho = self.reflectance(wavelength_nm)
        a = -rho[:, None] * self.gather
        a[np.diag_indices_from(a)] += 1.0
        lu = lu_factor(a, overwrite_a=True, check_finite=False)
        e = np.stack([t.irradiance for t in terms], axis=1)
        b = lu_solve(lu, rho[:, None] * e, check_finite=False)
        return (e + self.gather @ b).T

    # --- solving ------------------------------------------------------------------------------
    def _factor(self, wavelength_nm: float) -> Any:
        key = float(wavelength_nm)
        if key not in self._lu:
            rho = self.reflectance(key)
            # every cell sees the wall, so light dies out unless nothing absorbs or leaves
            if np.all(rho >= 1.0 - 1e-9):
                raise TwinError(f"the radiosity system at {key} nm is singular: a closed "
                                f"sphere with reflectance 1 keeps its light forever; open a "
                                f"port or lower ρ")
            a = -rho[:, None] * self.gather
            a[np.diag_indices_from(a)] += 1.0
            self._lu[key] = lu_factor(a, overwrite_a=True, check_finite=False)
            while len(self._lu) > self.LU_CACHE:
                self._lu.popitem(last=False)
        self._lu.move_to_end(key)
        return self._lu[key]

    def prepare(self, wavelength_nm: float = 555.0) -> None:
        """Factorise the transfer at λ now (otherwise the first solve does)."""
        self._factor(wavelength_nm)

    def solve(self, source: PointSource | SourceTerm,
              wavelength_nm: float = 555.0) -> RadiositySolution:
        term = source if isinstance(source, SourceTerm) else self.source_term(source)
        lu = self._factor(wavelength_nm)
        rho = self.reflectance(wavelength_nm)
        b = lu_solve(lu, rho * term.irradiance, check_finite=False)
        # H = E + G·B; where ρ > 0 that is B/ρ already, so only dark cells (port centres)
        # need their row of the gathering product — the solve stays at two triangular sweeps
        lit = rho > 1e-3
        h = term.irradiance.copy()
        h[lit] = b[lit] / rho[lit]
        if not lit.all():
            h[~lit] += self.gather[~lit] @ b
        indirect = float(self.detector_weights @ b)
        return RadiositySolution(self, float(wavelength_nm), term, b, h, indirect,
                                 indirect + term.detector_direct)

    def signal(self, source: PointSource | SourceTerm, wavelength_nm: float = 555.0) -> float:
        """Detector irradiance for a source (one solve)."""
        return self.solve(source, wavelength_nm).signal

    def beam_response(self, wavelength_nm: float = 555.0) -> np.ndarray:
        """Detector signal per unit flux deposited in each cell (first reflection included),
        all cells from one transposed solve: signal = wᵀ·M⁻¹·diag(ρ)·e_k/A_k, M = I − ρG."""
        key = float(wavelength_nm)
        if key not in self._adjoint:
            y = lu_solve(self._factor(key), self.detector_weights, trans=1, check_finite=False)
            self._adjoint[key] = y * self.reflectance(key) / self.areas_m2
        return self._adjoint[key]

    def signal_spectrum(self, source: PointSource | SourceTerm,
                        wavelength_nm: Sequence[float]) -> np.ndarray:
        """The detector signal of one source at each wavelength, from each wavelength's beam
        response (signals are linear in the direct flux per cell: Σ_k r_k(λ)·E_k·A_k plus the
        direct light). A wavelength costs one LU and one transposed solve, once; the LU is
        dropped after the last few, the beam responses (n numbers each) are kept, so a spectral
        throughput for any number of lamps costs no more than for one."""
        term = source if isinstance(source, SourceTerm) else self.source_term(source)
        deposited = term.irradiance * self.areas_m2
        return np.array([float(self.beam_response(wl) @ deposited) + term.detector_direct
                         for wl in np.asarray(wavelength_nm, float).ravel()])

    def srdf(self, wavelength_nm: float = 555.0,
             origin_m: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
        """K per wall-cell direction from ``origin_m``: the response to a narrow beam towards
        that cell's centre (landing on whatever it hits first), over its mean across all
        directions (equal-area cells are equal solid angles from the centre)."""
        hit = self.first_hit(origin_m, self.mesh.centres)
        k = self.beam_response(wavelength_nm)[hit]
        return k / k.mean()

    def srdf_at(self, theta_deg: Any, phi_deg: Any, wavelength_nm: float = 555.0) -> np.ndarray:
        """K in directions (θ, φ) from the centre (the cell's value; piecewise constant)."""
        return self.srdf(wavelength_nm)[self.mesh.cell_of(theta_deg, phi_deg)]

    def responsivity(self, source: PointSource, wavelength_nm: float = 555.0) -> float:
        """Signal per unit flux of a source: what the sphere photometer reads per lumen."""
        term = self.source_term(source)
        if term.flux <= 0:
            raise TwinError("the source delivers no flux into the sphere")
        return self.solve(term, wavelength_nm).signal / term.flux

    def spatial_correction(self, dut: PointSource, standard: PointSource,
                           wavelength_nm: float = 555.0) -> float:
        """ks = (i_std/Φ_std)/(i_DUT/Φ_DUT) from simulated signals: the factor that makes
        Φ_DUT = ks·(i_DUT/i_std)·Φ_std (3.3) true in this sphere — the truth (3.5)
        approximates."""
        return self.responsivity(standard, wavelength_nm) / self.responsivity(dut,
                                                                              wavelength_nm)
