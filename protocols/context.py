"""What a step may use while it runs: instruments (interfaces only), the lab clock, the run's
durable state, calibration records, the lamp inventory, and the journal/operator/checkpoint hooks
the sequencer provides.

Steps never see the storage, the REST API or a concrete driver.  The sequencer
(``spherelab.daemon.sequencer``) builds one :class:`StepContext` per run and fills the hooks:
``journal`` commits a row before it returns (durable journal), ``operator`` blocks until the
operator confirms (or the run is aborted), ``pause_point`` holds while the run is paused and
raises :class:`RunAborted` once it is aborted.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, cast

from spherelab.drivers.clock import LabClock
from spherelab.drivers.errors import DeviceError, InstrumentError, Overrange
from spherelab.drivers.lamp_controller import (
    LampController,
    LampRecord,
    RelayInterlock,
    lab_wait,
    parse_interlock,
)

from .instruments import Instruments


class DefinitionError(ValueError):
    """A protocol definition, a run's parameters or the station data a step relies on (a
    lamp's table, its wiring) are wrong; the message names the key and the fix.  Not a
    wire-protocol error: that is :class:`spherelab.drivers.errors.ProtocolError`."""


class StepFailed(RuntimeError):
    """A step could not do its job (the run fails); the message says what and what to do."""


class RunAborted(Exception):
    """The run was aborted by the operator; lamps are ramped down by the sequencer."""


class BurnHoursExceeded(StepFailed):
    """A standard lamp is past its certificate's burn-hour limit: refuse to light it."""


class CalibrationMissing(StepFailed):
    """A calibration record a step needs is not on file."""


class WatcherTripped(StepFailed):
    """A watcher rule failed the run (lamp current out of band, supply protection, ambient)."""


@dataclass
class WatchRules:
    """Watcher rules (station ``[watchers]`` overridden by run parameters)."""

    current_band_rel: float = 0.005  # |I − I_set| / I_set beyond this fails the run
    ambient_c: float = 25.0
    ambient_tolerance_c: float = 1.0
    ambient_policy: str = "flag"  # "hold" (wait until back in band) or "flag" (record, go on)
    ambient_hold_max_s: float = 3600.0
    ambient_poll_s: float = 60.0
    watch_interval_s: float = 30.0  # lab seconds between watcher rounds

    @classmethod
    def from_mapping(cls, *sources: dict[str, Any]) -> WatchRules:
        rules = cls()
        for src in sources:
            for key, value in (src or {}).items():
                if hasattr(rules, key):
                    setattr(rules, key, type(getattr(rules, key))(value))
        if rules.ambient_policy not in ("hold", "flag"):
            raise DefinitionError(f"ambient_policy={rules.ambient_policy!r}; use 'hold' or 'flag'")
        return rules


Journal = Callable[..., int]


