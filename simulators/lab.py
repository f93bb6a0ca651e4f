"""The virtual sphere lab: one physics state behind every instrument simulator.

Implements :class:`lab_api.LabPort`.  State changes only at events (a supply setpoint, a
mount, a burnout); between events every quantity is an analytic function of lab time, so an
instrument asking for a value just gets the model evaluated at ``clock.now()``.

Photometer signal: the radiosity twin's (``sphere_model``, ``radiosity``).  Each lamp is a
source in the twin — a point source with its intensity distribution at the centre (standard
lamps, DUTs) or behind the auxiliary baffle (the auxiliary lamp), the external reference's beam
through its precision aperture in the port onto the footprint it lights on the wall it first
hits (rays from the lamp through the aperture, ``radiosity.aperture_beam_rays``) — and the
photocurrent is

    i = C · Σ_lamps ∫ Φe,L(λ, t) · s_rel(λ) · S_L(λ; object) dλ  + dark + noise

with S_L the twin's detector irradiance per watt of the lamp at λ with the mounted object's
absorption (inter-reflections solved by radiosity), s_rel the head's relative responsivity and
C the head's responsivity scaled so that it reads R amperes per lumen of an isotropic
illuminant-A lamp at the centre of the empty sphere.  S_L(λ) is precomputed once per lamp and
object on the lab's grid, so a reading is a dot product.  Nothing of the analysis' equations
is used: the correction factors are consequences of this model (``truth.py``).
"""

from __future__ import annotations

import math
import numbers
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq

from . import quadrature as quad
from .clock import ManualClock, ScaledClock
from .faults import FaultBook, FaultError, check_fault, fault_from_dict
from .lab_api import Fault, InstrumentSpec, LabClock, SupplyState
from .lamps import AuxiliaryLamp, BeamLamp, ExternalReferenceSource, Lamp, lamp_from_table
from .scenario import Scenario, ScenarioError, Table, load_scenario
from .sphere_model import Response, SphereModel

MOUNT_POSITIONS = ("mounted:standard", "mounted:dut", "mounted")
# the lamp kinds each mount position's supply feeds: the SRDF scan's beam lamp sits in the
# standard lamp's holder (on the rotation stage) and takes its supply
POSITION_KINDS = {"mounted:standard": ("standard", "beam"), "mounted:dut": ("dut",)}
STAGE_LOADS = ("beam", "camera", "none")


class LabError(ValueError):
    """A request the virtual lab cannot honour (unknown name, impossible value)."""


# --- photometer head ---------------------------------------------------------------------------

def mismatched_s_rel(t: Table, wavelength_nm: np.ndarray) -> tuple[np.ndarray, float]:
    """s_rel(λ) of a head of chosen f1′ (``f1_prime_target``): V(λ) perturbed by a wavelength
    shift and a blue leak, the perturbation's size tuned so f1_prime(s_rel) hits the target
    [reconstructed]; returns (s_rel peak-normalised, its f1′)."""
    f1_prime_target = t.number("f1_prime_target", minimum=0.0, maximum=0.2)
    shift = t.number("shift_nm", 3.0)
    leak = t.number("blue_leak", 0.02, minimum=0.0)
    leak_nm = t.number("blue_leak_centre_nm", 420.0)
    leak_w = t.number("blue_leak_width_nm", 25.0, exclusive_minimum=0.0)
    v = quad.v_lambda(wavelength_nm)
    gauss = np.exp(-(((wavelength_nm - leak_nm) / leak_w) ** 2))

    def s_of(x: float) -> np.ndarray:
        shifted = np.interp(wavelength_nm - x * shift, wavelength_nm, v, left=0.0, right=0.0)
        return shifted + x * leak * gauss

    def f1(x: float) -> float:
        return quad.f1_prime(wavelength_nm, s_of(x)) - f1_prime_target

    if f1_prime_target == 0.0 or (shift == 0.0 and leak == 0.0) or f1(0.0) >= 0.0:
        x = 0.0
    else:
        hi = 1.0
        while f1(hi) < 0:
            hi *= 2.0
            if hi > 1e4:
                raise t.error("f1_prime_target", "unreachable with this shift_nm/blue_leak; "
                              "enlarge them")
        x = brentq(f1, 0.0, hi, xtol=1e-12)
    s = s_of(x)
    s_rel = s / s.max()
    return s_rel, quad.f1_prime(wavelength_nm, s_rel)


