"""The sphere of the virtual lab: the radiosity twin built from the scenario's wall, and the
signal of any source in it at any wavelength and with any object mounted.

Coordinates follow docs/method.md: θ = 0° top … 180° bottom, φ = 0° towards the auxiliary port.
The (θ, φ) record grid includes both φ = 0° and φ = 360° (the analysis integrates θ over
0–180° and φ over 0–360°); the twin's wall is periodic in φ so both columns agree.

The physics is ``radiosity.SphereTwin``'s: a meshed wall with the scenario's ports, seams,
spots, dust and baffles, inter-reflections solved by radiosity, the photometer head in its port
with its field of view. The SRDF, the spectral throughput and every correction factor are
consequences of it (``truth.py``); nothing here uses the analysis' equations.

**One spectral variable.** Every reflectance in the scenario's sphere is the coating's ρc(λ)
times a neutral factor (a seam, a stain, a baffle painted with the coating, a port's contents:
factor 0), so the radiosity system depends on λ only through ρc(λ). A mounted object absorbs a
fraction ``a`` of the light every wall cell sends across the sphere (below); that scales every
cell's effective reflectance by s = 1 − a. The twin is therefore solved on one scalar,
x = s·ρc, at a few Chebyshev nodes spanning every x the lab can meet, and a source's response
is interpolated between them: 1/response is a smooth function of x (for an ideal sphere it is
exactly linear in 1/x), so six nodes reproduce a direct solve to ~1e-9 (tests).

**Self-absorption.** A mounted object (lamp, holder, DUT) is a small black body at the centre
whose absorption the scenario gives as ``absorption`` = a, the wall area of perfect absorber
it is equivalent to, as a fraction of the wall. A convex body of surface S at the centre
intercepts S/4 / (πR²) of a wall cell's emission (Cauchy: its mean projected area is S/4);
with S = a·4πR² that is a, the same for every wall cell. Radiosity with every cell's emission
scaled by s = 1 − a on its way is radiosity with reflectances s·ρ and exitance B/s, so
signal(object) = response(s·ρc)/s [reconstructed: the body's own reflection and its shadowing
of the detector's view, both of order a against the multiplier's a/(1 − ρ), are neglected; a
baffle cell is treated like a wall cell].
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from . import quadrature as quad
from .radiosity import (
    Baffle,
    Detector,
    Dust,
    IntensityTable,
    PointSource,
    Port,
    Reflectance,
    Seam,
    SourceTerm,
    SphereTwin,
    Spot,
    Wall,
    aperture_beam_rays,
)
from .scenario import Table
from .wall_mesh import WallMesh, directions

WALL_SHAPES = ("port", "spot", "seam", "dust")
MAX_ABSORPTION = 0.01  # the widest object absorption the twin's reflectance nodes span


@dataclass(frozen=True)
class AngularGrid:
    theta_deg: np.ndarray  # (n_theta,)
    phi_deg: np.ndarray  # (n_phi,)

    @classmethod
    def regular(cls, step_deg: float) -> AngularGrid:
        n_t = round(180.0 / step_deg) + 1
        n_p = round(360.0 / step_deg) + 1
        return cls(np.linspace(0.0, 180.0, n_t), np.linspace(0.0, 360.0, n_p))

    @property
    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        return np.meshgrid(self.theta_deg, self.phi_deg, indexing="ij")

    def unit_vectors(self) -> np.ndarray:
        th, pp = np.radians(self.mesh[0]), np.radians(self.mesh[1])
        return np.stack([np.sin(th) * np.cos(pp), np.sin(th) * np.sin(pp), np.cos(th)], axis=-1)


def unit_vector(theta_deg: float, phi_deg: float) -> np.ndarray:
    th, pp = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(th) * np.cos(pp), np.sin(th) * np.sin(pp), np.cos(th)])


def angle_from_deg(grid_vectors: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Great-circle angle (deg) between every grid direction and ``axis``."""
    return np.degrees(np.arccos(np.clip(grid_vectors @ axis, -1.0, 1.0)))


@dataclass(frozen=True)
class Shadow:
    """A wall region the centre's direct light cannot reach: behind a baffle (the detector and
    auxiliary ports), under the lamp holder.  A hard-edged cap of ``radius_deg`` around
    (θ, φ) [reconstructed]; only inter-reflected light lights it, which is what the fisheye
    method uses to estimate the indirect level."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float




@dataclass(frozen=True)
class SphereConfig:
    """Everything the twin's geometry is built from (hashable: one build per geometry)."""

    radius_m: float
    mesh_cells: int
    subcells: int
    baffle_rings: int
    wall: tuple[Any, ...]  # radiosity features, every reflectance a factor of the coating
    baffles: tuple[tuple[str, float, float, float, float, float], ...]  # name θ φ d r factor
    detector: tuple[float, float, float]  # θ, φ, field-of-view half-angle
    x_range: tuple[float, float]
    nodes: int


