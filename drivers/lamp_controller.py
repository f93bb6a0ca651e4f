"""The safety layer that owns a lamp: limits, soft ramps, fault detection, burn time.

Protocols, the REST API and a crash all reach a lamp only through this class, so its
guarantees hold whatever they ask (docs/architecture.md, "Runtime model"):

- the programmed current never exceeds the lamp's limit (requests above it are clamped and
  reported as a ``clamped`` event and a log warning, never silently);
- every change of the current setpoint is a ramp of steps no faster than the lamp's ramp rate,
  timed by the injected lab clock (a cold tungsten filament has a fraction of its hot
  resistance, so a current step is a thermal shock);
- the voltage setpoint is the lamp's compliance voltage; current collapsing while the voltage
  rides at compliance is an open filament (:class:`OpenFilament`), current short of the
  setpoint at compliance is :class:`ComplianceReached`, a tripped supply protection is
  :class:`SupplyProtection` — all ramp the lamp down and raise;
- a supply found already lit (daemon restarted under a burning lamp) is adopted, not stepped;
- an error, a cancel (checked between steps), ``close()``, leaving the ``with`` block, or
  interpreter exit all end in a ramp down to zero and the output off;
- burn time (lab seconds with output on) is accounted per lamp for the inventory;
- with an :class:`Interlock` (a relay contact in series with the lamp or its supply's mains,
  ``[lamps.NAME] interlock = "BOARD:N"`` in the station file) the contact is closed only while
  the controller runs the lamp, and a lamp whose supply stops answering (the recovery policy
  gave up on the ramp down) is switched off by opening the contact: no current flows through
  the lamp whatever the supply still holds.

It uses only the :class:`PowerSupply` interface, never a concrete driver.
"""

from __future__ import annotations

import atexit
import logging
import math
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from .clock import LabClock
from .errors import Disconnected, InstrumentError, NotConnected, SafetyLimit
from .recovery import Recovery, RecoveryPolicy
from .supply import InvalidSetpoint, PowerSupply, SupplyReading

log = logging.getLogger(__name__)


def lab_wait(clock: LabClock, lab_seconds: float, *wake: threading.Event) -> bool:
    """Wait ``lab_seconds`` on the lab clock, or less: True as soon as one of ``wake`` is set
    (a stop, a cancel), False once the time is up.

    A clock with a ``wait(lab_seconds, event)`` method is asked directly.  A wall clock given by
    the station file's ``[clock] time_scale`` and ``epoch_unix`` (the daemon's and the virtual
    lab's) waits on the events, woken within a fraction of a wall second; any other clock (a
    test's manual clock) is only checked before and after its ``sleep``.  ``time.sleep`` would
    hold a stopping daemon for the whole wait — a 60 lab-second poll is a minute in a real lab.
    """
    if any(e.is_set() for e in wake):
        return True
    if not lab_seconds > 0:
        return False
    waiter = getattr(clock, "wait", None)
    if callable(waiter) and len(wake) <= 1:
        return bool(waiter(lab_seconds, *wake))
    scale = getattr(clock, "time_scale", None)
    if scale is None or not hasattr(clock, "epoch_unix") or not wake:
        clock.sleep(lab_seconds)
        return any(e.is_set() for e in wake)
    end = clock.now() + lab_seconds
    # one event: wait on it alone; several: slice the wait so each is looked at often
    slice_s = None if len(wake) == 1 else 0.05
    while True:
        left_s = (end - clock.now()) / float(scale)
        if left_s <= 0:
            return any(e.is_set() for e in wake)
        timeout = left_s if slice_s is None else min(left_s, slice_s)
        if wake[0].wait(timeout) or any(e.is_set() for e in wake):
            return True


class LampFault(SafetyLimit):
    """The lamp misbehaved; it has been ramped down (where the supply still answered)."""


class OpenFilament(LampFault):
    """Current collapsed while the voltage rode at compliance: the filament is open."""


class ComplianceReached(LampFault):
    """The supply hit the compliance voltage before reaching the requested current."""


class SupplyProtection(LampFault):
    """The supply's own protection (OVP/OCP/OPP/OT) has tripped."""


class InterlockOpened(LampFault):
    """The lamp's current collapsed because its interlock contact was found open while it
    burned — not the lamp's fault: the relay board's watchdog opened it (the daemon fed it no
    keep-alive in time), the board lost power, or someone switched it."""