@dataclass
class StepContext:
    instruments: Instruments  # interface proxies (the daemon's) or a test's fakes
    clock: LabClock
    parameters: dict[str, Any]
    state: dict[str, Any]
    calibrations: dict[str, dict[str, Any]]
    lamp_table: dict[str, dict[str, Any]]  # station [lamps] + inventory, by lamp name
    journal: Journal  # journal(quantity, value, unit=, kind=, instrument=, extra=) -> seq
    operator: Callable[[str, str | None], None]  # ask (prompt, mount) and wait for confirm
    pause_point: Callable[[], None]
    alarm: Callable[[str, str, dict[str, Any]], None]
    mounter: Callable[[str | None], None] | None = None  # unattended rigs: mount by itself
    cancel: threading.Event = field(default_factory=threading.Event)
    rules: WatchRules = field(default_factory=WatchRules)
    step_name: str = ""
    burn_hours: Callable[[str, float], None] | None = None  # add burnt hours to the inventory
    controllers: dict[str, LampController] = field(default_factory=dict)
    lamp_names: dict[str, str] = field(default_factory=dict)  # channel -> lamp lit on it
    last_watch_s: float = -math.inf
    scratch: dict[Any, Any] = field(default_factory=dict)  # in-memory only (images, LUTs)
    # the run's content-addressed file store: put(data, name, media_type) -> sha256 and
    # get(sha256) -> bytes; images a later step needs survive a crash this way
    put_file: Callable[[bytes, str, str], str] | None = None
    get_file: Callable[[str], bytes] | None = None
    # a stored calibration record by id: (metadata as GET /calibrations lists it, payload
    # bytes); raises LookupError for an unknown id
    calibration_record: Callable[[int], tuple[dict[str, Any], bytes]] | None = None
    # ``with ctx.computing():`` around a sampling step's analysis (a pipeline, a fit): the
    # sequencer runs sampling steps under the real-time scheduler when the daemon may, and
    # this block under the normal one again (decision 0019); outside the daemon it does nothing
    computing: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext

    # --- journal ------------------------------------------------------------------------------
    def record(self, quantity: str, value: float | None, unit: str = "", *,
               instrument: str | None = None, kind: str = "reading",
               extra: dict[str, Any] | None = None) -> int:
        if value is not None and not math.isfinite(value):
            extra = {**(extra or {}), "non_finite": repr(value)}
            value = None
        return self.journal(quantity, value, unit=unit, kind=kind, instrument=instrument,
                            extra=extra or {}, lab_time_s=self.clock.now())

    def wait(self, lab_seconds: float, *, poll_s: float = 60.0) -> None:
        """Wait on the lab clock in slices, holding at pause and leaving at abort or stop.

        The wait wakes at once when ``cancel`` is set (abort, daemon stop): a 10-minute
        warm-up must not hold a stopping daemon, with the lamp lit, for its next minute."""
        end = self.clock.now() + max(0.0, lab_seconds)
        while True:
            self.pause_point()
            self._leave_if_cancelled()
            left = end - self.clock.now()
            if left <= 0:
                return
            if lab_wait(self.clock, min(left, poll_s), self.cancel):
                continue  # the pause point says why (aborted, shutting down)
            self.watch()

    def _leave_if_cancelled(self) -> None:
        # the sequencer stores the abort (or sets its stop) before it sets cancel, so the
        # pause point asked again raises what it was (ShuttingDown for a stop, which leaves the
        # run resumable): asked before the cancel was set, it may have found neither yet. A
        # cancel nobody explained still ends the wait
        if self.cancel.is_set():
            self.pause_point()
            raise RunAborted()

    # --- lamps -------------------------------------------------------------------------------
    def lamp_record(self, name: str) -> tuple[LampRecord, str]:
        """(LampRecord, supply channel) for a lamp, from the station lamp table and, for a
        standard lamp, its certificate record."""
        entry = dict(self.lamp_table.get(name, {}))
        cert = self.calibrations.get(f"standard_lamp.{name}")
        kind = entry.get("kind") or ("standard" if cert else None)
        if kind is None:
            raise DefinitionError(f"lamp {name!r} is neither in the station's [lamps] nor has a "
                                "certificate; add [lamps." + name + "] with kind, "
                                "rated_current_a and compliance_voltage_v")
        if kind == "standard":
            if cert is None:
                raise CalibrationMissing(f"standard lamp {name!r} has no certificate record "
                                         f"(standard_lamp.{name}); add it to [calibrations]")
            current = float(entry.get("certificate_current_a", cert["certified_current_a"]))
            volts = float(entry.get("compliance_voltage_v",
                                    1.25 * float(cert.get("certified_voltage_v", 0.0)) or 30.0))
            rate = float(entry.get("ramp_rate_a_per_s", 0.1))
        else:
            try:
                current = float(entry.get("rated_current_a") or entry["certificate_current_a"])
                volts = float(entry["compliance_voltage_v"])
            except KeyError as exc:
                raise DefinitionError(f"[lamps.{name}] lacks {exc.args[0]}; add rated_current_a "
                                    "and compliance_voltage_v") from None
            rate = float(entry.get("ramp_rate_a_per_s", 0.05))
        record = LampRecord(
            name=name,  # the tungsten lamps beside the standard run with its ramp discipline
            kind="standard" if kind in ("external", "beam") else kind,  # type: ignore[arg-type]
            operating_current_a=current,
            max_current_a=float(entry.get("max_current_a", current * 1.05)),
            ramp_rate_a_per_s=rate, compliance_voltage_v=volts,
            polarity=cast("Literal['+', '-']",
                          str(entry.get("polarity", cert.get("polarity", "+") if cert else "+"))),
        )
        default_channel = {"standard": "supply_std", "dut": "supply_dut",
                           "auxiliary": "supply_aux", "external": "supply_ref",
                           "beam": "supply_std"}.get(kind)
        if default_channel is None and "channel" not in entry:
            raise DefinitionError(f"[lamps.{name}] kind={kind!r} is not a lamp kind; use "
                                  "standard, dut, auxiliary, external or beam")
        return record, str(entry.get("channel", default_channel))

    def check_burn_hours(self, name: str) -> None:
        entry = self.lamp_table.get(name, {})
        cert = self.calibrations.get(f"standard_lamp.{name}", {})
        limit = entry.get("max_burn_hours", cert.get("max_burn_hours"))
        hours = entry.get("burn_hours", cert.get("certified_burn_hours", 0.0))
        if limit is not None and hours is not None and float(hours) >= float(limit):
            raise BurnHoursExceeded(
                f"standard lamp {name!r} has {float(hours):.1f} burn hours, past its "
                f"certificate's limit of {float(limit):.1f} h; recalibrate or retire the lamp "
                "before using it")

    def light(self, name: str, current_a: float | None = None) -> LampController:
        """Ramp a lamp up through the lamp controller (the only way protocols light lamps)."""
        record, channel = self.lamp_record(name)
        if record.kind == "standard":
            self.check_burn_hours(name)
        supply = self.instruments.supplies.get(channel)
        if supply is None:
            raise DefinitionError(f"lamp {name!r} is wired to {channel!r}, which the station "
                                "does not have; fix [lamps." + name + "] channel")
        relay = self.lamp_table.get(name, {}).get("relay")
        if relay is not None:  # a lamp switched by a relay contact (unattended rigs)
            if self.instruments.relay is None:
                raise DefinitionError(f"lamp {name!r} is switched by relay {relay}, but the "
                                    "station has no relay board; add [instruments.relay]")
            self.instruments.relay.set_relay(int(relay), True)
        ctl = self.controllers.get(channel)
        if ctl is not None and ctl.lamp.name != name:
            self.extinguish(channel)
            ctl = None
        if ctl is None:
            ctl = LampController(supply, record, clock=self.clock, cancel=self.cancel,
                                 register_atexit=True, interlock=self.interlock_of(name))
            self.controllers[channel] = ctl
        self.lamp_names[channel] = name
        target = record.operating_current_a if current_a is None else float(current_a)
        if current_a is None and record.kind == "standard":
            # the controller floors to the supply's resolution; ask half a step more so the
            # certified current is met to the nearest step (Φ ∝ I^≈6: a floored 3.2 A on a
            # 10 A / 52428-step supply reads 0.03 % low)
            target = min(target + 0.5 * float(supply.current_resolution_a),
                         record.max_current_a)
        self.record("lamp_ramp", target, "A", instrument=channel,
                    kind="note", extra={"lamp": name, "phase": "up"})
        ctl.ramp_to(target)
        self.state.setdefault("lit", {})[channel] = {"lamp": name, "current_a": target,
                                                     "step": self.step_name,
                                                     "since_s": self.clock.now()}
        return ctl

    def interlock_of(self, name: str) -> RelayInterlock | None:
        """The contact in series with the lamp (``[lamps.NAME] interlock = "BOARD:N"``); a
        lamp without one is lit with a warning in the journal and the result's flags."""
        spec = self.lamp_table.get(name, {}).get("interlock")
        if spec is None:
            warned = self.state.setdefault("no_interlock", [])
            if name not in warned:
                warned.append(name)
                message = (f"lamp {name!r} has no interlock: if its supply stops answering it "
                           "stays lit; declare [lamps." + name + "] interlock = \"BOARD:N\"")
                self.record("warning.no_interlock", None, kind="note",
                            extra={"lamp": name, "message": message})
                self.state.setdefault("flags", []).append(
                    {"step": self.step_name, "flag": "no_interlock", "message": message})
            return None
        try:
            board, n = parse_interlock(spec)
        except ValueError as exc:
            raise DefinitionError(f"[lamps.{name}] {exc}") from None
        relays = getattr(self.instruments, "relays", None) or {}
        proxy = relays.get(board)
        if proxy is None:
            raise DefinitionError(f"[lamps.{name}] interlock = {spec!r}: the station has no "
                                  f"relay board {board!r}; add [instruments.{board}] (a relay)")
        return RelayInterlock(proxy, n, name=f"{board}:{n}")

    def extinguish(self, channel: str) -> None:
        ctl = self.controllers.get(channel)
        name = self.lamp_names.get(channel)
        if ctl is not None:
            # raises if the supply cannot be reached and no interlock cut the lamp off: the
            # lamp stays registered
            ctl.close()
            cut = [e for e in ctl.events if e.kind == "interlock_open"]
            if cut:
                self.alarm("interlock_open", cut[-1].message,
                           {"channel": channel, "lamp": name or ""})
        self.controllers.pop(channel, None)
        self.lamp_names.pop(channel, None)
        if ctl is not None:
            burnt_h = (ctl.burn_time_s - ctl.lamp.burn_time_s) / 3600.0
            # the inventory first: a journal that cannot be written must not lose the hours
            if self.burn_hours is not None and name is not None and burnt_h > 0:
                self.burn_hours(name, burnt_h)
            self.record("lamp_ramp", 0.0, "A", instrument=channel, kind="note",
                        extra={"lamp": name, "phase": "down", "burn_h": burnt_h})
            relay = self.lamp_table.get(name or "", {}).get("relay")
            if relay is not None and self.instruments.relay is not None:
                self.instruments.relay.set_relay(int(relay), False)
        self.state.get("lit", {}).pop(channel, None)

    def extinguish_all(self) -> None:
        for channel in list(self.controllers):
            self.extinguish(channel)

    # --- watchers -----------------------------------------------------------------------------
    def watch(self, *, force: bool = False) -> None:
        """Every lit lamp in band and unprotected; ambient temperature by rule (at most every
        ``rules.watch_interval_s`` lab seconds unless ``force``)."""
        now = self.clock.now()
        if not force and now - self.last_watch_s < self.rules.watch_interval_s:
            return
        self.last_watch_s = now
        for channel, ctl in list(self.controllers.items()):
            if not ctl.output_on or ctl.current_set_a <= 0:
                continue
            try:
                ctl.check()  # open filament / compliance: the controller ramps down and raises
                r = ctl.read_supply()
            except InstrumentError as exc:
                self.alarm("lamp_fault", str(exc), {"channel": channel})
                # whatever failed, the lamp goes down now (a no-op if the controller already
                # ramped it down); if even that fails the controller stays registered, so the
                # run's final clean-up tries again
                try:
                    self.extinguish(channel)
                except Exception as down_exc:
                    exc.add_note(f"ramp-down after the fault failed too: {down_exc}")
                raise WatcherTripped(f"{channel}: {exc}") from exc
            if r.protection is not None:
                self.alarm("supply_protection", f"{channel} tripped {r.protection}",
                           {"channel": channel})
                self.extinguish(channel)
                raise WatcherTripped(f"{channel}: supply protection {r.protection} tripped; "
                                     "check the lamp and the wiring, then resume")
            set_a = ctl.current_set_a
            band = self.rules.current_band_rel * set_a
            if abs(r.current_a - set_a) > band + 1e-12:
                self.alarm("lamp_current", f"{channel} at {r.current_a:.5g} A, set "
                           f"{set_a:.5g} A", {"channel": channel})
                self.extinguish(channel)
                raise WatcherTripped(
                    f"{channel}: lamp current {r.current_a:.5g} A is outside "
                    f"{set_a:.5g} A ± {100 * self.rules.current_band_rel:g} %; "
                    "check the supply and the lamp")
        self.check_ambient()

    def ambient(self) -> tuple[float, float | None] | None:
        climate = self.instruments.climate
        if climate is None:
            return None
        reading = climate.read()
        return reading.temperature_c, reading.humidity_pct

    def check_ambient(self) -> None:
        amb = self.ambient()
        if amb is None:
            return
        rules = self.rules
        deviation = abs(amb[0] - rules.ambient_c)
        if deviation <= rules.ambient_tolerance_c:
            return
        message = (f"ambient {amb[0]:.2f} °C outside {rules.ambient_c:g} ± "
                   f"{rules.ambient_tolerance_c:g} °C")
        self.alarm("ambient", message, {"temperature_c": amb[0]})
        if rules.ambient_policy == "flag":
            self.state.setdefault("flags", []).append(
                {"step": self.step_name, "flag": "ambient", "message": message})
            return
        held_until = self.clock.now() + rules.ambient_hold_max_s
        while self.clock.now() < held_until:
            self.pause_point()
            self._leave_if_cancelled()
            if lab_wait(self.clock, rules.ambient_poll_s, self.cancel):
                continue  # the pause point says why
            amb = self.ambient()
            if amb is not None and abs(amb[0] - rules.ambient_c) <= rules.ambient_tolerance_c:
                self.record("ambient_back_in_band", amb[0], "°C", kind="note")
                return
        raise WatcherTripped(f"{message} for longer than {rules.ambient_hold_max_s:g} lab s; "
                             "fix the lab's climate control and resume the run")

    # --- photometer --------------------------------------------------------------------------
    def photometer_burst(self, n: int, quantity: str) -> list[float]:
        """``n`` photocurrent readings in one journal row; overrange → autorange, retry once."""
        phot = self.instruments.photometer
        overranges = device_errors = 0
        while True:
            try:
                burst = phot.read_burst(int(n))
                break
            except Overrange as exc:
                overranges += 1
                self.alarm("photometer_overrange", str(exc), {"attempt": overranges})
                if overranges == 2:
                    raise StepFailed(f"photometer over range even with autorange: {exc}; "
                                     "lower the lamp current or use a larger range") from exc
                phot.configure(autorange=True)
            except DeviceError as exc:
                # the driver drained the instrument's error queue; a burst is repeatable, so
                # one error reply (a dropped trigger, a queue overflow) costs a retry, and only
                # an instrument that keeps refusing fails the step
                device_errors += 1
                self.record("photometer_device_error", None, kind="note",
                            instrument="photometer",
                            extra={"message": str(exc), "code": exc.code,
                                   "attempt": device_errors})
                if device_errors > 2:
                    raise
        values = [r.current_a for r in burst.readings]
        self.record(quantity, burst.statistics.mean_a, "A", instrument="photometer",
                    extra={"readings_a": values, "sdev_a": burst.statistics.sdev_a,
                           "n": len(values)})
        return values

    def supply_snapshot(self, channel: str, quantity: str) -> dict[str, float]:
        ctl = self.controllers.get(channel)
        # through the lamp's controller when it is lit: its readback rides out a lost reply
        r = ctl.read_supply() if ctl is not None else self.instruments.supplies[channel].read()
        out = {"voltage_v": r.voltage_v, "current_a": r.current_a,
               "power_w": r.voltage_v * r.current_a}
        self.record(quantity, out["power_w"], "W", instrument=channel,
                    extra={"voltage_v": r.voltage_v, "current_a": r.current_a,
                           "mode": r.mode, "protection": r.protection})
        return out