class _Built:
    """The twin of one geometry and its beam responses at the reflectance nodes."""

    def __init__(self, c: SphereConfig) -> None:
        unit = Reflectance.spectral([0.0, 1.0], [0.0, 1.0])  # ρ(x) = x: x is the variable
        baffles = [Baffle.facing(name, th, ph, d, r,
                                 Reflectance.spectral([0.0, 1.0], [0.0, f]))
                   for name, th, ph, d, r, f in c.baffles]
        self.twin = SphereTwin(WallMesh.equal_area(c.mesh_cells, c.radius_m),
                               Wall(unit, c.wall), Detector(*c.detector), baffles=baffles,
                               subcells=c.subcells, baffle_rings=c.baffle_rings)
        lo, hi = c.x_range
        k = np.arange(c.nodes)
        self.t_nodes = np.cos(np.pi * (k + 0.5) / c.nodes)  # Chebyshev nodes on [−1, 1]
        self.x_lo, self.x_hi = lo, hi
        self.x_nodes = lo + (hi - lo) * (self.t_nodes + 1.0) / 2.0
        self.responses = np.stack([self.twin.beam_response(float(x)) for x in self.x_nodes])
        self.twin._lu.clear()  # the beam responses are all the lab needs: free the LUs
        self.sources: dict[Any, Response] = {}  # responses of sources met so far

    def t_of(self, x: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(x, float) - self.x_lo) / (self.x_hi - self.x_lo) - 1.0


_BUILT: dict[SphereConfig, _Built] = {}


def _built(c: SphereConfig) -> _Built:
    if c not in _BUILT:
        _BUILT[c] = _Built(c)
    return _BUILT[c]


@dataclass(frozen=True)
class Response:
    """A source's detector signal as a function of x = s·ρc: Chebyshev coefficients of
    1/(signal per unit source flux) through the nodes, plus its direct light on the head."""

    coefficients: np.ndarray
    direct_per_flux: float
    built: _Built

    def per_flux(self, x: Any) -> np.ndarray:
        t = self.built.t_of(x)
        return 1.0 / np.polynomial.chebyshev.chebval(t, self.coefficients)


