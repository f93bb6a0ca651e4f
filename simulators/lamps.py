"""Lamps of the virtual lab: tungsten standard / auxiliary / external-reference lamps and LED
devices under test.

Every lamp carries a *relative* intensity distribution (normalised to 1 lm by (2.3)) and a
*relative* spectrum (normalised to 1 lm by (2.1)); its absolute state is one luminous flux
number Φ(t), so the flux from the spectrum and the flux from the distribution are the same
number by construction.

Dynamics are first-order and analytic between events [reconstructed]: a setpoint at lab time
t0 sets the current; the warm-up state g relaxes towards 1 (lit) or 0 (dark) as
exp(−(t−t0)/τ) and the filament's thermal current towards the new current.  Nothing steps.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from spherelab.photometry import cie

from . import quadrature as quad
from .scenario import Table
from .sphere_model import AngularGrid, angle_from_deg, unit_vector

DISTRIBUTIONS = ("isotropic", "lambertian", "spot", "four_filament")
SPECTRA = ("planck", "cie", "phosphor")
LAMP_KINDS = ("standard", "auxiliary", "dut", "external", "beam")


# --- shapes ------------------------------------------------------------------------------------

def make_distribution(t: Table, grid: AngularGrid) -> np.ndarray:
    """Relative luminous intensity I(θ,φ) on the grid from a ``distribution`` table."""
    shape = t.string("shape", choices=DISTRIBUTIONS)
    axis_theta = t.number("axis_theta_deg", minimum=0.0, maximum=180.0)
    # the azimuth of a vertical axis means nothing, so it is read only for a tilted one
    vertical = axis_theta in (0.0, 180.0)
    if shape == "four_filament" and not vertical:
        raise t.error("axis_theta_deg", "four_filament needs a vertical axis (0 or 180)")
    axis_phi = 0.0 if vertical else t.number("axis_phi_deg", minimum=-360.0, maximum=360.0)
    vectors = grid.unit_vectors()
    axis = unit_vector(axis_theta, axis_phi)
    psi = np.radians(angle_from_deg(vectors, axis))  # angle from the optical axis
    # light a directional source sends backwards (scatter in its housing), fraction of peak
    back = (t.number("back_fraction", minimum=0.0, maximum=1.0)
            if shape in ("lambertian", "spot") else 0.0)
    if shape == "isotropic":
        intensity = np.ones_like(psi)
    elif shape == "lambertian":
        intensity = np.maximum(np.cos(psi), 0.0) + back
    elif shape == "spot":
        beam = t.number("beam_angle_deg", exclusive_minimum=0.0, exclusive_maximum=180.0)
        # cosⁿ with half intensity at half the beam angle
        n = math.log(0.5) / math.log(math.cos(math.radians(beam / 2.0)))
        intensity = np.where(psi < np.pi / 2, np.abs(np.cos(psi)) ** n, 0.0) + back
    else:  # four_filament: four line filaments parallel to a vertical axis (Fig. 2.2)
        modulation = t.number("modulation", 0.3, minimum=0.0, maximum=1.0)
        phase = t.number("phase_deg", 45.0)
        glow = t.number("glow", 0.15, minimum=0.0)
        th, pp = np.radians(grid.mesh[0]), np.radians(grid.mesh[1])
        # a line source's projected length ∝ sin ψ; the four filaments shade one another
        # in four azimuths, giving the four-lobed waist of Fig. 2.2 [reconstructed]
        intensity = glow + np.sin(th) * (1.0 + modulation * np.cos(4.0 * (pp - np.radians(phase))))
    shadow_deg = t.number("base_shadow_deg", minimum=0.0, maximum=180.0)
    shadow_depth = t.number("base_shadow_depth", minimum=0.0, maximum=1.0)
    t.done()
    if shadow_deg > 0 and shadow_depth > 0:
        # the lamp base/holder opposite the optical axis blocks part of the light
        from_base = np.pi - psi
        intensity = intensity * (1.0 - shadow_depth * np.exp(-((np.degrees(from_base)
                                                                 / shadow_deg) ** 2)))
    return np.maximum(intensity, 0.0)


def make_spectrum(t: Table, wavelength_nm: np.ndarray) -> np.ndarray | None:
    """Relative spectral flux of an LED (``cie`` or ``phosphor``); ``planck`` returns None
    (a tungsten spectrum follows the filament temperature)."""
    model = t.string("model", choices=SPECTRA)
    if model == "planck":
        t.done()
        return None
    if model == "cie":
        names = ("LED-B1", "LED-B2", "LED-B3", "LED-B4", "LED-B5", "LED-BH1", "LED-RGB1",
                 "LED-V1", "LED-V2")
        name = t.string("name", choices=names)
        t.done()
        # the CIE LED tables span 380–780 nm; an LED emits nothing measurable beyond, so the
        # lab's wider grid is zero-filled there [reconstructed]
        inside = (wavelength_nm >= 380.0) & (wavelength_nm <= 780.0)
        s = np.zeros_like(wavelength_nm)
        s[inside] = np.asarray(cie.led_illuminant(name, wavelength_nm[inside]), float)
    else:  # phosphor-converted white LED: blue pump + broad phosphor band [reconstructed]
        blue_nm = t.number("blue_peak_nm", 450.0, minimum=400.0, maximum=500.0)
        blue_fwhm = t.number("blue_fwhm_nm", 20.0, exclusive_minimum=0.0)
        ph_nm = t.number("phosphor_peak_nm", 560.0, minimum=480.0, maximum=700.0)
        ph_fwhm = t.number("phosphor_fwhm_nm", 110.0, exclusive_minimum=0.0)
        ratio = t.number("blue_ratio", 0.3, exclusive_minimum=0.0)
        t.done()
        k = 4.0 * math.log(2.0)
        s = ratio * np.exp(-k * ((wavelength_nm - blue_nm) / blue_fwhm) ** 2) + np.exp(
            -k * ((wavelength_nm - ph_nm) / ph_fwhm) ** 2
        )
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise t.error("model", "spectrum has negative or non-finite values")
    return s


# --- dynamics ----------------------------------------------------------------------------------

@dataclass
class LampEvent:
    """The lamp's state at its last event; everything later is analytic from here."""

    t_s: float = 0.0
    current_a: float = 0.0
    warmth: float = 0.0  # 0 cold … 1 warm (thermal equilibrium when lit)
    thermal_current_a: float = 0.0  # the current the filament is thermally at
    burn_s: float = 0.0  # lit lab seconds accumulated before t_s
    open_filament: bool = False