class InterlockError(SafetyLimit):
    """The interlock contact could not be switched (or read back): the lamp is not lit, or
    — when opening it failed after the supply stopped answering — may still be lit."""


class Interlock(Protocol):
    """A contact in series with a lamp: closed, the supply's current reaches the lamp; open,
    none does."""

    def close(self) -> None: ...

    def open(self) -> None: ...

    def is_closed(self) -> bool: ...


def parse_interlock(value: object) -> tuple[str, int]:
    """``"BOARD:N"`` (a station file's ``interlock``) → (relay board instrument, contact N)."""
    if isinstance(value, str):
        board, _, n = value.partition(":")
        if board and n.isdigit() and int(n) >= 1:
            return board, int(n)
    raise ValueError(f"interlock = {value!r} is not \"BOARD:N\" (the relay board's instrument "
                     "name and the contact number from 1), e.g. \"relay:3\"")


class RelayInterlock:
    """Contact ``n`` of a :class:`~spherelab.drivers.hid.RelayBoard` as an interlock; every
    switch is read back by the board driver."""

    def __init__(self, board: object, n: int, name: str | None = None):
        self.board = board
        self.n = int(n)
        self.name = name or f"{getattr(board, 'name', 'relay')}:{self.n}"

    def close(self) -> None:
        self.board.set_relay(self.n, True)  # type: ignore[attr-defined]

    def open(self) -> None:
        self.board.set_relay(self.n, False)  # type: ignore[attr-defined]

    def is_closed(self) -> bool:
        return bool(self.board.states().get(self.n))  # type: ignore[attr-defined]

    def __str__(self) -> str:
        return self.name


class RampCancelled(InstrumentError):
    """A ramp was cancelled (cancel event or close); the lamp has been ramped down."""


class LampRecordError(InstrumentError, ValueError):
    """A lamp record whose limits cannot be run safely."""


@dataclass(frozen=True)
class LampRecord:
    """What the inventory knows about one lamp (standard-lamp certificate or DUT limits)."""

    name: str
    kind: Literal["standard", "auxiliary", "dut"]
    operating_current_a: float  # certified current (standard) / rated current (DUT)
    max_current_a: float  # never exceeded, whatever is asked
    ramp_rate_a_per_s: float  # fastest allowed change of current
    compliance_voltage_v: float  # voltage setpoint = limit in CC operation
    polarity: Literal["+", "-"] = "+"  # as certified: "+" = centre contact positive
    burn_time_s: float = 0.0  # lab seconds already burnt (from storage)
    open_filament_fraction: float = 0.2  # I/I_set below this at compliance = open filament

    def validate(self) -> None:
        def bad(arg: str, why: str) -> LampRecordError:
            return LampRecordError(f"lamp {self.name!r}: {arg} {why}")

        for arg in ("operating_current_a", "max_current_a", "ramp_rate_a_per_s",
                    "compliance_voltage_v"):
            v = getattr(self, arg)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise bad(arg, f"= {v!r} must be a finite number > 0; fix the lamp record")
        if self.operating_current_a > self.max_current_a:
            raise bad("operating_current_a", f"= {self.operating_current_a} A is above "
                      f"max_current_a = {self.max_current_a} A; fix the certificate entry")
        if self.polarity not in ("+", "-"):
            raise bad("polarity", f"= {self.polarity!r}; use '+' or '-'")
        if not 0 < self.open_filament_fraction < 1:
            raise bad("open_filament_fraction", "must lie in (0, 1)")


@dataclass(frozen=True)
class LampEvent:
    lab_time_s: float
    lamp: str
    kind: str  # clamped, ramp_start, ramp_done, ramp_down, cancelled, fault, output_on, off
    message: str
    data: dict[str, float] = field(default_factory=dict)


def _transient(exc: BaseException) -> Recovery | None:
    """A supply write is retried after an instrument error, never after a refused setpoint."""
    if isinstance(exc, InvalidSetpoint) or not isinstance(exc, InstrumentError):
        return None
    return Recovery.RESYNC


def _any_instrument_error(exc: BaseException) -> Recovery | None:
    return Recovery.RESYNC if isinstance(exc, InstrumentError) else None


