"""What an instrument simulator may ask of the virtual lab.

Every wire-level simulator (photometer, supplies, spectrometer, HID, camera) holds a reference
to one object satisfying :class:`LabPort` and asks it for physics; it never computes physics of
its own, so the photometer reading, the spectrum and the camera image stay coupled to the same
state.  ``spherelab.simulators.lab.VirtualLab`` is the implementation.

Units are in the names. Times are *lab* seconds from :class:`LabClock`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class LabClock(Protocol):
    """The lab clock shared by every simulated instrument (and, via the station file, the
    daemon).  Lab time runs ``time_scale`` times faster than wall time."""

    time_scale: float

    def now(self) -> float:
        """Lab seconds since the lab started."""

    def sleep(self, lab_seconds: float) -> None:
        """Block for ``lab_seconds`` of lab time (= lab_seconds / time_scale wall seconds)."""


@dataclass
class Fault:
    """One injected fault.

    ``instrument`` is a simulator name from the scenario (e.g. ``"photometer"``,
    ``"supply_std"``); ``kind`` one of ``delay`` (params: ``seconds`` wall), ``timeout`` (no
    reply), ``garbage`` (reply replaced by junk bytes), ``disconnect`` (transport drops; returns
    after params ``seconds`` wall, or never if absent), ``error`` (device error response; params
    ``code``, ``message``), ``permanent`` (the instrument stops answering until cleared),
    ``burnout`` (the lamp on that supply goes open-filament).  ``count`` is how many
    exchanges it affects (None = until cleared)."""

    instrument: str
    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    count: int | None = 1


@dataclass
class SupplyState:
    """What a simulated supply's output is doing right now."""

    output_on: bool
    voltage_set_v: float
    current_set_a: float
    voltage_v: float  # actual, at the terminals
    current_a: float  # actual, through the load
    mode: str  # "CC", "CV" or "off"
    protection: str | None = None  # None, "OVP", "OCP", "OPP", "OT"


@dataclass(frozen=True)
class InstrumentSpec:
    """One instrument of the scenario (``[instruments.NAME]`` in its TOML): ``kind`` is
    ``photometer``, ``supply``, ``spectrometer``, ``relay``, ``climate`` or ``camera``;
    ``model`` the device emulated (``keithley6485``, ``p9710``, ``ea-ps``, ``riden-rd6006``,
    …); ``params`` the rest of the table (serial number, baud rate, transports, wiring)."""

    name: str
    kind: str
    model: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class Endpoint:
    """A simulated instrument served on a real transport, as the station file names it."""

    name: str  # instrument name, e.g. "photometer", "supply_std"
    kind: str  # as InstrumentSpec.kind
    driver: str  # which driver the daemon should use, e.g. "keithley6485"
    transport: str  # URL, e.g. "serial:///dev/pts/5?baud=9600", "modbus+tcp://127.0.0.1:5020?unit=0"
    extra: dict[str, Any] = field(default_factory=dict)  # further station keys
    close: Any = None  # callable stopping the server


@runtime_checkable
class LabPort(Protocol):
    clock: LabClock
    instruments: list[InstrumentSpec]

    # --- supplies -----------------------------------------------------------------------
    def set_supply(
        self,
        channel: str,
        *,
        output_on: bool,
        voltage_set_v: float,
        current_set_a: float,
    ) -> SupplyState:
        """Apply a supply's programmed state to the lamp wired to ``channel`` (scenario
        ``[[supplies]]``); log the setpoint with its lab time; return the resulting state."""

    def supply_state(self, channel: str) -> SupplyState:
        """Actual output now (follows lamp warm-up, I–V curve, open filament)."""

    # --- photometer ---------------------------------------------------------------------
    def photometer_current_a(self, integration_s: float = 0.02) -> float:
        """One photocurrent sample of the sphere photometer head (signal + dark + noise,
        noise shrinking with the integration time)."""

    # A lab with the absolute method's reference photometer also offers
    # ``reference_head_current_a(integration_s)``: one sample of that head's photocurrent (the
    # picoammeter simulator with ``head = "reference"`` reads it); not every lab has one.

    # --- faults -------------------------------------------------------------------------
    def take_fault(self, instrument: str) -> Fault | None:
        """The fault that applies to the next exchange of ``instrument``, if any; one-shot
        faults are consumed by the call."""


# Each instrument simulator module exposes ``start_servers(lab: LabPort) -> list[Endpoint]``,
# serving every scenario instrument of the models it emulates; the ``spherelab sim`` process
# calls them all (see ``spherelab.simulators.process``).