class Lamp:
    """Common part: distribution, spectrum normalisation, warm-up, state events."""

    kind = "lamp"
    mountable = True

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.name = name
        self.wavelength_nm = wavelength_nm
        self.grid = grid
        # the black-body equivalent of the object at the centre, as a fraction of the wall area
        self.absorption = t.number("absorption", 0.0, minimum=0.0, maximum=0.01)
        self.warmup_tau_s = t.number("warmup_tau_s", exclusive_minimum=0.0)
        self.cold_flux_ratio = t.number("cold_flux_ratio", 1.0, exclusive_minimum=0.0)
        self.description = t.string("description", "")
        rel = make_distribution(t.table("distribution"), grid)
        total = quad.angular_flux(grid.theta_deg, grid.phi_deg, rel)
        if not total > 0:
            raise t.error("distribution", "distribution emits no light; check its parameters")
        self.intensity_per_lm = rel / total  # cd per lm, (2.3) gives exactly 1
        self._lock = threading.RLock()
        self.event = LampEvent()

    # -- to be provided by subclasses
    rated_current_a: float = 0.0

    def voltage_at(self, current_a: float) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def steady_flux_lm(self, current_a: float, burn_hours: float) -> float:
        raise NotImplementedError  # pragma: no cover - abstract

    def relative_spectrum(self, current_a: float) -> np.ndarray:
        """Spectral flux per lumen (W/nm/lm) at this current: luminous_flux(...) == 1."""
        raise NotImplementedError  # pragma: no cover - abstract

    def max_current_a(self) -> float:
        return 10.0 * self.rated_current_a

    def current_at_voltage(self, voltage_v: float) -> float:
        """Invert the (monotonic) I–V curve: the current the lamp draws at ``voltage_v``."""
        if voltage_v <= 0.0:
            return 0.0
        hi = self.max_current_a()
        if self.voltage_at(hi) < voltage_v:
            return hi
        return float(brentq(lambda i: self.voltage_at(i) - voltage_v, 0.0, hi, xtol=1e-12))

    # -- analytic state
    def _relax(self, t_s: float) -> tuple[float, float, float]:
        e = self.event
        dt = max(0.0, t_s - e.t_s)
        target = 1.0 if e.current_a > 0 else 0.0
        warmth = target + (e.warmth - target) * math.exp(-dt / self.warmup_tau_s)
        th_tau = getattr(self, "filament_tau_s", None)
        if th_tau:
            thermal = e.current_a + (e.thermal_current_a - e.current_a) * math.exp(-dt / th_tau)
        else:
            thermal = e.current_a
        burn = e.burn_s + (dt if e.current_a > 0 else 0.0)
        return warmth, thermal, burn

    def warmth(self, t_s: float) -> float:
        with self._lock:
            return self._relax(t_s)[0]

    def burn_hours(self, t_s: float) -> float:
        with self._lock:
            return self.initial_burn_hours + self._relax(t_s)[2] / 3600.0

    initial_burn_hours = 0.0

    def blows_on(self, new_current_a: float, thermal_current_a: float) -> bool:
        return False

    def apply_current(self, t_s: float, current_a: float) -> bool:
        """The supply now drives ``current_a`` through the lamp (from lab time ``t_s``).
        Returns True if this step blew the filament (the lamp is then open)."""
        with self._lock:
            warmth, thermal, burn = self._relax(t_s)
            opened = self.event.open_filament
            blew = False
            if not opened and current_a > 0 and self.blows_on(current_a, thermal):
                opened = blew = True
            if opened:
                current_a = 0.0
            self.event = LampEvent(t_s, current_a, warmth, thermal, burn, opened)
            return blew

    def burn_out(self, t_s: float) -> None:
        with self._lock:
            self.apply_current(t_s, 0.0)
            self.event.open_filament = True

    def repair(self, t_s: float) -> None:
        """Fit a fresh filament (tests, operator action): closed and cold."""
        with self._lock:
            self.event = LampEvent(t_s, 0.0, 0.0, 0.0, self._relax(t_s)[2], False)

    @property
    def open_filament(self) -> bool:
        return self.event.open_filament

    def current_a(self) -> float:
        return self.event.current_a

    def flux_lm(self, t_s: float) -> float:
        """True luminous flux now: steady flux at the present current × warm-up factor."""
        with self._lock:
            e = self.event
            if e.current_a <= 0 or e.open_filament:
                return 0.0
            warmth, _, burn = self._relax(t_s)
            hours = self.initial_burn_hours + burn / 3600.0
            return self.steady_flux_lm(e.current_a, hours) * (
                1.0 + (self.cold_flux_ratio - 1.0) * (1.0 - warmth)
            )

    def spectral_flux_w_per_nm(self, t_s: float) -> np.ndarray:
        with self._lock:
            flux = self.flux_lm(t_s)
            if flux == 0.0:
                return np.zeros_like(self.wavelength_nm)
            return flux * self.spectrum_while_warming(self.event.current_a, self.warmth(t_s))

    def spectrum_while_warming(self, current_a: float, warmth: float) -> np.ndarray:
        """Relative spectrum (per lumen) at a warm-up state; the warm one by default."""
        return self.relative_spectrum(current_a)

    def intensity_cd(self, t_s: float) -> np.ndarray:
        return self.flux_lm(t_s) * self.intensity_per_lm

    # -- rated point (the truth "at its rated operating point": warm, at rated current)
    def rated_flux_lm(self, t_s: float) -> float:
        return self.steady_flux_lm(self.rated_current_a, self.burn_hours(t_s))

    def rated_spectral_flux_w_per_nm(self, t_s: float) -> np.ndarray:
        return self.rated_flux_lm(t_s) * self.relative_spectrum(self.rated_current_a)

    def describe(self) -> dict:
        return {"kind": self.kind, "rated_current_a": self.rated_current_a,
                "absorption": self.absorption}


