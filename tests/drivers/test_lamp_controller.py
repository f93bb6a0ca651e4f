"""Lamp controller against an in-memory supply (no wire): limits, ramps, cancel, faults,
burn time.  The wire-level version with the virtual lab is tests/hil/test_lamp_safety.py."""

from __future__ import annotations

import itertools
import math
import threading

import pytest

from spherelab.drivers.errors import DeviceError, InstrumentTimeout, SafetyLimit
from spherelab.drivers.lamp_controller import (
    ComplianceReached,
    LampController,
    LampRecord,
    LampRecordError,
    OpenFilament,
    RampCancelled,
    read_supply_retrying,
)
from spherelab.drivers.supply import (
    InvalidSetpoint,
    PowerSupply,
    SupplyHealth,
    SupplyIdentity,
    SupplyReading,
    check_setpoint,
)
from spherelab.simulators.clock import ManualClock

RES = 10.0 / 0xCCCC  # an EA 10 A unit's resolution


class MemorySupply(PowerSupply):
    """A supply with a resistive lamp (R ohm) and a log of (lab time, on, I_set)."""

    def __init__(self, clock: ManualClock, r_ohm: float = 8.0):
        self.name = "mem"
        self.clock = clock
        self.r_ohm = r_ohm
        self.on = False
        self.v_set = 0.0
        self.i_set = 0.0
        self.open = False
        self.log: list[tuple[float, bool, float]] = []
        self.fail_next: list[Exception] = []
        self.writes = 0

    def _maybe_fail(self) -> None:
        if self.fail_next:
            raise self.fail_next.pop(0)

    def connect(self) -> SupplyIdentity:
        return self.identity

    def close(self) -> None:
        pass

    @property
    def identity(self) -> SupplyIdentity:
        return SupplyIdentity("test", "mem", "1", "1", 42.0, 10.0, 160.0)

    def set_current(self, current_a: float) -> float:
        a = check_setpoint("current_a", current_a, self.max_current_a, "A")
        self._maybe_fail()
        self.writes += 1
        self.i_set = round(a / RES) * RES
        self.log.append((self.clock.now(), self.on, self.i_set))
        return self.i_set

    def set_voltage(self, voltage_v: float) -> float:
        self._maybe_fail()
        self.v_set = voltage_v
        return voltage_v

    def set_output(self, on: bool) -> None:
        self._maybe_fail()
        self.on = on
        self.log.append((self.clock.now(), self.on, self.i_set))

    def read(self) -> SupplyReading:
        if not self.on:
            return SupplyReading(False, self.v_set, self.i_set, 0, 0, 0, "off", None, True)
        if self.open:
            return SupplyReading(True, self.v_set, self.i_set, self.v_set, 0.0, 0.0, "CV",
                                 None, True)
        v = self.i_set * self.r_ohm
        if v <= self.v_set:
            return SupplyReading(True, self.v_set, self.i_set, v, self.i_set, v * self.i_set,
                                 "CC", None, True)
        i = self.v_set / self.r_ohm
        return SupplyReading(True, self.v_set, self.i_set, self.v_set, i, self.v_set * i, "CV",
                             None, True)

    @property
    def current_resolution_a(self) -> float:
        return RES

    @property
    def max_current_a(self) -> float:
        return 10.2

    @property
    def max_voltage_v(self) -> float:
        return 42.8

    def health(self) -> SupplyHealth:
        return SupplyHealth(True, 0, 0, None)


STD = LampRecord(name="std_1", kind="standard", operating_current_a=2.9, max_current_a=3.0,
                 ramp_rate_a_per_s=0.1, compliance_voltage_v=30.0)


def make(lamp: LampRecord = STD, **kw):
    clock = ManualClock()
    sup = MemorySupply(clock)
    ctl = LampController(sup, lamp, clock=clock, register_atexit=False, **kw)
    return ctl, sup, clock


def steps_ok(log, rate, limit):
    """Every change of current is within rate × elapsed lab time and below the limit."""
    for (t0, _, i0), (t1, _, i1) in itertools.pairwise(log):
        assert i1 <= limit + 1e-12
        assert abs(i1 - i0) <= rate * (t1 - t0) + 1e-9, (t0, i0, t1, i1)