class PhotometerHead:
    """The sphere's photometer head: s_rel(λ) of a chosen f1′ (:func:`mismatched_s_rel`)."""

    def __init__(self, t: Table, wavelength_nm: np.ndarray) -> None:
        self.wavelength_nm = wavelength_nm
        self.responsivity_a_per_lm = t.number("responsivity_a_per_lm", exclusive_minimum=0.0)
        self.dark_a = t.number("dark_current_a", 0.0)
        self.noise_rel_1s = t.number("noise_rel_1s", 0.0, minimum=0.0)
        self.noise_floor_a_1s = t.number("noise_floor_a_1s", 0.0, minimum=0.0)
        self.s_rel, self.f1_prime = mismatched_s_rel(t, wavelength_nm)
        t.done()
        self._weights = quad.trapezoid_weights(wavelength_nm) * self.s_rel
        self.scale = 1.0  # C, set by calibrate()

    def calibrate(self, sphere: SphereModel) -> None:
        """C: R amperes per lumen of an isotropic illuminant-A lamp at the centre of the empty
        sphere, R the scenario's ``responsivity_a_per_lm``."""
        wl = self.wavelength_nm
        a = np.asarray(quad.cie.illuminant_a(wl), float)
        per_w = sphere.signal_per_flux(sphere.isotropic, 0.0)
        self.scale = (self.responsivity_a_per_lm * quad.luminous_flux(wl, a)
                      / float(self._weights @ (a * per_w)))

    def spectral_weights(self, per_flux: np.ndarray) -> np.ndarray:
        """w(λ) with i = w·Φe: C · trapezoid weight · s_rel · S(λ)."""
        return self.scale * self._weights * per_flux


class IlluminanceHead:
    """The reference (standard) photometer of the absolute method: an illuminance head read by
    its own picoammeter, placed by the operator in the precision aperture's plane.  Its s_rel
    is its own (:func:`mismatched_s_rel`), its responsivity R (A/lx) is for CIE illuminant A
    (its certificate's calibration source), so for a spectral irradiance E(λ) it gives
    i = C·∫E(λ)·s_rel(λ) dλ with C = R·Km∫A·V/∫A·s_rel [reconstructed]."""

    def __init__(self, t: Table, wavelength_nm: np.ndarray) -> None:
        self.wavelength_nm = wavelength_nm
        self.responsivity_a_per_lx = t.number("responsivity_a_per_lx", exclusive_minimum=0.0)
        # the certificate's standard uncertainty of R (what the calibration lab states)
        self.responsivity_u_rel = t.number("responsivity_u_rel", 0.0, minimum=0.0)
        self.dark_a = t.number("dark_current_a", 0.0)
        self.noise_rel_1s = t.number("noise_rel_1s", 0.0, minimum=0.0)
        self.noise_floor_a_1s = t.number("noise_floor_a_1s", 0.0, minimum=0.0)
        self.serial = t.string("serial", "")
        self.s_rel, self.f1_prime = mismatched_s_rel(t, wavelength_nm)
        t.done()
        self._weights = quad.trapezoid_weights(wavelength_nm) * self.s_rel
        a = np.asarray(quad.cie.illuminant_a(wavelength_nm), float)
        self.scale = (self.responsivity_a_per_lx * quad.luminous_flux(wavelength_nm, a)
                      / float(self._weights @ a))

    def current_a(self, spectral_irradiance_w_per_m2_nm: np.ndarray) -> float:
        """Noise-free, dark-free photocurrent for this spectral irradiance at the head."""
        return float(self.scale * (self._weights @ spectral_irradiance_w_per_m2_nm))


@dataclass
class _Supply:
    channel: str
    feeds: str
    voltage_max_v: float
    current_max_a: float
    relay: str | None = None  # "BOARD:N": the output reaches the lamp only while it is closed
    interlock: str | None = None  # "BOARD:N": the safety contact in series, same physics
    output_on: bool = False
    voltage_set_v: float = 0.0
    current_set_a: float = 0.0