def _transient_readback_error(exc: BaseException) -> Recovery | None:
    # a supply the driver could not reach within its own reconnect window (station
    # ``reconnect_s``) is gone: asking again only multiplies that window — three 30 s waits
    # per dead supply held a stopping daemon past systemd's TimeoutStopSec
    if isinstance(exc, Disconnected | NotConnected):
        return None
    return _any_instrument_error(exc)


def read_supply_retrying(supply: PowerSupply, *, retries: int = 2,
                         pause_s: float = 0.05) -> SupplyReading:
    """A supply's readback outside any lamp controller (the dark step's check, restart
    reconciliation), repeated on a transient instrument error as
    :meth:`LampController.read_supply` does: a read is idempotent, and one refused or lost
    reply must not fail a run or leave a lamp unreconciled.  A supply the driver could not
    reach within its reconnect window is not asked again (:class:`Disconnected` at once)."""
    policy = RecoveryPolicy(supply.name, retries=retries, reconnect_s=0.0,
                            backoff_s=pause_s, backoff_max_s=pause_s)
    reading: SupplyReading = policy.run(supply.read, what="supply readback",
                                        classify=_transient_readback_error, pause=True)
    return reading


class LampController:
    """Runs one lamp on one supply channel.  Not re-entrant across threads: one caller drives
    it (the instrument's worker thread); ``close()`` and the cancel event may come from any
    thread."""

    def __init__(self, supply: PowerSupply, lamp: LampRecord, *, clock: LabClock,
                 cancel: threading.Event | None = None,
                 on_event: Callable[[LampEvent], None] | None = None,
                 step_interval_s: float = 0.5, wiring_polarity: Literal["+", "-"] = "+",
                 write_attempts: int = 5, register_atexit: bool = True,
                 interlock: Interlock | None = None):
        lamp.validate()
        if lamp.polarity != wiring_polarity:
            raise SafetyLimit(f"lamp {lamp.name!r} is certified for polarity {lamp.polarity!r}"
                              f" but the supply is wired {wiring_polarity!r}; rewire the lamp"
                              " socket before running it", device=supply.name)
        if not (math.isfinite(step_interval_s) and step_interval_s > 0):
            raise LampRecordError(f"step_interval_s={step_interval_s!r} must be > 0 lab s")
        self.supply = supply
        self.lamp = lamp
        self.clock = clock
        self.cancel = cancel or threading.Event()
        self.events: list[LampEvent] = []
        self.interlock = interlock
        self._on_event = on_event
        self._write_attempts = max(1, write_attempts)
        self._lock = threading.RLock()
        self._closing = False
        self._closed = threading.Event()  # set by close(): a ramp's wait wakes at once
        self._started = False
        self._output_on = False
        self._on_since: float | None = None
        self._burnt_s = float(lamp.burn_time_s)
        self._set_a = 0.0  # last current setpoint the supply acknowledged
        self._last_set_t = -math.inf
        res = supply.current_resolution_a
        self._res = res
        self.limit_a = self._floor(min(lamp.max_current_a, supply.max_current_a))
        # A step of whole resolution counts no larger than rate × interval; slow rates on
        # coarse supplies stretch the interval so one count is still within the rate.
        counts = math.floor(lamp.ramp_rate_a_per_s * step_interval_s / res + 1e-9)
        self.step_a = max(1, counts) * res
        self.step_interval_s = max(step_interval_s, self.step_a / lamp.ramp_rate_a_per_s)
        # a supply write or readback is tried ``write_attempts`` times in all (``retries`` =
        # write_attempts - 1), one step interval of lab time apart
        self.recovery = RecoveryPolicy(
            lamp.name, retries=self._write_attempts - 1, reconnect_s=0.0,
            backoff_s=self.step_interval_s, backoff_max_s=self.step_interval_s,
            clock=clock.now, sleep=clock.sleep)
        if lamp.compliance_voltage_v > supply.max_voltage_v:
            raise LampRecordError(f"lamp {lamp.name!r}: compliance_voltage_v = "
                                  f"{lamp.compliance_voltage_v} V is above what the supply "
                                  f"can set ({supply.max_voltage_v:g} V); use a bigger supply")
        self._atexit_ref: Callable[[], None] | None = None
        if register_atexit:
            ref = weakref.ref(self)

            def _at_exit() -> None:
                # a last resort only: the daemon ramps its lamps down before it closes the
                # drivers; here a closed driver's worker may refuse, so say so, never raise
                ctl = ref()
                if ctl is not None:
                    try:
                        ctl.close()
                    except Exception as exc:
                        log.error("%s: ramp-down at interpreter exit failed (%s); the lamp may"
                                  " still be lit at %g A", ctl.lamp.name, exc, ctl.current_set_a)

            self._atexit_ref = _at_exit
            atexit.register(_at_exit)

    # --- helpers ------------------------------------------------------------------------------
    def _floor(self, a: float) -> float:
        return math.floor(a / self._res + 1e-9) * self._res

    def _emit(self, kind: str, message: str, **data: float) -> None:
        ev = LampEvent(self.clock.now(), self.lamp.name, kind, message, dict(data))
        self.events.append(ev)
        if kind in ("clamped", "fault", "cancelled"):
            log.warning("%s: %s", self.lamp.name, message)
        if self._on_event is not None:
            self._on_event(ev)

    def _retrying(self, what: str, fn: Callable[[], object]) -> None:
        """Repeat an idempotent supply write until acknowledged, so a lost reply never makes
        the controller move on from a setpoint it is unsure of."""
        self.recovery.run(fn, what=what, classify=_transient, pause=True)

    def read_supply(self) -> SupplyReading:
        """The supply's readback, repeated on a transient instrument error (a read is
        idempotent): one lost or refused reply must not fail a lamp that is burning fine."""
        reading: SupplyReading = self.recovery.run(self.supply.read, what="supply readback",
                                                   classify=_any_instrument_error, pause=True)
        return reading

    def _write_current(self, a: float) -> None:
        self._retrying(f"set current {a:.6g} A", lambda: self.supply.set_current(a))
        self._set_a = a
        self._last_set_t = self.clock.now()

    def _set_output(self, on: bool) -> None:
        self._retrying(f"output {'on' if on else 'off'}", lambda: self.supply.set_output(on))
        if on and not self._output_on:
            self._on_since = self.clock.now()
        if not on:
            self._account_off()
        self._output_on = on

    def _account_off(self) -> None:
        if self._on_since is not None:
            self._burnt_s += self.clock.now() - self._on_since
            self._on_since = None
        self._output_on = False

    # --- public ------------------------------------------------------------------------------
    @property
    def burn_time_s(self) -> float:
        """Lab seconds this lamp has burnt, including the record's history."""
        with self._lock:
            extra = self.clock.now() - self._on_since if self._on_since is not None else 0.0
            return self._burnt_s + extra

    @property
    def burn_hours(self) -> float:
        return self.burn_time_s / 3600.0

    def snapshot(self) -> dict[str, object]:
        """What storage keeps per lamp (inventory burn hours, last state)."""
        return {"lamp": self.lamp.name, "kind": self.lamp.kind,
                "burn_time_s": self.burn_time_s, "output_on": self._output_on,
                "current_set_a": self._set_a, "lab_time_s": self.clock.now()}

    @property
    def current_set_a(self) -> float:
        return self._set_a

    @property
    def output_on(self) -> bool:
        return self._output_on

    def start(self) -> None:
        """Program compliance voltage and zero current, then switch the output on.

        A supply found already lit (the daemon restarted under a burning lamp) is adopted
        where it is, so the next change is a ramp from there rather than a step to zero; if
        it burns above the lamp's limit it is ramped down to the limit at once."""
        with self._lock:
            if self._closing:
                raise RampCancelled("controller is closed; build a new one", device=self.lamp.name)
            r = self.read_supply()  # one refused reply must not fail the light step
            if r.protection is not None:
                raise SupplyProtection(
                    f"supply reports {r.protection} tripped; find the cause and reset it at the"
                    f" supply before lighting {self.lamp.name!r}", device=self.supply.name)
            lit = r.output_on and max(r.current_set_a, r.current_a) > self._res / 2
            if lit and self.interlock is not None and not self._interlock_closed():
                # lit behind the open contact (it cut off a supply that stopped answering): no
                # lamp is in the circuit, so the supply goes to 0 A and off at once, no ramp,
                # before the contact closes again
                self._emit("fault", f"supply found on at {r.current_set_a:g} A behind the open "
                           f"interlock {self.interlock}; switching it off before closing it",
                           current_a=r.current_set_a)
                self._write_current(0.0)
                self._set_output(False)
                lit = False
            if lit:
                # In CV the lamp carries less than the setpoint: adopt what flows, before the
                # compliance voltage is raised, so raising it changes nothing.
                held = r.current_a if r.mode == "CV" else r.current_set_a
                self._output_on = True
                self._on_since = self.clock.now()
                self._write_current(max(0.0, round(held / self._res) * self._res))
                self._retrying("set compliance voltage",
                               lambda: self.supply.set_voltage(self.lamp.compliance_voltage_v))
                self._started = True
                self._emit("adopted", f"supply found lit at {self._set_a:g} A; taken over "
                           "without a step", current_a=self._set_a)
                if self._set_a > self.limit_a:
                    self._emit("clamped", f"adopted {self._set_a:g} A is above the lamp limit "
                               f"{self.lamp.max_current_a:g} A; ramping down to it")
                    self._ramp(self.limit_a, cancellable=False)
                return
            try:
                self._retrying("set compliance voltage",
                               lambda: self.supply.set_voltage(self.lamp.compliance_voltage_v))
                self._write_current(0.0)
                if self.interlock is not None:
                    self._close_interlock()  # at 0 A: the contact switches no current
                self._set_output(True)
            except Exception:
                # The output may have come on with the reply lost: leave it off (at 0 A).
                try:
                    self.supply.set_output(False)
                except Exception as exc:
                    log.error("%s: could not make sure the output is off: %s", self.lamp.name,
                              exc)
                    self._open_interlock_quietly()
                self._account_off()
                raise
            self._started = True
            self._emit("output_on", f"output on at {self.lamp.compliance_voltage_v} V "
                       "compliance, 0 A")

    def run_at_operating_current(self) -> float:
        return self.ramp_to(self.lamp.operating_current_a)

    def ramp_to(self, current_a: float) -> float:
        """Ramp the current to ``current_a`` (clamped to the lamp's limit); returns the
        current programmed at the end.  Raises :class:`InvalidSetpoint` for NaN/negative
        requests; on a fault or cancel the lamp is ramped down and the error raised."""
        try:
            requested = float(current_a)
        except (TypeError, ValueError):
            raise InvalidSetpoint(f"current_a={current_a!r} is not a number; pass amperes as "
                                  "a float", device=self.lamp.name) from None
        if not math.isfinite(requested):
            raise InvalidSetpoint(f"current_a={current_a!r} is not finite; pass amperes as a "
                                  "finite float", device=self.lamp.name)
        if requested < 0:
            raise InvalidSetpoint(f"current_a={requested} A is negative; lamp currents are "
                                  f"0…{self.limit_a:g} A (polarity is wiring)",
                                  device=self.lamp.name)
        with self._lock:
            if not self._started:
                self.start()
            target = self._floor(requested)
            if requested > self.limit_a:
                target = self.limit_a
                self._emit("clamped", f"requested {requested:g} A is above the lamp limit "
                           f"{self.lamp.max_current_a:g} A; clamped to {target:g} A",
                           requested_a=requested, clamped_a=target)
            try:
                self._ramp(target, cancellable=True)
            except BaseException as exc:
                self._emergency_ramp_down(exc)
                raise
            return self._set_a

    def _ramp(self, target: float, *, cancellable: bool) -> None:
        self._emit("ramp_start" if cancellable else "ramp_down",
                   f"ramp {self._set_a:g} → {target:g} A at ≤ "
                   f"{self.lamp.ramp_rate_a_per_s:g} A/s", from_a=self._set_a, to_a=target)
        while abs(target - self._set_a) > self._res / 2:
            if cancellable and (self.cancel.is_set() or self._closing):
                raise RampCancelled(f"ramp to {target:g} A cancelled at {self._set_a:g} A; "
                                    "lamp ramped down", device=self.lamp.name)
            wait = self._last_set_t + self.step_interval_s - self.clock.now()
            if wait > 0:
                if not cancellable:
                    self.clock.sleep(wait)  # a ramp down keeps the rate, whatever happens
                elif lab_wait(self.clock, wait, self.cancel, self._closed):
                    continue  # cancelled or closed meanwhile: the check above raises
            if target > self._set_a:
                nxt = min(target, self._set_a + self.step_a)
            else:
                nxt = max(target, self._set_a - self.step_a)
            nxt = max(0.0, round(nxt / self._res) * self._res)
            self._write_current(nxt)
            if cancellable:
                self._check_lamp()
        if cancellable:
            self._emit("ramp_done", f"at {self._set_a:g} A", current_a=self._set_a)

    def _check_lamp(self) -> None:
        """Open-filament and compliance detection on one readback."""
        r = self.read_supply()
        if self._started and self._output_on and not r.output_on:
            # Someone switched the output off at the supply (front panel, power cut).
            self._account_off()
            self._emit("fault", "output found off at the supply")
            raise LampFault(f"output of {self.lamp.name!r} was switched off outside the "
                            "controller; find out who and relight through the controller",
                            device=self.supply.name)
        if self._started and abs(r.current_set_a - self._set_a) > 1.5 * self._res + 1e-9:
            # The setpoint moved behind our back (front-panel knob): from here on ramps start
            # from what the supply really holds.
            theirs = max(0.0, round(r.current_set_a / self._res) * self._res)
            self._emit("fault", f"current setpoint changed at the supply: {self._set_a:g} → "
                       f"{theirs:g} A", ours_a=self._set_a, theirs_a=theirs)
            self._set_a = theirs
            raise LampFault(f"the current setpoint of {self.lamp.name!r} was changed at the "
                            f"supply to {theirs:g} A; lock the front panel while the daemon "
                            "runs the lamp", device=self.supply.name)
        if r.protection is not None:
            self._emit("fault", f"supply protection {r.protection} tripped")
            raise SupplyProtection(f"supply tripped {r.protection} while running "
                                   f"{self.lamp.name!r}; find the cause (wiring, lamp) and reset"
                                   " it at the supply", device=self.supply.name)
        floor_a = max(10 * self._res, 0.02 * self.lamp.max_current_a)
        if not r.output_on or r.current_set_a < floor_a:
            return
        at_compliance = (r.mode == "CV"
                         or r.voltage_v >= 0.98 * self.lamp.compliance_voltage_v)
        if not at_compliance:
            return
        if r.current_a < self.lamp.open_filament_fraction * r.current_set_a:
            self._raise_if_interlock_open(r)
            self._emit("fault", f"open filament: {r.current_a:.4g} A of {r.current_set_a:.4g}"
                       f" A set at {r.voltage_v:.4g} V (compliance)",
                       current_a=r.current_a, voltage_v=r.voltage_v)
            raise OpenFilament(f"lamp {self.lamp.name!r}: current collapsed to "
                               f"{r.current_a:.4g} A at {r.voltage_v:.4g} V compliance — open "
                               "filament; replace the lamp", device=self.supply.name)
        if r.current_a < 0.98 * r.current_set_a:
            self._emit("fault", f"compliance: {r.current_a:.4g} A of {r.current_set_a:.4g} A"
                       f" at {r.voltage_v:.4g} V", current_a=r.current_a, voltage_v=r.voltage_v)
            raise ComplianceReached(f"lamp {self.lamp.name!r}: voltage at compliance "
                                    f"{self.lamp.compliance_voltage_v:g} V with only "
                                    f"{r.current_a:.4g} A; check the lamp's wiring or raise "
                                    "compliance_voltage_v in its record", device=self.supply.name)

    def check(self) -> None:
        """Periodic health check while burning (raises and ramps down on a lamp fault)."""
        with self._lock:
            try:
                self._check_lamp()
            except LampFault as exc:
                self._emergency_ramp_down(exc)
                raise

    def _emergency_ramp_down(self, cause: BaseException) -> None:
        if isinstance(cause, RampCancelled):
            self._emit("cancelled", str(cause))
        try:
            self.ramp_down()
        except Exception as exc:  # the original error is what the caller must see
            log.error("%s: ramp-down after %r failed: %s", self.lamp.name, cause, exc)
            if isinstance(cause, Exception):
                cause.add_note(f"ramp-down afterwards also failed: {exc}")

    def ramp_down(self) -> None:
        """Ramp to zero at the lamp's rate (ignoring cancel), then switch the output off (and
        open the interlock).  A supply that stops answering on the way down (the recovery
        policy gave up) leaves the lamp lit — unless the lamp has an interlock: then the contact
        is opened, the lamp goes dark, and this returns normally (the event ``interlock_open``
        says why); the supply itself is switched off when it answers again (:meth:`start`,
        the daemon's start-up reconciliation)."""
        with self._lock:
            if not self._started:
                return
            try:
                self._ramp(0.0, cancellable=False)
                if self._output_on:
                    self._set_output(False)
            except InstrumentError as exc:
                if self.interlock is None:
                    raise
                self._cut_by_interlock(exc)
                return
            self._started = False
            self._emit("off", f"output off; burn time {self.burn_time_s:.1f} s",
                       burn_time_s=self.burn_time_s)
            if self.interlock is not None:
                self._open_interlock_quietly()

    # --- interlock ---------------------------------------------------------------------------
    def _raise_if_interlock_open(self, r: SupplyReading) -> None:
        """No current at compliance with an interlock: look at the contact before blaming the
        filament (an open contact looks exactly like an open filament from the supply)."""
        if self.interlock is None:
            return
        try:
            closed = bool(self.interlock.is_closed())
        except Exception as exc:  # cannot tell: the supply's picture stands
            log.warning("%s: could not read the interlock %s back (%s)", self.lamp.name,
                        self.interlock, exc)
            return
        if closed:
            return
        self._emit("fault", f"interlock {self.interlock} found open while burning: "
                   f"{r.current_a:.4g} A of {r.current_set_a:.4g} A", current_a=r.current_a)
        raise InterlockOpened(
            f"lamp {self.lamp.name!r}: no current at {r.voltage_v:.4g} V because its interlock "
            f"contact {self.interlock} was found open while it burned (the lamp is not the "
            "cause) — the relay board's watchdog opens every contact when the daemon sends no "
            "keep-alive for watchdog_s (a stalled or overloaded PC: raise [instruments.<board>] "
            "watchdog_s), or the board lost power", device=self.lamp.name)

    def _interlock_closed(self) -> bool:
        assert self.interlock is not None
        try:
            return bool(self.interlock.is_closed())
        except InstrumentError as exc:
            raise InterlockError(f"cannot read the interlock {self.interlock} of "
                                 f"{self.lamp.name!r} ({exc}); check the relay board before "
                                 "lighting the lamp", device=self.lamp.name) from exc

    def _close_interlock(self) -> None:
        assert self.interlock is not None
        try:
            self.interlock.close()
        except InstrumentError as exc:
            raise InterlockError(f"cannot close the interlock {self.interlock} of "
                                 f"{self.lamp.name!r} ({exc}); the lamp is not lit — check the "
                                 "relay board", device=self.lamp.name) from exc
        self._emit("interlock_closed", f"interlock {self.interlock} closed")

    def _open_interlock_quietly(self) -> None:
        if self.interlock is None:
            return
        try:
            self.interlock.open()
        except Exception as exc:  # the lamp is off already; the next start closes it anyway
            log.warning("%s: opening the interlock %s after the lamp went off failed: %s",
                        self.lamp.name, self.interlock, exc)

    def _cut_by_interlock(self, cause: InstrumentError) -> None:
        """The supply does not answer: open the contact in series with the lamp."""
        assert self.interlock is not None
        held = self._set_a
        try:
            self.interlock.open()
        except Exception as exc:
            self._emit("fault", f"supply unreachable ({cause}) and the interlock "
                       f"{self.interlock} did not open ({exc}); the lamp may still be lit")
            cause.add_note(f"opening the interlock {self.interlock} failed too: {exc}; the "
                           "lamp may still be lit — switch its supply off by hand")
            raise cause from exc
        self._account_off()
        self._started = False
        self._emit("interlock_open", f"supply unreachable ({cause}); interlock "
                   f"{self.interlock} opened at {held:g} A set: the lamp is dark, the supply "
                   f"may still be on; burn time {self.burn_time_s:.1f} s",
                   current_a=held, burn_time_s=self.burn_time_s)
        log.error("%s: supply unreachable (%s); interlock %s opened — the lamp is dark, its "
                  "supply may still be on until it answers again", self.lamp.name, cause,
                  self.interlock)

    def close(self) -> None:
        """Ramp down (if lit) and stop; idempotent, safe from atexit and other threads."""
        self._closing = True
        self._closed.set()
        with self._lock:
            try:
                self.ramp_down()
            finally:
                if self._atexit_ref is not None:
                    atexit.unregister(self._atexit_ref)
                    self._atexit_ref = None

    def __enter__(self) -> LampController:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