def test_ramp_reaches_certified_current_at_the_rate():
    ctl, sup, clock = make()
    assert ctl.run_at_operating_current() == pytest.approx(2.9, abs=RES)
    steps_ok(sup.log, 0.1, 3.0)
    # 2.9 A at 0.1 A/s takes at least 29 lab seconds
    assert clock.now() >= 29.0 - 1e-9
    assert sup.log[0] == (0.0, False, 0.0)  # current zero before the output went on
    assert sup.log[1][1] is True and sup.log[1][2] == 0.0


def test_request_above_limit_is_clamped_and_reported():
    events = []
    ctl, sup, _ = make(on_event=events.append)
    got = ctl.ramp_to(7.5)
    assert got <= 3.0 and got == pytest.approx(3.0, abs=RES)
    assert max(i for _, _, i in sup.log) <= 3.0
    clamped = [e for e in events if e.kind == "clamped"]
    assert clamped and clamped[0].data["requested_a"] == 7.5
    assert "clamped to" in clamped[0].message


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.5, "abc", None])
def test_invalid_requests_are_typed_errors_and_write_nothing(bad):
    ctl, sup, _ = make()
    with pytest.raises(InvalidSetpoint, match="current_a"):
        ctl.ramp_to(bad)
    assert sup.writes == 0


def test_ramp_down_reverses_at_the_rate_and_switches_off():
    ctl, sup, _ = make()
    ctl.ramp_to(2.0)
    ctl.ramp_down()
    steps_ok(sup.log, 0.1, 3.0)
    assert sup.on is False and sup.i_set == 0.0


def test_cancel_between_steps_ramps_down_and_raises():
    clock = ManualClock()
    sup = MemorySupply(clock)
    cancel = threading.Event()

    class CancelAfter:
        def __init__(self, n):
            self.n = n

        def now(self):
            return clock.now()

        def sleep(self, s):
            self.n -= 1
            if self.n == 0:
                cancel.set()
            clock.sleep(s)

    ctl = LampController(sup, STD, clock=CancelAfter(10), cancel=cancel, register_atexit=False)
    with pytest.raises(RampCancelled):
        ctl.ramp_to(2.9)
    assert sup.on is False and sup.i_set == 0.0
    peak = max(i for _, _, i in sup.log)
    assert 0 < peak < 2.9  # stopped part way
    steps_ok(sup.log, 0.1, 3.0)
    assert any(e.kind == "cancelled" for e in ctl.events)


def test_open_filament_detected_ramps_down_and_raises():
    ctl, sup, _ = make()
    ctl.ramp_to(1.0)
    sup.open = True
    with pytest.raises(OpenFilament, match="open filament"):
        ctl.ramp_to(2.0)
    assert sup.on is False and sup.i_set == 0.0
    steps_ok(sup.log, 0.1, 3.0)


def test_check_while_burning_detects_open_filament():
    ctl, sup, _ = make()
    ctl.ramp_to(1.0)
    ctl.check()  # healthy: no error
    sup.open = True
    with pytest.raises(OpenFilament):
        ctl.check()
    assert sup.on is False


def test_compliance_reached_is_a_typed_error():
    lamp = LampRecord("dut", "dut", 0.5, 3.0, 0.5, compliance_voltage_v=12.0)
    ctl, sup, _ = make(lamp)
    # 8 Ω: 12 V compliance allows 1.5 A; asking 2.5 A rides at compliance short of current
    with pytest.raises(ComplianceReached, match="compliance"):
        ctl.ramp_to(2.5)
    assert sup.on is False and isinstance(ComplianceReached("x"), SafetyLimit)


def test_burn_time_counts_lab_seconds_with_output_on():
    lamp = LampRecord(**{**STD.__dict__, "burn_time_s": 3600.0})
    ctl, sup, clock = make(lamp)
    ctl.ramp_to(1.0)
    t_on = sup.log[1][0]
    clock.advance(100.0)
    mid = ctl.burn_time_s
    assert mid == pytest.approx(3600.0 + clock.now() - t_on)
    ctl.ramp_down()
    t_off = sup.log[-1][0]
    clock.advance(500.0)  # output off: no more burn
    assert ctl.burn_time_s == pytest.approx(3600.0 + t_off - t_on)


def test_transient_write_failures_are_retried_without_skipping_a_step():
    ctl, sup, _ = make()
    ctl.ramp_to(0.5)
    sup.fail_next = [InstrumentTimeout("lost"), InstrumentTimeout("lost")]
    ctl.ramp_to(1.0)
    steps_ok(sup.log, 0.1, 3.0)
    assert sup.i_set == pytest.approx(1.0, abs=RES)