class TungstenLamp(Lamp):
    """A tungsten-filament lamp run on DC current (standard, auxiliary, external reference).

    Φ = Φ_cert·(I/I_cert)^γ·(1 − ageing·(h − h_cert)); filament temperature
    T = T_cert·(I/I_cert)^κ sets a Planckian spectrum; hot resistance
    R(I) = R_cold + (R_cert − R_cold)·(I/I_cert)^p; cold inrush: a setpoint that raises the
    current more than ``max_step_a`` above the filament's thermal current (first-order with
    ``filament_tau_s``) blows it [reconstructed]: a ramp of steps ≤ max_step_a spaced by a few
    filament_tau_s is safe, a step from cold to the certified current is not."""

    kind = "standard"

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.certified_current_a = t.number("certified_current_a", exclusive_minimum=0.0)
        self.rated_current_a = self.certified_current_a
        self.certified_voltage_v = t.number("certified_voltage_v", exclusive_minimum=0.0)
        self.certified_flux_lm = self._certified_flux(t)
        self.certified_temperature_k = t.number("certified_temperature_k", 2856.0,
                                                minimum=1500.0, maximum=3600.0)
        self.polarity = t.string("polarity", "+", choices=("+", "-"))
        self.gamma = t.number("flux_exponent", 5.8, exclusive_minimum=0.0)
        self.temperature_exponent = t.number("temperature_exponent", 0.4, minimum=0.0)
        self.cold_resistance_ratio = t.number("cold_resistance_ratio", 0.08,
                                              exclusive_minimum=0.0, exclusive_maximum=1.0)
        self.resistance_exponent = t.number("resistance_exponent", 0.72,
                                            exclusive_minimum=0.0)
        self.filament_tau_s = t.number("filament_tau_s", 1.0, exclusive_minimum=0.0)
        self.max_step_a = t.number("max_step_a", exclusive_minimum=0.0)
        self.ageing_per_hour = t.number("ageing_per_hour", 0.0, minimum=0.0, maximum=0.01)
        self.certified_burn_hours = t.number("certified_burn_hours", 0.0, minimum=0.0)
        self.initial_burn_hours = t.number("burn_hours", self.certified_burn_hours, minimum=0.0)
        self.max_burn_hours = t.number("max_burn_hours", 50.0, exclusive_minimum=0.0)
        super().__init__(name, t, wavelength_nm, grid)
        self._r_cert = self.certified_voltage_v / self.certified_current_a
        self._r_cold = self.cold_resistance_ratio * self._r_cert
        self._spectrum_cache: tuple[float, np.ndarray] | None = None

    def _certified_flux(self, t: Table) -> float:
        return t.number("certified_flux_lm", exclusive_minimum=0.0)

    def max_current_a(self) -> float:
        return 3.0 * self.certified_current_a

    def voltage_at(self, current_a: float) -> float:
        x = max(current_a, 0.0) / self.certified_current_a
        return current_a * (self._r_cold + (self._r_cert - self._r_cold)
                            * x**self.resistance_exponent)

    def temperature_k(self, current_a: float) -> float:
        return self.certified_temperature_k * (current_a / self.certified_current_a) ** (
            self.temperature_exponent)

    def steady_flux_lm(self, current_a: float, burn_hours: float) -> float:
        ageing = max(0.0, 1.0 - self.ageing_per_hour * (burn_hours - self.certified_burn_hours))
        return self.certified_flux_lm * (current_a / self.certified_current_a) ** self.gamma * (
            ageing)

    def relative_spectrum(self, current_a: float) -> np.ndarray:
        cache = self._spectrum_cache
        if cache is not None and cache[0] == current_a:
            return cache[1]
        s = np.asarray(cie.planck(self.wavelength_nm, self.temperature_k(current_a)), float)
        s = s / quad.luminous_flux(self.wavelength_nm, s)
        self._spectrum_cache = (current_a, s)
        return s

    def blows_on(self, new_current_a: float, thermal_current_a: float) -> bool:
        # a filament does not tell 0.30000000000000004 − 0.2 from 0.1: a step of exactly
        # max_step_a (to rounding) is safe, as the scenario says
        return new_current_a - thermal_current_a > self.max_step_a * (1 + 1e-9) + 1e-12

    def safe_ramp_step_a(self, dwell_s: float) -> float:
        """The largest step of a staircase ramp with ``dwell_s`` between steps that never
        blows the filament, however long the ramp: in the staircase's steady state the lag
        before a step is s·e^(−Δt/τ)/(1 − e^(−Δt/τ)), so the jump is s/(1 − e^(−Δt/τ)) and
        must not exceed max_step_a.  (A lamp controller's ramp limit can be checked against
        this.)"""
        if not dwell_s > 0:
            raise ValueError(f"dwell_s must be > 0 lab seconds, got {dwell_s!r}")
        return self.max_step_a * -math.expm1(-dwell_s / self.filament_tau_s)

    def describe(self) -> dict:
        return {
            **super().describe(),
            "certified_current_a": self.certified_current_a,
            "certified_voltage_v": self.certified_voltage_v,
            "certified_flux_lm": self.certified_flux_lm,
            "certified_temperature_k": self.certified_temperature_k,
            "polarity": self.polarity,
            "certified_burn_hours": self.certified_burn_hours,
            "max_burn_hours": self.max_burn_hours,
            "max_step_a": self.max_step_a,
            "filament_tau_s": self.filament_tau_s,
        }