class VirtualLab:
    """Sphere + lamps + photometer head + supplies + ambient + faults, on one lab clock."""

    def __init__(self, scenario: Scenario, clock: LabClock | None = None, seed: int = 0) -> None:
        self.scenario = scenario
        self.clock: LabClock = clock if clock is not None else ScaledClock(1.0)
        self.instruments: list[InstrumentSpec] = list(scenario.instruments)
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._faults = FaultBook()
        root = scenario.root
        wl = root.table("wavelength")
        start = wl.number("start_nm", 360.0, minimum=300.0, maximum=400.0)
        stop = wl.number("stop_nm", 830.0, minimum=700.0, maximum=1100.0)
        step = wl.number("step_nm", 1.0, exclusive_minimum=0.0, maximum=10.0)
        wl.done()
        n = round((stop - start) / step) + 1
        self.wavelength_nm = np.linspace(start, start + (n - 1) * step, n)
        self.sphere = SphereModel.from_table(root.table("sphere"), self.wavelength_nm)
        self.photometer = PhotometerHead(root.table("photometer"), self.wavelength_nm)
        # the absolute method's reference photometer (an illuminance head with its own
        # picoammeter), when the lab has one; the operator places it in the aperture plane
        self.reference_head: IlluminanceHead | None = (
            IlluminanceHead(root.table("reference_photometer"), self.wavelength_nm)
            if root.has("reference_photometer") else None)
        self._reference_head_placed = False
        self._ambient = self._read_ambient(root.table("ambient"))
        self.lamps: dict[str, Lamp] = {}
        for name, t in root.named_tables("lamps").items():
            self.lamps[name] = lamp_from_table(name, t, self.wavelength_nm, self.sphere.grid)
        if not self.lamps:
            raise ScenarioError(scenario.file, "[lamps]", "no lamps; add at least one")
        self._responses = {name: self._lamp_response(lamp) for name, lamp in self.lamps.items()}
        self._spectral: dict[tuple[Any, ...], np.ndarray] = {}
        self.photometer.calibrate(self.sphere)
        self._interp = {}
        self._supplies: dict[str, _Supply] = {}
        for t in root.tables("supplies"):
            channel = t.string("channel")
            feeds = t.string("feeds")
            if channel in self._supplies:
                raise t.error("channel", f"channel {channel!r} listed twice")
            if feeds not in MOUNT_POSITIONS and feeds not in self.lamps:
                raise t.error("feeds", f"{feeds!r} is neither a lamp of [lamps] nor one of "
                              f"{', '.join(MOUNT_POSITIONS)}")
            if feeds in self.lamps and self.lamps[feeds].mountable:
                raise t.error("feeds", f"lamp {feeds!r} is mountable; wire its position "
                              "(mounted:standard or mounted:dut), not the lamp")
            contacts: dict[str, str | None] = {}
            for key in ("relay", "interlock"):
                contact = t.string(key) if t.has(key) else None
                if contact is not None:
                    board, _, n = contact.partition(":")
                    if not board or not n.isdigit() or int(n) < 1:
                        raise t.error(key, f"{contact!r} is not BOARD:N (e.g. \"relay:1\", "
                                      "relay numbers count from 1)")
                contacts[key] = contact
            self._supplies[channel] = _Supply(
                channel, feeds,
                t.number("voltage_max_v", exclusive_minimum=0.0),
                t.number("current_max_a", exclusive_minimum=0.0),
                contacts["relay"], contacts["interlock"],
            )
            t.done()
        # relay contacts, open at power-up as on a real USB relay board.  An interlock contact
        # (``interlock = "BOARD:N"``) acts once its board is powered (its firmware is served:
        # spherelab sim, the HID simulators); a bare lab without the board — the physics
        # tests — runs with the interlocks bridged
        self._relays: dict[str, bool] = {}
        self._boards: set[str] = set()
        for spec in self.instruments:
            if spec.kind == "supply" and spec.name not in self._supplies:
                raise ScenarioError(scenario.file, f"[instruments.{spec.name}]",
                                    "a supply instrument needs a [[supplies]] entry with "
                                    f"channel = \"{spec.name}\" saying what it feeds")
        mounted = root.table("lab", {}).string("mounted", "")
        root.done()
        self._init_stage()
        self._mounted: str | None = None
        self._setpoints: list[dict[str, Any]] = []
        self._mounts: list[dict[str, Any]] = []
        if mounted:
            try:
                self.mount(mounted)
            except LabError as exc:
                raise ScenarioError(scenario.file, "[lab] mounted", str(exc)) from exc

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def from_scenario(cls, name_or_path: str | Path = "default", *,
                      clock: LabClock | None = None, seed: int = 0) -> VirtualLab:
        return cls(load_scenario(name_or_path), clock=clock, seed=seed)

    @staticmethod
    def _read_ambient(t: Table) -> dict[str, float]:
        out = {
            "temperature_c": t.number("temperature_c", minimum=-20.0, maximum=60.0),
            "temperature_amplitude_c": t.number("temperature_amplitude_c", 0.0, minimum=0.0),
            "temperature_period_s": t.number("temperature_period_s", 3600.0,
                                             exclusive_minimum=0.0),
            "humidity_pct": t.number("humidity_pct", minimum=0.0, maximum=100.0),
            "humidity_amplitude_pct": t.number("humidity_amplitude_pct", 0.0, minimum=0.0),
            "humidity_period_s": t.number("humidity_period_s", 3600.0, exclusive_minimum=0.0),
        }
        t.done()
        return out

    def _lamp_response(self, lamp: Lamp) -> Response:
        """The lamp as a source in the twin."""
        s = self.sphere
        if isinstance(lamp, ExternalReferenceSource):
            # the beam passes the precision aperture in its port and lights its footprint on
            # the wall it first hits (its divergence from the lamp's distance and size)
            origin = s.wall_point(lamp.port_theta_deg, lamp.port_phi_deg)
            target = s.wall_point(lamp.first_hit_theta_deg, lamp.first_hit_phi_deg)
            return s.aperture_beam_response(origin, target, lamp.aperture_radius_m,
                                            lamp.source_distance_m, lamp.source_radius_m)
        position = (0.0, 0.0, 0.0)
        if isinstance(lamp, BeamLamp):
            # the beam's signal is its footprint's K (_beam_factor) times that of the same flux
            # from an isotropic source at the centre
            g = s.grid
            return s.lamp_response(np.full((g.theta_deg.size, g.phi_deg.size), 1.0 / (4 * np.pi)))
        if isinstance(lamp, AuxiliaryLamp):
            x, y, z = s.wall_point(lamp.port_theta_deg, lamp.port_phi_deg, lamp.inset_m)
            position = (float(x), float(y), float(z))
        return s.lamp_response(lamp.intensity_per_lm, position)

    def signal_per_watt(self, name: str, mounted: str | None) -> np.ndarray:
        """S_L(λ): detector irradiance per watt of lamp ``name`` at each wavelength of the
        lab's grid with ``mounted`` (a lamp name or None) at the centre; the external beam's
        includes its 1/β."""
        lamp = self.lamp(name)
        absorption = 0.0 if mounted is None else self.lamp(mounted).absorption
        per_w = self.sphere.signal_per_flux(self._responses[name], absorption)
        if isinstance(lamp, ExternalReferenceSource):
            per_w = per_w / lamp.beta
        return per_w

    def _spectral_weights(self, name: str, mounted: str | None) -> np.ndarray:
        key = (name, mounted)
        if key not in self._spectral:
            self._spectral[key] = self.photometer.spectral_weights(
                self.signal_per_watt(name, mounted))
        return self._spectral[key]

    def photocurrent_of(self, name: str, spectral_flux_w_per_nm: np.ndarray,
                        mounted: str | None) -> float:
        """Noise-free photocurrent of one lamp with this spectral flux and object mounted."""
        return float(self._spectral_weights(name, mounted) @ spectral_flux_w_per_nm)

    def _beam_factor(self, lamp: Lamp) -> float:
        """A beam lamp on the stage: the twin's K(θ, φ) averaged over the beam's footprint
        where the stage points it (its signal is that times the signal of the same flux from
        an isotropic source at the centre: the SRDF as §3.2 defines it, the twin's own K); 1
        for every other lamp, and for a beam lamp the stage does not hold."""
        if not isinstance(lamp, BeamLamp):
            return 1.0
        direction = self.beam_direction_deg()
        if direction is None:
            return 1.0
        key = (round(direction[0], 6), round(direction[1] % 360.0, 6))
        w = self._beam_weights.get(key)
        if w is None:
            rows, fp = lamp.footprint(*key)
            w = float((self.sphere.srdf[rows] * fp).sum() / fp.sum())
            if len(self._beam_weights) > 4096:
                self._beam_weights.clear()
            self._beam_weights[key] = w
        return w

    # --- rotation stage ----------------------------------------------------------------------
    def _init_stage(self) -> None:
        """The stage's coupling to the lab, from the scenario's ``kind = "stage"`` instrument:
        ``holds`` (``beam``: the holder with the beam lamp at the centre; ``camera``: the
        camera before the flat-field source's opening; ``none``), ``camera_zero_deg`` (the
        stage angles at which the held camera looks straight into the opening)."""
        self._beam_weights: dict[tuple[float, float], float] = {}
        self._stage_angles: Any = None
        self._stage_name: str | None = None
        self._stage_holds = "none"
        self._camera_zero = (90.0, 180.0)
        for spec in self.instruments:
            if spec.kind != "stage":
                continue
            holds = str(spec.params.get("holds", "beam"))
            if holds not in STAGE_LOADS:
                raise ScenarioError(self.scenario.file, f"[instruments.{spec.name}] holds",
                                    f"{holds!r}; use one of {', '.join(STAGE_LOADS)}")
            zero = spec.params.get("camera_zero_deg", [90.0, 180.0])
            if (not isinstance(zero, list) or len(zero) != 2
                    or not all(isinstance(z, int | float) for z in zero)):
                raise ScenarioError(self.scenario.file,
                                    f"[instruments.{spec.name}] camera_zero_deg",
                                    f"{zero!r}; give two angles in degrees, [axis1, axis2]")
            self._stage_holds = holds
            self._camera_zero = (float(zero[0]), float(zero[1]))
            break

    def register_stage(self, name: str, angles: Any) -> None:
        """The stage simulator's hook: ``angles()`` gives every axis' physical angle (degrees
        from its home sensor, chain order) at lab time now."""
        with self._lock:
            self._stage_name = name
            self._stage_angles = angles

    def stage_angles_deg(self) -> tuple[float, ...] | None:
        fn = self._stage_angles
        return None if fn is None else tuple(float(a) for a in fn())

    def set_stage_load(self, holds: str) -> None:
        """What the operator has put on the stage (the control endpoint's ``PUT /stage``):
        ``beam`` (the lamp holder with the beam lamp), ``camera`` (the camera, before the
        flat-field source) or ``none``."""
        if holds not in STAGE_LOADS:
            raise LabError(f"holds={holds!r}; use one of {', '.join(STAGE_LOADS)}")
        with self._lock:
            self._stage_holds = holds

    def stage_load(self) -> str:
        return self._stage_holds

    def beam_direction_deg(self) -> tuple[float, float] | None:
        """(θ, φ) the beam lamp points at: axis 1 turns θ from the top (the holder), axis 2
        turns φ; None when the stage does not hold the beam lamp."""
        if self._stage_holds != "beam":
            return None
        angles = self.stage_angles_deg()
        if angles is None or len(angles) < 2:
            return None
        return min(max(angles[0], 0.0), 180.0), angles[1] % 360.0

    def camera_scan_deg(self) -> tuple[float, float] | None:
        """The flat-field source's direction in the held camera's frame (the camera's
        ``flat_scan`` scene: ScanXDeg, ScanYDeg): the stage's angles from ``camera_zero_deg``;
        None when the stage does not hold the camera."""
        if self._stage_holds != "camera":
            return None
        angles = self.stage_angles_deg()
        if angles is None or len(angles) < 2:
            return None
        return angles[0] - self._camera_zero[0], angles[1] - self._camera_zero[1]

    # --- what the camera sees besides the sphere (operator actions) ----------------------------
    def set_camera_view(self, view: dict[str, Any] | None) -> None:
        """What the operator put before the camera (the control endpoint's PUT /camera_view):
        ``{"scene": "checkerboard", "board_rvec": [3], "board_tvec": [3]}`` (the target at a
        pose in the camera's OpenCV frame, metres), ``{"scene": "flat_scan"}`` (the camera
        before the flat-field source, on the stage), ``{"scene": "dark"}`` (lens cap) or None
        (the camera back in its port, seeing the sphere)."""
        if view is not None:
            scene = view.get("scene")
            if scene not in ("sphere", "dark", "flat_scan", "checkerboard"):
                raise LabError(f"scene={scene!r}; use sphere, dark, flat_scan or checkerboard")
            out: dict[str, Any] = {"scene": scene}
            if scene == "checkerboard":
                for key in ("board_rvec", "board_tvec"):
                    v = view.get(key)
                    if (not isinstance(v, list) or len(v) != 3
                            or not all(isinstance(x, int | float) and math.isfinite(x)
                                       for x in v)):
                        raise LabError(f"{key} must be three finite numbers, got {v!r}")
                    out[key] = [float(x) for x in v]
            view = out
        with self._lock:
            self._camera_view = view

    def camera_view(self) -> dict[str, Any] | None:
        return getattr(self, "_camera_view", None)

    def register_camera(self, name: str, sim: Any) -> None:
        """The camera simulator's hook: the control endpoint reads its true lens from here."""
        with self._lock:
            if not hasattr(self, "_cameras"):
                self._cameras: dict[str, Any] = {}
            self._cameras[name] = sim

    def cameras(self) -> dict[str, Any]:
        # the camera simulator keeps the cameras it serves on the lab (``camera_sims``)
        return {**getattr(self, "camera_sims", {}), **getattr(self, "_cameras", {})}

    def srdf_ext(self, lamp: ExternalReferenceSource) -> float:
        """K of the external beam's first reflection (empty sphere, λ_ref), the twin's: the
        response to its flux spread over the footprint it lights, over the SRDF's mean."""
        return self._k_of(self._responses[lamp.name])

    def srdf_ext_point(self, lamp: ExternalReferenceSource) -> float:
        """K where the external beam's axis first hits (a pencil beam along it), the twin's."""
        s = self.sphere
        return self._k_of(s.beam_response(
            s.wall_point(lamp.port_theta_deg, lamp.port_phi_deg),
            s.wall_point(lamp.first_hit_theta_deg, lamp.first_hit_phi_deg)))

    def _k_of(self, response: Any) -> float:
        ref = np.array([self.sphere.reference_wavelength_nm])
        per_flux = self.sphere.signal_per_flux(response, 0.0, wavelength_nm=ref)[0]
        return float(per_flux / self.sphere.beam_mean_ref)

    # --- names -------------------------------------------------------------------------------
    def lamp(self, name: str) -> Lamp:
        try:
            return self.lamps[name]
        except KeyError:
            raise LabError(f"no lamp named {name!r}; the scenario has "
                           f"{', '.join(self.lamps)}") from None

    def lamps_of_kind(self, kind: str) -> list[str]:
        return [n for n, lamp in self.lamps.items() if lamp.kind == kind]

    @property
    def supply_channels(self) -> list[str]:
        return list(self._supplies)

    def instrument(self, name: str) -> InstrumentSpec:
        for spec in self.instruments:
            if spec.name == name:
                return spec
        raise LabError(f"no instrument named {name!r}; the scenario has "
                       f"{', '.join(s.name for s in self.instruments)}")

    # --- mounting ----------------------------------------------------------------------------
    def mount(self, name: str | None) -> None:
        """Put a lamp (standard or DUT) at the centre, or empty the sphere with None.
        Position-wired supplies are re-applied: the new lamp sees the live output."""
        with self._lock:
            if name is not None:
                lamp = self.lamp(name)
                if not lamp.mountable:
                    raise LabError(f"lamp {name!r} ({lamp.kind}) is fixed in the sphere and "
                                   "cannot be mounted; mount a standard lamp or a DUT")
            now = self.clock.now()
            self._mounted = name
            self._mounts.append({"t_s": now, "object": name})
            for sup in self._supplies.values():
                if sup.feeds in MOUNT_POSITIONS:
                    self._apply(sup, now, log=False)

    def mounted(self) -> str | None:
        with self._lock:
            return self._mounted

    def mount_log(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._mounts)

    def object_factor(self, name: str | None) -> float:
        """m_obj: the mounted object's (spectrally neutral) scaling of the multiplier."""
        return 1.0 if name is None else self.sphere.object_factor(self.lamp(name).absorption)

    # --- supplies ----------------------------------------------------------------------------
    def _supply(self, channel: str) -> _Supply:
        try:
            return self._supplies[channel]
        except KeyError:
            raise LabError(f"no supply channel {channel!r}; the scenario wires "
                           f"{', '.join(self._supplies)}") from None

    def lamp_fed_by(self, channel: str) -> Lamp | None:
        """The lamp the channel's output reaches right now (None: open terminals)."""
        sup = self._supply(channel)
        if sup.relay is not None and not self._relays.get(sup.relay, False):
            return None  # the relay in series is open
        if (sup.interlock is not None and sup.interlock.partition(":")[0] in self._boards
                and not self._relays.get(sup.interlock, False)):
            return None  # the interlock contact is open: no current, whatever is set
        if sup.feeds in self.lamps:
            return self.lamps[sup.feeds]
        if self._mounted is None:
            return None
        lamp = self.lamps[self._mounted]
        want = POSITION_KINDS.get(sup.feeds)
        return lamp if want is None or lamp.kind in want else None

    def _state(self, sup: _Supply, lamp: Lamp | None) -> SupplyState:
        """CC/CV against the load's I–V curve: CC when the set current needs no more than the
        set voltage, else CV at the set voltage; open terminals sit at the set voltage."""
        if not sup.output_on:
            return SupplyState(False, sup.voltage_set_v, sup.current_set_a, 0.0, 0.0, "off")
        if lamp is None or lamp.open_filament or sup.current_set_a <= 0.0:
            if sup.current_set_a <= 0.0 and lamp is not None and not lamp.open_filament:
                return SupplyState(True, sup.voltage_set_v, 0.0, 0.0, 0.0, "CC")
            return SupplyState(True, sup.voltage_set_v, sup.current_set_a, sup.voltage_set_v,
                               0.0, "CV")
        v_needed = lamp.voltage_at(sup.current_set_a)
        if v_needed <= sup.voltage_set_v:
            return SupplyState(True, sup.voltage_set_v, sup.current_set_a, v_needed,
                               sup.current_set_a, "CC")
        current = min(lamp.current_at_voltage(sup.voltage_set_v), sup.current_set_a)
        return SupplyState(True, sup.voltage_set_v, sup.current_set_a, sup.voltage_set_v,
                           current, "CV")

    def _apply(self, sup: _Supply, now: float, *, log: bool) -> SupplyState:
        fed = self.lamp_fed_by(sup.channel)
        # any lamp this channel may have fed before and no longer reaches goes dark
        for lamp in self.lamps.values():
            if lamp is not fed and self._channel_of(lamp) == sup.channel and lamp.current_a():
                lamp.apply_current(now, 0.0)
        state = self._state(sup, fed)
        blew = False
        if fed is not None:
            blew = fed.apply_current(now, state.current_a)
            if blew:
                state = self._state(sup, fed)
        if log:
            self._setpoints.append({
                "t_s": now, "channel": sup.channel, "output_on": sup.output_on,
                "voltage_set_v": sup.voltage_set_v, "current_set_a": sup.current_set_a,
                "mode": state.mode, "voltage_v": state.voltage_v, "current_a": state.current_a,
                "lamp": fed.name if fed is not None else None, "blew_filament": blew,
            })
        return state

    def _channel_of(self, lamp: Lamp) -> str | None:
        for sup in self._supplies.values():
            if sup.feeds == lamp.name:
                return sup.channel
            if sup.feeds in MOUNT_POSITIONS and lamp.mountable:
                want = POSITION_KINDS.get(sup.feeds)
                if want is None or lamp.kind in want:
                    return sup.channel
        return None

    def set_supply(self, channel: str, *, output_on: bool, voltage_set_v: float,
                   current_set_a: float) -> SupplyState:
        with self._lock:
            sup = self._supply(channel)
            for arg, value in (("voltage_set_v", voltage_set_v),
                               ("current_set_a", current_set_a)):
                if (isinstance(value, bool) or not isinstance(value, numbers.Real)
                        or not math.isfinite(value) or value < 0):
                    raise LabError(f"{arg} must be a finite number >= 0, got {value!r}")
            # the supply's own rating limits what it can be set to
            sup.output_on = bool(output_on)
            sup.voltage_set_v = min(float(voltage_set_v), sup.voltage_max_v)
            sup.current_set_a = min(float(current_set_a), sup.current_max_a)
            return self._apply(sup, self.clock.now(), log=True)

    def set_relay(self, board: str, n: int, on: bool) -> None:
        """A relay contact of a (simulated) HID relay board switched; a supply wired through it
        (``relay = "BOARD:N"`` or ``interlock = "BOARD:N"`` in its ``[[supplies]]`` entry)
        reaches its lamp only while the contact is closed, so the lamp follows at once."""
        with self._lock:
            key = f"{board}:{int(n)}"
            self._relays[key] = bool(on)
            now = self.clock.now()
            for sup in self._supplies.values():
                if key in (sup.relay, sup.interlock):
                    self._apply(sup, now, log=True)

    def power_relay_board(self, board: str) -> None:
        """The relay board ``board`` is powered (its firmware runs): its contacts are open
        until switched, and the interlocks wired through it cut their supplies off."""
        with self._lock:
            self._boards.add(board)
            now = self.clock.now()
            for sup in self._supplies.values():
                if sup.interlock is not None and sup.interlock.partition(":")[0] == board:
                    self._apply(sup, now, log=True)

    def relays(self) -> dict[str, bool]:
        with self._lock:
            return dict(self._relays)

    def supply_state(self, channel: str) -> SupplyState:
        with self._lock:
            sup = self._supply(channel)
            return self._state(sup, self.lamp_fed_by(channel))

    def setpoints(self) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(s) for s in self._setpoints]

    # --- reference photometer at the precision aperture ---------------------------------------
    def place_reference_head(self, placed: bool) -> bool:
        """The operator puts the reference photometer's head in the precision aperture's plane
        (``placed``: it then blocks the external beam, so none of it enters the sphere) or
        takes it away again (capped: it sees no light)."""
        with self._lock:
            if placed and self.reference_head is None:
                raise LabError("this lab has no reference photometer; add "
                               "[reference_photometer] to the scenario")
            self._reference_head_placed = bool(placed)
            return self._reference_head_placed

    def reference_head_placed(self) -> bool:
        with self._lock:
            return self._reference_head_placed

    def _blocked(self, lamp: Lamp) -> bool:
        """The lamp's light does not reach the sphere: an external beam with the reference
        head in the aperture plane."""
        return self._reference_head_placed and isinstance(lamp, ExternalReferenceSource)

    def reference_head_signal_a(self, t_s: float | None = None) -> float:
        """Noise-free, dark-free photocurrent of the reference head: in the aperture plane it
        sees each lit external source's spectral irradiance at the aperture centre, the mean
        Φe,in(λ)/A over the aperture divided by ka (ka = mean/centre); away, nothing."""
        head = self.reference_head
        if head is None:
            raise LabError("this lab has no reference photometer")
        with self._lock:
            if not self._reference_head_placed:
                return 0.0
            t = self.clock.now() if t_s is None else t_s
            total = 0.0
            for lamp in self.lamps.values():
                if isinstance(lamp, ExternalReferenceSource) and lamp.current_a() > 0:
                    e_centre = lamp.spectral_flux_w_per_nm(t) / (
                        lamp.aperture_area_m2 * lamp.ka)
                    total += head.current_a(e_centre)
            return total

    def reference_head_current_a(self, integration_s: float = 0.02) -> float:
        """One photocurrent sample of the reference head (signal + dark + noise)."""
        head = self.reference_head
        if head is None:
            raise LabError("this lab has no reference photometer")
        if (isinstance(integration_s, bool) or not isinstance(integration_s, numbers.Real)
                or not integration_s > 0 or not math.isfinite(integration_s)):
            raise LabError(f"integration_s must be > 0 seconds, got {integration_s!r}")
        with self._lock:
            signal = self.reference_head_signal_a()
            sigma = math.hypot(head.noise_rel_1s * signal, head.noise_floor_a_1s) / math.sqrt(
                integration_s)
            noise = float(self._rng.normal(0.0, sigma)) if sigma > 0 else 0.0
            return signal + head.dark_a + noise

    # --- photometer --------------------------------------------------------------------------
    def lit_lamps(self) -> list[str]:
        with self._lock:
            return [n for n, lamp in self.lamps.items() if lamp.current_a() > 0]

    def photometer_signal_a(self, t_s: float | None = None) -> float:
        """Noise-free, dark-free photocurrent at lab time ``t_s`` (default now)."""
        with self._lock:
            t = self.clock.now() if t_s is None else t_s
            total = 0.0
            for name, lamp in self.lamps.items():
                if lamp.current_a() <= 0 or self._blocked(lamp):
                    continue
                total += self._beam_factor(lamp) * self.photocurrent_of(
                    name, lamp.spectral_flux_w_per_nm(t), self._mounted)
            return total

    def photometer_noise_sigma_a(self, signal_a: float, integration_s: float) -> float:
        p = self.photometer
        return math.hypot(p.noise_rel_1s * signal_a, p.noise_floor_a_1s) / math.sqrt(
            integration_s)

    def photometer_current_a(self, integration_s: float = 0.02) -> float:
        if (isinstance(integration_s, bool) or not isinstance(integration_s, numbers.Real)
                or not integration_s > 0 or not math.isfinite(integration_s)):
            raise LabError(f"integration_s must be > 0 seconds, got {integration_s!r}")
        with self._lock:
            signal = self.photometer_signal_a()
            sigma = self.photometer_noise_sigma_a(signal, integration_s)
            noise = float(self._rng.normal(0.0, sigma)) if sigma > 0 else 0.0
            return signal + self.photometer.dark_a + noise

    # --- faults ------------------------------------------------------------------------------
    def add_fault(self, fault: Fault | dict[str, Any]) -> None:
        """Inject a fault; ``burnout`` acts at once on the lamp wired to that supply (or
        ``params.lamp``) instead of being queued."""
        if isinstance(fault, dict):
            fault = fault_from_dict(fault)
        check_fault(fault, [s.name for s in self.instruments])
        if fault.kind == "burnout":
            with self._lock:
                name = fault.params.get("lamp")
                lamp = self.lamp(name) if name else None
                if lamp is None:
                    if fault.instrument not in self._supplies:
                        raise FaultError(f"burnout needs a supply instrument or params.lamp; "
                                         f"{fault.instrument!r} feeds no lamp")
                    lamp = self.lamp_fed_by(fault.instrument)
                if lamp is None:
                    raise FaultError(f"supply {fault.instrument!r} feeds no lamp right now; "
                                     "mount one or name params.lamp")
                lamp.burn_out(self.clock.now())
            self._faults.hit(fault.instrument, fault.kind)
            return
        self._faults.add(fault)

    def clear_faults(self, instrument: str | None = None) -> int:
        return self._faults.clear(instrument)

    def take_fault(self, instrument: str) -> Fault | None:
        return self._faults.take(instrument)

    def faults(self) -> list[dict[str, Any]]:
        return self._faults.pending()

    def fault_hits(self) -> dict[str, dict[str, int]]:
        """instrument -> fault kind -> exchanges it affected (burnout: times it acted)."""
        return self._faults.hits()

    def repair_lamp(self, name: str) -> None:
        with self._lock:
            self.lamp(name).repair(self.clock.now())

    # --- spectrometer / ambient / camera -----------------------------------------------------
    def spectral_flux_in_sphere(self, wavelength_nm: Any) -> np.ndarray:
        """Spectral flux (W/nm) of everything lit as the sphere delivers it to a detector
        port, in watts of an isotropic lamp at the centre of the empty sphere at λ_ref:
        Σ Φe,L(λ)·S_L(λ; object)/S_iso(λ_ref), resampled onto ``wavelength_nm`` (zero outside
        the lab's grid)."""
        wl = np.asarray(wavelength_nm, float)
        with self._lock:
            t = self.clock.now()
            total = np.zeros_like(self.wavelength_nm)
            for name, lamp in self.lamps.items():
                if lamp.current_a() > 0 and not self._blocked(lamp):
                    key = ("spectrum", name, self._mounted)
                    if key not in self._spectral:
                        self._spectral[key] = (self.signal_per_watt(name, self._mounted)
                                               / self.sphere.isotropic_ref)
                    total += (self._beam_factor(lamp) * self._spectral[key]
                              * lamp.spectral_flux_w_per_nm(t))
        return np.interp(wl, self.wavelength_nm, total, left=0.0, right=0.0)

    def ambient(self, t_s: float | None = None) -> tuple[float, float]:
        """(temperature_c, humidity_pct) at the DUT, drifting sinusoidally [reconstructed]."""
        t = self.clock.now() if t_s is None else t_s
        a = self._ambient
        temp = a["temperature_c"] + a["temperature_amplitude_c"] * math.sin(
            2 * math.pi * t / a["temperature_period_s"])
        hum = a["humidity_pct"] + a["humidity_amplitude_pct"] * math.sin(
            2 * math.pi * t / a["humidity_period_s"] + 1.0)
        return temp, min(100.0, max(0.0, hum))

    def _intensity_interp(self, name: str) -> RegularGridInterpolator:
        if name not in self._interp:
            g = self.sphere.grid
            self._interp[name] = RegularGridInterpolator(
                (g.theta_deg, g.phi_deg), self.lamps[name].intensity_per_lm)
        return self._interp[name]

    def wall_radiance(self, theta_deg: Any, phi_deg: Any) -> np.ndarray:
        """Luminance (cd/m²) of the wall point seen from the centre in direction (θ,φ):
        L = ρ(P)/π · (I_direct(θ,φ)/Rs² + E_ind), E_ind = Φ_in·m_obj·M/(4πRs²) the
        inter-reflected illuminance (M the empty multiplier, first bounce included in M).
        The auxiliary and external sources add to E_ind only (baffled / beam onto one footprint).
        In the scenario's shadows (behind baffles, under the holder) direct light is 0."""
        th, pp = np.broadcast_arrays(np.asarray(theta_deg, float),
                                     np.asarray(phi_deg, float) % 360.0)
        rs2 = self.sphere.radius_m ** 2
        with self._lock:
            t = self.clock.now()
            m = self.object_factor(self._mounted)
            direct = np.zeros(th.shape)
            pts = np.stack([th.ravel(), pp.ravel()], axis=-1)
            flux_total = 0.0
            for name, lamp in self.lamps.items():
                flux = lamp.flux_lm(t)
                if flux <= 0 or self._blocked(lamp):
                    continue
                flux_total += flux
                if lamp.mountable:
                    i_cd = flux * self._intensity_interp(name)(pts).reshape(th.shape)
                    direct = direct + i_cd / rs2
            e_ind = flux_total * m * self.sphere.multiplier_ref / (4 * math.pi * rs2)
            rho = np.minimum(self.sphere.reflectance_map(th, pp), 0.999)
            direct = direct * self.sphere.direct_light_mask(th, pp)
        return rho / math.pi * (direct + e_ind)

    # --- snapshot ------------------------------------------------------------------------------
    def lamp_states(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            t = self.clock.now()
            return {
                name: {"kind": lamp.kind, "current_a": lamp.current_a(),
                       "flux_lm": lamp.flux_lm(t), "warmth": lamp.warmth(t),
                       "burn_hours": lamp.burn_hours(t), "open_filament": lamp.open_filament,
                       "event": asdict(lamp.event)}
                for name, lamp in self.lamps.items()
            }


__all__ = ["IlluminanceHead", "LabError", "ManualClock", "PhotometerHead", "ScaledClock",
           "VirtualLab", "mismatched_s_rel"]