def test_persistent_failure_raises_after_attempting_ramp_down():
    ctl, sup, _ = make(write_attempts=2)
    ctl.ramp_to(0.5)
    sup.fail_next = [InstrumentTimeout("gone")] * 2
    with pytest.raises(InstrumentTimeout):
        ctl.ramp_to(1.0)
    # the failures were used up by the ramp; the ramp-down afterwards succeeded
    assert sup.on is False and sup.i_set == 0.0
    steps_ok(sup.log, 0.1, 3.0)


def test_context_manager_and_close_ramp_down():
    clock = ManualClock()
    sup = MemorySupply(clock)
    with LampController(sup, STD, clock=clock, register_atexit=False) as ctl:
        ctl.ramp_to(1.5)
    assert sup.on is False and sup.i_set == 0.0
    steps_ok(sup.log, 0.1, 3.0)
    ctl.close()  # idempotent
    with pytest.raises(RampCancelled):
        ctl.ramp_to(1.0)


def test_close_from_another_thread_stops_a_running_ramp():
    clock = ManualClock()
    sup = MemorySupply(clock)
    started = threading.Event()
    release = threading.Event()

    class GatedClock:
        def now(self):
            return clock.now()

        def sleep(self, s):
            started.set()
            release.wait(5)
            clock.sleep(s)

    ctl = LampController(sup, STD, clock=GatedClock(), register_atexit=False)
    errors = []

    def run():
        try:
            ctl.ramp_to(2.9)
        except RampCancelled as exc:
            errors.append(exc)

    th = threading.Thread(target=run)
    th.start()
    started.wait(5)
    closer = threading.Thread(target=ctl.close)
    closer.start()
    release.set()
    th.join(5)
    closer.join(5)
    assert errors and sup.on is False and sup.i_set == 0.0


def test_atexit_hook_registered_and_removed(monkeypatch):
    import atexit

    registered = []
    monkeypatch.setattr(atexit, "register", lambda fn: registered.append(fn) or fn)
    monkeypatch.setattr(atexit, "unregister", lambda fn: registered.remove(fn))
    clock = ManualClock()
    sup = MemorySupply(clock)
    ctl = LampController(sup, STD, clock=clock)
    ctl.ramp_to(0.3)
    assert len(registered) == 1
    registered[0]()  # what the interpreter would run at exit: ramps down
    assert sup.on is False and sup.i_set == 0.0
    assert registered == []


def test_polarity_mismatch_refuses_to_run():
    with pytest.raises(SafetyLimit, match="rewire"):
        make(wiring_polarity="-")


@pytest.mark.parametrize("field, value", [("max_current_a", float("nan")),
                                          ("ramp_rate_a_per_s", 0.0),
                                          ("operating_current_a", 3.5),
                                          ("compliance_voltage_v", -1.0),
                                          ("polarity", "x")])
def test_bad_lamp_records_are_refused(field, value):
    lamp = LampRecord(**{**STD.__dict__, field: value})
    with pytest.raises(LampRecordError, match=field):
        make(lamp)


def test_compliance_above_supply_rating_is_refused():
    lamp = LampRecord(**{**STD.__dict__, "compliance_voltage_v": 60.0})
    with pytest.raises(LampRecordError, match="compliance_voltage_v"):
        make(lamp)


def test_slow_rate_on_a_coarse_supply_stretches_the_interval():
    # 1 mA/s with 0.19 mA resolution: steps of whole counts, never faster than the rate
    lamp = LampRecord("dut", "dut", 0.01, 0.02, 0.001, 30.0)
    ctl, sup, _ = make(lamp)
    ctl.ramp_to(0.005)
    steps_ok(sup.log, 0.001, 0.02)
    assert ctl.step_interval_s >= ctl.step_a / 0.001 - 1e-12
    assert math.isclose(ctl.current_set_a, 0.005, abs_tol=RES)


def test_a_lit_supply_is_adopted_and_ramped_from_where_it_is():
    ctl, sup, _ = make()
    sup.v_set, sup.i_set, sup.on = 30.0, round(2.0 / RES) * RES, True
    sup.log.append((0.0, True, sup.i_set))
    ctl.ramp_to(1.0)
    steps_ok(sup.log, 0.1, 3.0)  # no step from 2 A to 0 A at start
    assert ctl.events[0].kind == "adopted"
    ctl.close()
    steps_ok(sup.log, 0.1, 3.0)
    assert sup.on is False