class SphereModel:
    """The scenario's sphere: the twin, the coating ρc(λ), the record grid, the shadows."""

    def __init__(self, *, config: SphereConfig, wavelength_nm: np.ndarray,
                 coating: np.ndarray, reference_wavelength_nm: float, grid: AngularGrid,
                 features: list[dict[str, Any]], shadows: list[Shadow] | None = None) -> None:
        self.config = config
        self.shadows = list(shadows or [])
        self.radius_m = config.radius_m
        self.wavelength_nm = wavelength_nm
        self.reflectance = coating  # the coating's ρc(λ) on the lab's grid
        self.reference_wavelength_nm = reference_wavelength_nm
        self.reflectance_ref = float(np.interp(reference_wavelength_nm, wavelength_nm, coating))
        self.grid = grid
        self.features = features  # what the scenario put on the wall: name, shape, numbers
        self.feature_names = [f["name"] for f in features]
        self._built = _built(config)
        self.twin = self._built.twin
        self.port_fraction = self.twin.port_fraction
        self._interp: RegularGridInterpolator | None = None
        self._responses: dict[Any, Response] = {}
        # the SRDF as §3.2 measures it: a narrow beam from the centre towards each direction,
        # the detector's signal per watt, over its mean across directions; empty sphere, λ_ref
        beam = self._node_interpolated_beam(self.reflectance_ref)
        mean = float(np.mean(beam[self.twin.first_hit((0.0, 0.0, 0.0), self.twin.mesh.centres)]))
        self.beam_mean_ref = mean  # mean beam response over directions (K's normaliser)
        hit = self.twin.first_hit((0.0, 0.0, 0.0), grid.unit_vectors())
        self.srdf = beam[hit] / mean
        if abs(grid.phi_deg[-1] - grid.phi_deg[0] - 360.0) < 1e-9:
            self.srdf[:, -1] = self.srdf[:, 0]  # one direction: the same cell, whatever rounding
        # the spectral throughput of the empty sphere for a lamp at its centre, relative to
        # λ_ref (what a spectroradiometer on the sphere measures with a standard lamp)
        iso = self.lamp_response(np.ones(grid.mesh[0].shape))
        self.t_rel = self.signal_per_flux(iso, 0.0) / self.signal_per_flux(
            iso, 0.0, wavelength_nm=np.array([reference_wavelength_nm]))[0]
        self.isotropic = iso
        self.isotropic_ref = float(self.signal_per_flux(
            iso, 0.0, wavelength_nm=np.array([reference_wavelength_nm]))[0])
        # the camera's stand-in for the inter-reflected level until it renders the twin's
        # radiance: the wall irradiance E_ind = Φ·M/(4πR²) whose exitance ρ·E_ind gives the
        # head its signal for an isotropic lamp at the centre (its view taken as complete)
        self.multiplier_ref = (self.isotropic_ref * 4.0 * np.pi * self.radius_m**2
                               / self.reflectance_ref)

    # --- construction from the scenario ------------------------------------------------------
    @classmethod
    def from_table(cls, t: Table, wavelength_nm: np.ndarray) -> SphereModel:
        radius_m = t.number("radius_m", exclusive_minimum=0.0)
        step = t.number("angular_step_deg", 1.0, exclusive_minimum=0.0, maximum=15.0)
        if abs(180.0 / step - round(180.0 / step)) > 1e-9:
            raise t.error("angular_step_deg", f"must divide 180 evenly, got {step}")
        ref_nm = t.number("reference_wavelength_nm", 555.0, minimum=float(wavelength_nm[0]),
                          maximum=float(wavelength_nm[-1]))
        cells = int(t.number("mesh_cells", 1200, minimum=100, maximum=6000))
        subcells = int(t.number("subcells", 4, minimum=1, maximum=8))
        baffle_rings = int(t.number("baffle_rings", 6, minimum=1, maximum=12))
        nodes = int(t.number("reflectance_nodes", 6, minimum=3, maximum=12))
        r = t.table("reflectance")
        peak = r.number("peak", exclusive_minimum=0.0, exclusive_maximum=1.0)
        drop = r.number("blue_drop", 0.0, minimum=0.0, exclusive_maximum=peak)
        scale = r.number("blue_scale_nm", 40.0, exclusive_minimum=0.0)
        r.done()
        # BaSO4-like: flat in the visible, falling towards the UV [reconstructed]
        rho = peak - drop * np.exp(-(wavelength_nm - wavelength_nm[0]) / scale)
        wall: list[Any] = []
        names: list[dict[str, Any]] = []
        for ft in t.tables("wall", []):
            shape = ft.string("shape", choices=WALL_SHAPES)
            name = ft.string("name")
            if shape == "port":
                wall.append(Port(name, ft.number("theta_deg", minimum=0.0, maximum=180.0),
                                 ft.number("phi_deg", minimum=-360.0, maximum=360.0),
                                 ft.number("radius_deg", exclusive_minimum=0.0, maximum=45.0),
                                 0.0))
            elif shape == "spot":
                wall.append(Spot(name, ft.number("theta_deg", minimum=0.0, maximum=180.0),
                                 ft.number("phi_deg", minimum=-360.0, maximum=360.0),
                                 ft.number("radius_deg", exclusive_minimum=0.0, maximum=90.0),
                                 ft.number("factor", minimum=0.0)))
            elif shape == "seam":
                wall.append(Seam(name, ft.number("half_width_deg", exclusive_minimum=0.0,
                                                 maximum=10.0),
                                 ft.number("factor", minimum=0.0),
                                 ft.number("pole_theta_deg", 90.0, minimum=0.0, maximum=180.0),
                                 ft.number("pole_phi_deg", 0.0, minimum=-360.0, maximum=360.0)))
            else:
                wall.append(Dust(name, ft.number("depth", minimum=0.0, maximum=1.0)))
            ft.done()
            names.append({"shape": shape, **{k: v for k, v in vars(wall[-1]).items()
                                            if k != "reflectance"}})
        baffles = []
        for bt in t.tables("baffles", []):
            name = bt.string("name")
            baffles.append((name, bt.number("theta_deg", minimum=0.0, maximum=180.0),
                            bt.number("phi_deg", minimum=-360.0, maximum=360.0),
                            bt.number("distance_m", exclusive_minimum=0.0,
                                      exclusive_maximum=radius_m),
                            bt.number("radius_m", exclusive_minimum=0.0,
                                      exclusive_maximum=radius_m),
                            bt.number("factor", minimum=0.0, maximum=1.0)))
            bt.done()
            names.append(dict(zip(("name", "theta_deg", "phi_deg", "distance_m", "radius_m",
                                   "factor"), baffles[-1], strict=True), shape="baffle"))
        dt = t.table("detector")
        detector = (dt.number("theta_deg", minimum=0.0, maximum=180.0),
                    dt.number("phi_deg", minimum=-360.0, maximum=360.0),
                    dt.number("fov_half_angle_deg", 85.0, exclusive_minimum=0.0, maximum=90.0))
        dt.done()
        shadows = []
        for st in t.tables("shadows"):
            shadows.append(Shadow(
                name=st.string("name"),
                theta_deg=st.number("theta_deg", minimum=0.0, maximum=180.0),
                phi_deg=st.number("phi_deg", minimum=-360.0, maximum=360.0),
                radius_deg=st.number("radius_deg", exclusive_minimum=0.0, maximum=90.0),
            ))
            st.done()
        where = t.where("wall")
        t.done()
        x_range = (float(rho.min()) * (1.0 - MAX_ABSORPTION) * 0.999, float(rho.max()) * 1.001)
        config = SphereConfig(radius_m, cells, subcells, baffle_rings, tuple(wall),
                              tuple(baffles), detector, x_range, nodes)
        try:
            return cls(config=config, wavelength_nm=wavelength_nm, coating=rho,
                       reference_wavelength_nm=ref_nm, grid=AngularGrid.regular(step),
                       features=names, shadows=shadows)
        except ValueError as exc:  # the twin's own errors say what is wrong with the wall
            raise t.error("wall", f"{exc} ({where})") from exc

    # --- the twin's responses ----------------------------------------------------------------
    def _node_interpolated_beam(self, x: float) -> np.ndarray:
        """Beam response of every cell at x, interpolated through the nodes (per cell)."""
        b = self._built
        coef = np.polynomial.chebyshev.chebfit(b.t_nodes, 1.0 / b.responses, b.t_nodes.size - 1)
        return 1.0 / np.polynomial.chebyshev.chebval(float(b.t_of(x)), coef)

    def response(self, key: Any, source: PointSource | SourceTerm) -> Response:
        """The response of a source (cached under ``key``): its direct irradiance per cell
        from the twin's source term, weighted by the beam responses at each node."""
        if key not in self._responses:
            term = source if isinstance(source, SourceTerm) else self.twin.source_term(source)
            if not term.flux > 0:
                raise ValueError(f"source {key!r} delivers no flux into the sphere")
            b = self._built
            per_flux = b.responses @ (term.irradiance * self.twin.areas_m2) / term.flux
            coef = np.polynomial.chebyshev.chebfit(b.t_nodes, 1.0 / per_flux,
                                                   b.t_nodes.size - 1)
            self._responses[key] = Response(coef, term.detector_direct / term.flux, b)
        return self._responses[key]

    def lamp_response(self, intensity_per_lm: np.ndarray,
                      position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Response:
        """A point source with this distribution (on the record grid) at ``position_m``;
        cached per geometry, so a second lab of the same scenario reuses it."""
        g = self.grid
        key = ("lamp", hashlib.sha1(np.ascontiguousarray(intensity_per_lm)).hexdigest(),
               g.theta_deg.size, g.phi_deg.size, tuple(float(v) for v in position_m))
        if key not in self._built.sources:
            source = PointSource(IntensityTable(g.theta_deg, g.phi_deg, intensity_per_lm),
                                 position_m)
            self._built.sources[key] = self.response(key, source)
        return self._built.sources[key]

    def beam_response(self, origin_m: Any, towards_m: Any) -> Response:
        """A narrow beam entering at ``origin_m`` (a port on the wall) aimed at ``towards_m``:
        its flux lands in the first cell it meets."""
        o = np.asarray(origin_m, float)
        key = ("beam", tuple(o.tolist()), tuple(np.asarray(towards_m, float).tolist()))
        if key not in self._built.sources:
            self._built.sources[key] = self.response(
                key, self.twin.beam(o, np.asarray(towards_m, float) - o, 1.0))
        return self._built.sources[key]

    def aperture_beam_response(self, entry_m: Any, towards_m: Any, aperture_radius_m: float,
                               source_distance_m: float, source_radius_m: float = 0.0
                               ) -> Response:
        """The external source's beam through its precision aperture (centred at ``entry_m``,
        the port; the lamp ``source_distance_m`` behind it) aimed at ``towards_m``: its flux
        spread over the cells its footprint covers (``radiosity.aperture_beam_rays``)."""
        o = np.asarray(entry_m, float)
        t = np.asarray(towards_m, float)
        key = ("aperture beam", tuple(o.tolist()), tuple(t.tolist()), float(aperture_radius_m),
               float(source_distance_m), float(source_radius_m))
        if key not in self._built.sources:
            self._built.sources[key] = self.response(key, self.aperture_beam_term(
                o, t, aperture_radius_m, source_distance_m, source_radius_m))
        return self._built.sources[key]

    def aperture_beam_term(self, entry_m: Any, towards_m: Any, aperture_radius_m: float,
                           source_distance_m: float, source_radius_m: float = 0.0,
                           flux: float = 1.0) -> SourceTerm:
        """The source term of ``aperture_beam_response`` (``flux`` deposited in all)."""
        origins, vectors = aperture_beam_rays(entry_m, towards_m, aperture_radius_m,
                                              source_distance_m, source_radius_m)
        return self.twin.rays(origins, vectors, flux)

    def signal_per_flux(self, response: Response, absorption: float, *,
                        wavelength_nm: np.ndarray | None = None) -> np.ndarray:
        """Detector irradiance per unit source flux at each wavelength (default: the lab's
        grid) with an object of ``absorption`` mounted: response(s·ρc(λ))/s + direct."""
        if not 0.0 <= absorption <= MAX_ABSORPTION:
            raise ValueError(f"an object's absorption must lie in [0, {MAX_ABSORPTION}], "
                             f"got {absorption}")
        wl = self.wavelength_nm if wavelength_nm is None else np.asarray(wavelength_nm, float)
        s = 1.0 - absorption
        rho = np.interp(wl, self.wavelength_nm, self.reflectance)
        return response.per_flux(s * rho) / s + response.direct_per_flux

    def wall_point(self, theta_deg: float, phi_deg: float, inset_m: float = 0.0) -> np.ndarray:
        return (self.radius_m - inset_m) * directions(theta_deg, phi_deg)

    # --- derived quantities ------------------------------------------------------------------
    def object_factor(self, absorption: float) -> float:
        """How an object of ``absorption`` scales the signal of a lamp at the centre (λ_ref):
        the camera's indirect level uses it."""
        ref = np.array([self.reference_wavelength_nm])
        return float(self.signal_per_flux(self.isotropic, absorption, wavelength_nm=ref)[0]
                     / self.signal_per_flux(self.isotropic, 0.0, wavelength_nm=ref)[0])

    def srdf_at(self, theta_deg: float, phi_deg: float) -> float:
        """K at an arbitrary direction from the centre: the twin's, at the cell (or baffle
        cell) a beam in that direction first hits."""
        hit = self.twin.first_hit((0.0, 0.0, 0.0), directions(theta_deg, phi_deg)[None, :])
        beam = self._node_interpolated_beam(self.reflectance_ref)
        return float(beam[hit[0]] / self.beam_mean_ref)

    def reflectance_map(self, theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
        """Photopic wall reflectance at wall points seen from the centre, for the camera
        [reconstructed]: ρ(λ_ref)·K(θ,φ), the SRDF read as a reflectance map."""
        return self.reflectance_ref * self.srdf_map(theta_deg, phi_deg)

    def direct_light_mask(self, theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
        """1 where direct light from the centre reaches the wall, 0 in a shadow."""
        th, pp = np.broadcast_arrays(np.radians(np.asarray(theta_deg, float)),
                                     np.radians(np.asarray(phi_deg, float)))
        v = np.stack([np.sin(th) * np.cos(pp), np.sin(th) * np.sin(pp), np.cos(th)], axis=-1)
        lit = np.ones(th.shape)
        for sh in self.shadows:
            ang = angle_from_deg(v, unit_vector(sh.theta_deg, sh.phi_deg))
            lit = np.where(ang < sh.radius_deg, 0.0, lit)
        return lit

    def srdf_map(self, theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
        """K at arbitrary directions (arrays; bilinear on the record grid, φ modulo 360°)."""
        th, pp = np.broadcast_arrays(np.asarray(theta_deg, float),
                                     np.asarray(phi_deg, float) % 360.0)
        if self._interp is None:
            self._interp = RegularGridInterpolator((self.grid.theta_deg, self.grid.phi_deg),
                                                   self.srdf)
        pts = np.stack([np.clip(th.ravel(), 0.0, 180.0), pp.ravel()], axis=-1)
        return self._interp(pts).reshape(th.shape)


def isotropic_flux(grid: AngularGrid, intensity: np.ndarray) -> float:
    """∫I dΩ on the record grid by the lab's own trapezoids."""
    return quad.angular_flux(grid.theta_deg, grid.phi_deg, intensity)


__all__ = ["MAX_ABSORPTION", "AngularGrid", "Response", "Shadow", "SphereConfig",
           "SphereModel", "isotropic_flux"]