class AuxiliaryLamp(TungstenLamp):
    """The auxiliary lamp in its port at (``port_theta_deg``, ``port_phi_deg``), ``inset_m``
    inside the wall, behind the sphere's baffle for it: a point source in the twin like any
    other, whose light reaches the detector only after the wall and the baffle reflect it, so
    its signal follows the mounted object's absorption (3.9)."""

    kind = "auxiliary"
    mountable = False

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.port_theta_deg = t.number("port_theta_deg", 90.0, minimum=0.0, maximum=180.0)
        self.port_phi_deg = t.number("port_phi_deg", 0.0, minimum=-360.0, maximum=360.0)
        self.inset_m = t.number("inset_m", exclusive_minimum=0.0)
        super().__init__(name, t, wavelength_nm, grid)


class ExternalReferenceSource(TungstenLamp):
    """The external reference source of the absolute method (3.10)–(3.13): a tungsten lamp
    whose beam passes a precision aperture of area A into the sphere and first hits the wall
    at (θext, φext).  At its rated current the mean illuminance over the aperture is
    ``illuminance_lx``, so the flux entering is Ev·A (3.10).  ``ka`` is the ratio of mean to
    centre illuminance (the standard photometer at the aperture centre reads Ev/ka), ``beta``
    the correction for the oblique first hit (the sphere responds to the beam by 1/β: the
    coating's departure from Lambert's law at oblique incidence, which the twin's Lambertian
    wall does not model, applied as this factor) [reconstructed].  The standard photometer is
    the lab's ``[reference_photometer]`` head (``lab.IlluminanceHead``), with its own s_rel."""

    kind = "external"
    mountable = False

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.first_hit_theta_deg = t.number("first_hit_theta_deg", 90.0, minimum=0.0,
                                            maximum=180.0)
        self.first_hit_phi_deg = t.number("first_hit_phi_deg", 315.0)
        # the port the beam enters by: the twin traces it from there to the wall it first hits
        self.port_theta_deg = t.number("port_theta_deg", 90.0, minimum=0.0, maximum=180.0)
        self.port_phi_deg = t.number("port_phi_deg", 225.0, minimum=-360.0, maximum=360.0)
        # the beam's geometry: the lamp's distance behind the precision aperture and its
        # emitting radius (0: a point) set the divergence, so the spot the beam lights on the
        # far wall (K_ext of (3.12) is the SRDF over it); the lab's record states the distance
        # with ``source_distance_u_m``
        self.source_distance_m = t.number("source_distance_m", 1.0, exclusive_minimum=0.0)
        self.source_distance_u_m = t.number("source_distance_u_m", 0.0, minimum=0.0)
        self.source_radius_m = t.number("source_radius_m", 0.0, minimum=0.0)
        self.ka = t.number("ka", 1.0, exclusive_minimum=0.0)
        self.beta = t.number("beta", 1.0, exclusive_minimum=0.0)
        # the standard uncertainties the lab's records state: the aperture's area from its
        # calibration certificate, ka and β from the lab's characterisation of the set-up
        self.aperture_area_u_m2 = t.number("aperture_area_u_m2", 0.0, minimum=0.0)
        self.ka_u = t.number("ka_u", 0.0, minimum=0.0)
        self.beta_u = t.number("beta_u", 0.0, minimum=0.0)
        super().__init__(name, t, wavelength_nm, grid)

    def _certified_flux(self, t: Table) -> float:
        self.illuminance_lx = t.number("illuminance_lx", exclusive_minimum=0.0)
        self.aperture_area_m2 = t.number("aperture_area_m2", exclusive_minimum=0.0)
        return self.illuminance_lx * self.aperture_area_m2  # (3.10)

    @property
    def aperture_radius_m(self) -> float:
        """The precision aperture's radius (a circle of its area)."""
        return math.sqrt(self.aperture_area_m2 / math.pi)