def test_an_adopted_lamp_above_its_limit_is_ramped_down_to_it():
    ctl, sup, _ = make()
    sup.v_set, sup.i_set, sup.on = 40.0, round(3.5 / RES) * RES, True
    sup.log.append((0.0, True, sup.i_set))
    ctl.start()
    assert ctl.current_set_a <= 3.0
    steps_ok(sup.log, 0.1, 3.5 + RES)  # down to the limit at the rate, never a jump
    assert [e.kind for e in ctl.events][:2] == ["adopted", "clamped"]


def test_adoption_in_cv_takes_the_flowing_current_not_the_setpoint():
    ctl, sup, _ = make()
    sup.r_ohm = 10.0
    sup.v_set, sup.i_set, sup.on = 10.0, 2.5, True  # CV: only 1 A flows
    ctl.start()
    assert ctl.current_set_a == pytest.approx(1.0, abs=RES)
    assert sup.read().current_a == pytest.approx(1.0, abs=RES)  # raising compliance: no jump


def test_tripped_protection_refuses_to_light_and_stops_a_running_lamp():
    from spherelab.drivers.lamp_controller import SupplyProtection

    class Tripping(MemorySupply):
        tripped: str | None = None

        def read(self):
            r = super().read()
            return SupplyReading(**{**r.__dict__, "protection": self.tripped})

    clock = ManualClock()
    sup = Tripping(clock)
    sup.tripped = "OVP"
    ctl = LampController(sup, STD, clock=clock, register_atexit=False)
    with pytest.raises(SupplyProtection, match="OVP"):
        ctl.ramp_to(1.0)
    assert sup.writes == 0
    sup.tripped = None
    ctl.ramp_to(0.5)
    sup.tripped = "OT"
    with pytest.raises(SupplyProtection, match="OT"):
        ctl.ramp_to(1.0)
    assert sup.on is False and sup.i_set == 0.0
    steps_ok(sup.log, 0.1, 3.0)


def test_output_switched_off_at_the_supply_is_noticed_and_burn_time_stops():
    from spherelab.drivers.lamp_controller import LampFault

    ctl, sup, clock = make()
    ctl.ramp_to(1.0)
    clock.advance(10.0)
    sup.on = False  # front-panel OFF
    t_off = clock.now()
    with pytest.raises(LampFault, match="switched off outside"):
        ctl.check()
    clock.advance(1000.0)
    t_on = sup.log[1][0]
    assert ctl.burn_time_s == pytest.approx(t_off - t_on)
    assert not ctl.output_on and sup.i_set == 0.0


def test_setpoint_changed_at_the_supply_is_noticed_and_ramped_down_from_there():
    from spherelab.drivers.lamp_controller import LampFault

    ctl, sup, clock = make()
    ctl.ramp_to(1.0)
    sup.i_set = round(1.4 / RES) * RES  # someone turned the knob
    knob = len(sup.log)
    sup.log.append((clock.now(), True, sup.i_set))
    with pytest.raises(LampFault, match=r"changed at the supply to 1\.4"):
        ctl.check()
    steps_ok(sup.log[knob:], 0.1, 3.0)  # the ramp-down started at 1.4 A, not at 1.0 A
    assert sup.on is False and sup.i_set == 0.0


def test_snapshot_for_storage():
    lamp = LampRecord(**{**STD.__dict__, "burn_time_s": 7200.0})
    ctl, _, clock = make(lamp)
    snap = ctl.snapshot()
    assert snap["burn_time_s"] == 7200.0 and snap["output_on"] is False
    ctl.ramp_to(0.5)
    clock.advance(3600.0)
    assert ctl.burn_hours > 3.0
    assert ctl.snapshot()["current_set_a"] == pytest.approx(0.5, abs=RES)


def test_failed_start_leaves_the_output_off():
    ctl, sup, _ = make(write_attempts=1)
    orig = sup.set_output

    def on_then_lose_reply(on: bool) -> None:
        orig(on)
        if on:
            raise InstrumentTimeout("reply lost")

    sup.set_output = on_then_lose_reply  # type: ignore[method-assign]
    with pytest.raises(InstrumentTimeout):
        ctl.ramp_to(1.0)
    assert sup.on is False and sup.i_set == 0.0


class RefusingReadSupply(MemorySupply):
    """Answers the next ``refusals`` readbacks with a device error (a Modbus exception reply)."""

    def __init__(self, clock: ManualClock, refusals: int):
        super().__init__(clock)
        self.refusals = refusals

    def read(self) -> SupplyReading:
        if self.refusals:
            self.refusals -= 1
            raise DeviceError("read: device answered Modbus exception 4 (slave device failure)",
                              code=4, device_message="slave device failure", device=self.name)
        return super().read()


def test_one_refused_readback_does_not_fail_lighting_a_lamp():
    # seen in the week-long soak: one exception reply to start()'s readback failed the run
    clock = ManualClock()
    sup = RefusingReadSupply(clock, refusals=1)
    ctl = LampController(sup, STD, clock=clock, register_atexit=False)
    ctl.start()
    assert sup.on and sup.refusals == 0


def test_a_readback_outside_a_controller_is_retried_on_a_transient_error():
    sup = RefusingReadSupply(ManualClock(), refusals=2)
    assert read_supply_retrying(sup, pause_s=0.0).output_on is False
    sup.refusals = 3  # more refusals than retries: the last error is raised
    with pytest.raises(DeviceError, match="exception 4"):
        read_supply_retrying(sup, pause_s=0.0)


# --- interlock --------------------------------------------------------------------------------


class MemoryInterlock:
    """A contact in series with the MemorySupply's lamp; ``fail`` makes switching raise."""

    def __init__(self) -> None:
        self.closed = False
        self.fail: Exception | None = None
        self.log: list[bool] = []

    def close(self) -> None:
        if self.fail:
            raise self.fail
        self.closed = True
        self.log.append(True)

    def open(self) -> None:
        if self.fail:
            raise self.fail
        self.closed = False
        self.log.append(False)

    def is_closed(self) -> bool:
        return self.closed

    def __str__(self) -> str:
        return "relay:3"


def test_interlock_closes_before_output_on_and_opens_after_off():
    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock)
    ctl.ramp_to(1.0)
    assert lock.closed and sup.on
    ctl.close()
    assert not sup.on and sup.i_set == 0.0
    assert lock.log == [True, False]


def test_a_contact_found_open_while_burning_is_not_blamed_on_the_filament():
    """Behind an open interlock the supply sees what an open filament looks like (no current
    at compliance); the controller reads the contact back before telling anyone to replace a
    lamp that is fine."""
    from spherelab.drivers.lamp_controller import InterlockOpened

    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock)
    ctl.ramp_to(1.0)
    lock.closed = False  # the board's watchdog opened every contact
    sup.open = True  # so no current reaches the lamp
    with pytest.raises(InterlockOpened, match="relay:3 was found open") as err:
        ctl.check()
    assert "watchdog_s" in str(err.value) and not isinstance(err.value, OpenFilament)
    assert sup.on is False and sup.i_set == 0.0  # ramped down all the same


def test_an_open_filament_behind_a_closed_interlock_is_still_an_open_filament():
    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock)
    ctl.ramp_to(1.0)
    sup.open = True
    with pytest.raises(OpenFilament, match="replace the lamp"):
        ctl.check()
    assert lock.closed is False  # opened after the ramp-down


def test_unreachable_supply_is_cut_off_by_the_interlock():
    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock, write_attempts=2)
    ctl.ramp_to(1.0)
    burnt = ctl.burn_time_s
    sup.fail_next = [InstrumentTimeout("gone")] * 1000  # it never answers again
    ctl.close()  # returns: the lamp is dark through the interlock
    assert lock.closed is False
    assert sup.on and sup.i_set > 0.5  # the supply itself still holds its setpoint
    assert not ctl.output_on
    assert [e.kind for e in ctl.events][-1] == "interlock_open"
    # burn time stopped when the contact opened
    assert ctl.burn_time_s >= burnt
    frozen = ctl.burn_time_s
    ctl.clock.sleep(100.0)
    assert ctl.burn_time_s == frozen


def test_without_an_interlock_an_unreachable_supply_still_raises():
    ctl, sup, _ = make(write_attempts=2)
    ctl.ramp_to(1.0)
    sup.fail_next = [InstrumentTimeout("gone")] * 1000
    with pytest.raises(InstrumentTimeout):
        ctl.close()


def test_interlock_that_will_not_open_raises_the_supply_error_with_a_note():
    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock, write_attempts=2)
    ctl.ramp_to(1.0)
    sup.fail_next = [InstrumentTimeout("gone")] * 1000
    lock.fail = InstrumentTimeout("relay board gone")
    with pytest.raises(InstrumentTimeout) as info:
        ctl.close()
    assert any("may still be lit" in n for n in info.value.__notes__)