class BeamLamp(TungstenLamp):
    """A spot-type source for the SRDF scan (§3.2): a tungsten lamp with a collimating
    reflector, mounted at the sphere centre on the rotation stage, so its narrow beam hits the
    wall where the stage points it.  Its intensity distribution is a rotationally symmetric
    Gaussian of 1/e half-width ``beam_radius_deg`` about the direction the lab gives
    (:meth:`intensity_towards`); ``[distribution]`` is its resting direction (stage at home)."""

    kind = "beam"

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.beam_radius_deg = t.number("beam_radius_deg", 0.5, exclusive_minimum=0.0,
                                        maximum=20.0)
        super().__init__(name, t, wavelength_nm, grid)
        self._vectors = grid.unit_vectors()

    def footprint(self, theta_deg: float, phi_deg: float) -> tuple[slice, np.ndarray]:
        """The beam's wall footprint with its axis at (θ, φ): the grid rows it reaches and
        the weight I·sinθ of each grid point in them (the solid angle the grid point stands
        for), for responsivity averages ∫K·I dΩ / ∫I dΩ over a few rows instead of the
        whole sphere."""
        th = self.grid.theta_deg
        reach = 5.0 * self.beam_radius_deg
        lo = int(np.searchsorted(th, theta_deg - reach, side="left"))
        hi = int(np.searchsorted(th, theta_deg + reach, side="right"))
        rows = slice(max(lo - 1, 0), min(hi + 1, th.size))
        psi = angle_from_deg(self._vectors[rows], unit_vector(theta_deg, phi_deg))
        # each grid point's solid angle: its θ band (half a step either side, clipped at the
        # poles) times its φ step; a closed φ grid's 360° column repeats 0° and weighs nothing
        t = np.radians(th[rows])
        half = np.radians(0.5 * float(np.diff(th).mean()))
        band = np.cos(np.clip(t - half, 0.0, np.pi)) - np.cos(np.clip(t + half, 0.0, np.pi))
        phi = self.grid.phi_deg
        dphi = np.gradient(phi)
        if math.isclose(phi[-1] - phi[0], 360.0):
            dphi = dphi.copy()
            dphi[-1] = 0.0
        w = np.exp(-((psi / self.beam_radius_deg) ** 2)) * band[:, None] * dphi[None, :]
        return rows, w

    def intensity_towards(self, theta_deg: float, phi_deg: float) -> np.ndarray:
        """Relative intensity on the grid with the beam axis at (θ, φ), 1 lm by (2.3)."""
        psi = angle_from_deg(self._vectors, unit_vector(theta_deg, phi_deg))
        rel = np.exp(-((psi / self.beam_radius_deg) ** 2))
        total = quad.angular_flux(self.grid.theta_deg, self.grid.phi_deg, rel)
        return rel / total