def test_a_supply_left_on_behind_the_open_interlock_is_switched_off_before_closing():
    lock = MemoryInterlock()
    ctl, sup, _ = make(interlock=lock)
    sup.on, sup.v_set, sup.i_set = True, 30.0, 2.85  # cut off earlier, answering again
    ctl.ramp_to(1.0)
    # it went to 0 A and off while open, the contact closed, then the ramp came up from 0
    closed_at = lock.log.index(True)
    assert closed_at == 0
    i_after_off = [i for (_, on, i) in sup.log]
    assert 0.0 in i_after_off
    steps_ok([e for e in sup.log if e[2] <= 1.0 + 1e-9][1:], 0.1, 3.0)
    assert ctl.current_set_a == pytest.approx(1.0, abs=RES)


def test_interlock_that_cannot_close_refuses_to_light():
    from spherelab.drivers.lamp_controller import InterlockError

    lock = MemoryInterlock()
    lock.fail = InstrumentTimeout("relay board gone")
    ctl, sup, _ = make(interlock=lock)
    with pytest.raises(InterlockError, match="not lit"):
        ctl.ramp_to(1.0)
    assert not sup.on


def test_parse_interlock():
    from spherelab.drivers.lamp_controller import parse_interlock

    assert parse_interlock("relay:3") == ("relay", 3)
    for bad in ("relay", "relay:0", ":2", 3, "relay:x"):
        with pytest.raises(ValueError, match="BOARD:N"):
            parse_interlock(bad)


class MemoryRelayBoard:
    name = "relay"

    def __init__(self) -> None:
        self.contacts: dict[int, bool] = {}

    def set_relay(self, n: int, on: bool) -> None:
        self.contacts[n] = on

    def states(self) -> dict[int, bool]:
        return dict(self.contacts)


def _context(lamp_entry: dict, board: MemoryRelayBoard | None):
    from types import SimpleNamespace

    from spherelab.protocols.context import StepContext

    clock = ManualClock()
    sup = MemorySupply(clock)
    rows: list[tuple[str, dict]] = []
    alarms: list[str] = []
    ctx = StepContext(
        instruments=SimpleNamespace(supplies={"supply_dut": sup}, relay=board,
                                    relays={"relay": board} if board else {}),
        clock=clock, parameters={}, state={}, calibrations={},
        lamp_table={"led": {"kind": "dut", "rated_current_a": 0.5, "max_current_a": 0.55,
                            "compliance_voltage_v": 12.0, "channel": "supply_dut",
                            **lamp_entry}},
        journal=lambda q, v, **kw: rows.append((q, kw.get("extra") or {})) or len(rows),
        operator=lambda p, m: None, pause_point=lambda: None,
        alarm=lambda kind, message, data: alarms.append(kind))
    return ctx, sup, rows, alarms


def test_a_lamp_lit_without_an_interlock_is_warned_in_journal_and_flags():
    ctx, _, rows, _ = _context({}, None)
    ctx.light("led")
    ctx.extinguish_all()
    ctx.light("led")  # warned once per run
    ctx.extinguish_all()
    warned = [extra for q, extra in rows if q == "warning.no_interlock"]
    assert len(warned) == 1 and "interlock" in warned[0]["message"]
    assert [f["flag"] for f in ctx.state["flags"]] == ["no_interlock"]


def test_context_lights_through_the_declared_interlock_and_alarms_when_it_cuts():
    board = MemoryRelayBoard()
    ctx, sup, rows, alarms = _context({"interlock": "relay:4"}, board)
    ctx.light("led")
    assert board.contacts[4] is True and sup.on
    assert not [q for q, _ in rows if q == "warning.no_interlock"]
    sup.fail_next = [InstrumentTimeout("gone")] * 10_000
    ctx.extinguish_all()  # the supply is gone: the interlock takes the lamp off
    assert board.contacts[4] is False
    assert alarms == ["interlock_open"]
    assert not ctx.controllers  # the lamp is off: nothing left registered


def test_an_interlock_on_an_unknown_board_is_a_definition_error():
    from spherelab.protocols.context import DefinitionError

    ctx, *_ = _context({"interlock": "shutters:1"}, MemoryRelayBoard())
    with pytest.raises(DefinitionError, match="shutters"):
        ctx.light("led")