class LedLamp(Lamp):
    """An LED device under test: diode + series resistance I–V, Φ ∝ (I/I_rated)^δ (droop),
    a fixed relative spectrum, and a thermal warm-up in which flux falls from
    ``cold_flux_ratio``·Φ towards Φ with time constant ``warmup_tau_s`` (junction heating)."""

    kind = "dut"

    def __init__(self, name: str, t: Table, wavelength_nm: np.ndarray,
                 grid: AngularGrid) -> None:
        self.rated_current_a = t.number("rated_current_a", exclusive_minimum=0.0)
        self.rated_voltage_v = t.number("rated_voltage_v", exclusive_minimum=0.0)
        self.rated_flux_lm_value = t.number("rated_flux_lm", exclusive_minimum=0.0)
        self.series_resistance_ohm = t.number("series_resistance_ohm", 0.0, minimum=0.0)
        self.diode_voltage_scale_v = t.number("diode_voltage_scale_v", exclusive_minimum=0.0)
        self.droop_exponent = t.number("droop_exponent", 0.9, exclusive_minimum=0.0)
        v_diode = self.rated_voltage_v - self.rated_current_a * self.series_resistance_ohm
        if v_diode <= 0:
            raise t.error("series_resistance_ohm",
                          "leaves no diode voltage at the rated point; lower it below "
                          "rated_voltage_v / rated_current_a")
        self._i_sat = self.rated_current_a / math.expm1(v_diode / self.diode_voltage_scale_v)
        spectrum = make_spectrum(t.table("spectrum"), wavelength_nm)
        if spectrum is None:
            raise t.error("spectrum", "an LED needs model = \"cie\" or \"phosphor\"")
        self._spectrum = spectrum / quad.luminous_flux(wavelength_nm, spectrum)
        # a cold junction emits at shorter wavelengths; warming red-shifts the whole spectrum
        # by warmup_shift_nm (≈ 0.05 nm/K × the junction's rise) [reconstructed]
        self.warmup_shift_nm = t.number("warmup_shift_nm", minimum=0.0, maximum=30.0)
        self._shift_cache: tuple[float, np.ndarray] | None = None
        super().__init__(name, t, wavelength_nm, grid)

    def voltage_at(self, current_a: float) -> float:
        i = max(current_a, 0.0)
        return self.diode_voltage_scale_v * math.log1p(i / self._i_sat) + (
            i * self.series_resistance_ohm)

    def max_current_a(self) -> float:
        return 5.0 * self.rated_current_a

    def steady_flux_lm(self, current_a: float, burn_hours: float) -> float:
        return self.rated_flux_lm_value * (current_a / self.rated_current_a) ** self.droop_exponent

    def relative_spectrum(self, current_a: float) -> np.ndarray:
        return self._spectrum

    def spectrum_while_warming(self, current_a: float, warmth: float) -> np.ndarray:
        shift = self.warmup_shift_nm * (1.0 - warmth)
        if shift < 1e-9:
            return self._spectrum
        cache = self._shift_cache
        if cache is not None and cache[0] == shift:
            return cache[1]
        wl = self.wavelength_nm
        s = np.interp(wl + shift, wl, self._spectrum, left=0.0, right=0.0)  # s(λ + δ): blue
        s = s / quad.luminous_flux(wl, s)  # still one lumen: (2.1) and (2.3) stay equal
        self._shift_cache = (shift, s)
        return s

    def describe(self) -> dict:
        return {**super().describe(), "rated_voltage_v": self.rated_voltage_v,
                "rated_flux_lm": self.rated_flux_lm_value}


_CLASSES = {
    "standard": TungstenLamp,
    "auxiliary": AuxiliaryLamp,
    "external": ExternalReferenceSource,
    "dut": LedLamp,
    "beam": BeamLamp,
}


def lamp_from_table(name: str, t: Table, wavelength_nm: np.ndarray, grid: AngularGrid) -> Lamp:
    kind = t.string("kind", choices=LAMP_KINDS)
    lamp = _CLASSES[kind](name, t, wavelength_nm, grid)
    t.done()
    return lamp
