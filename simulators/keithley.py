"""Keithley 6485 / 6487 picoammeter, device side, written from the reference manual's command
set (never from the driver): a SCPI parser and the instrument's state.

What it does as the instrument does:
* SCPI headers in short or long form, any case, optional nodes (``[SENSe:]CURRent[:DC]…``),
  ``;``-separated commands on one line (a header after ``;`` may be relative to the previous
  one's path), queries ending in ``?`` — all replies of one line joined with ``;``.
* State: range (fixed, or autorange within ULIM/LLIM), NPLC against the line frequency, the
  averaging (moving/repeat) and median filters, autozero, zero check / zero correct with an
  acquired offset, the trigger count, the reading buffer (``TRAC:…``) and its statistics
  (``CALC3:…``), the output elements (``FORM:ELEM``), the error queue (10 deep, ``-350`` on
  overflow).  ``*RST`` restores the defaults: autorange, NPLC 6 (60 Hz) / 5 (50 Hz), filters
  off, *zero check on*.
* Unknown headers push ``-113,"Undefined header"``; bad parameters
  ``-222,"Parameter data out of range"``; ``SYST:ZCOR:ACQ`` without zero check
  ``-221,"Settings conflict"``.
* Readings: each A/D conversion integrates ``NPLC / f_line`` lab seconds of the lab's
  photocurrent (``lab.photometer_current_a(integration_s)``; the lab clock sleeps that long),
  plus the instrument's input offset, minus the acquired zero correction, quantised to the
  range's 5½-digit resolution.  Beyond 105 % of the fixed range (or of ULIM in autorange) a
  reading is ``+9.9E37`` with status bit 0 (OFLO) set.  Status bits: 0 OFLO, 1 filter on,
  9 zero check, 10 zero correct.
The median filter takes 2·rank+1 fresh conversions per reading (the instrument's is a moving
window; for a stationary signal the statistics agree).
"""

from __future__ import annotations

import math
import random
import re
import statistics
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from .lab_api import Endpoint, LabPort
from .serial_server import LineServer

RANGES_A = (2e-9, 2e-8, 2e-7, 2e-6, 2e-5, 2e-4, 2e-3, 2e-2)
OVERFLOW = 9.9e37
MODELS = {"keithley6485": "6485", "keithley6487": "6487"}
BUFFER_SIZE = {"6485": 2500, "6487": 3000}
TRIGGER_COUNT_MAX = 2048
QUEUE_DEPTH = 10
# the head on the picoammeter's input: the sphere's photometer head, or the lab's reference
# photometer (the absolute method's illuminance head at the precision aperture)
HEADS = ("sphere", "reference")


class ScpiError(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(f'{code},"{message}"')
        self.code = code
        self.message = message


UNDEFINED = ScpiError(-113, "Undefined header")
OUT_OF_RANGE = ScpiError(-222, "Parameter data out of range")
MISSING = ScpiError(-109, "Missing parameter")
CONFLICT = ScpiError(-221, "Settings conflict")
STALE = ScpiError(-230, "Data corrupt or stale")


def _compile(pattern: str) -> re.Pattern[str]:
    """``[SENSe:]CURRent[:DC]:NPLCycles`` → a regex accepting exactly the short or long form
    of each node (SCPI does not accept in-between abbreviations), suffix 1 optional."""
    out = []
    for token in re.findall(r"\[|\]|:|[*A-Za-z]+\d*", pattern):
        if token == "[":
            out.append("(?:")
        elif token == "]":
            out.append(")?")
        elif token == ":":
            out.append(":")
        else:
            m = re.fullmatch(r"([*A-Z]+)([a-z]*)(\d*)", token)
            assert m, token
            short, rest, number = m.groups()
            forms = sorted({short, short + rest.upper()}, key=len, reverse=True)
            alternatives = "|".join(re.escape(f) for f in forms)
            out.append(f"(?:{alternatives})" + (re.escape(number) if number else "1?"))
    return re.compile("".join(out), re.IGNORECASE)


def _bool(args: list[str]) -> bool:
    if not args:
        raise MISSING
    value = args[0].upper()
    if value in ("ON", "1"):
        return True
    if value in ("OFF", "0"):
        return False
    raise OUT_OF_RANGE


def _number(args: list[str], low: float, high: float, *, default: float | None = None) -> float:
    if not args:
        raise MISSING
    word = args[0].upper()
    if word in ("MIN", "MINIMUM"):
        return low
    if word in ("MAX", "MAXIMUM"):
        return high
    if word in ("DEF", "DEFAULT") and default is not None:
        return default
    try:
        value = float(args[0])
    except ValueError:
        raise OUT_OF_RANGE from None
    if not math.isfinite(value) or not low <= value <= high:
        raise OUT_OF_RANGE
    return value


def _choice(args: list[str], choices: dict[str, str]) -> str:
    if not args:
        raise MISSING
    key = args[0].upper()
    if key not in choices:
        raise OUT_OF_RANGE
    return choices[key]


def _sci(value: float) -> str:
    return f"{value:+.6E}"


def _nominal(current_a: float) -> float:
    for nominal in RANGES_A:
        if abs(current_a) <= nominal * 1.05:
            return nominal
    raise OUT_OF_RANGE


@dataclass
class _Stored:
    current_a: float
    time_s: float
    status: int


class KeithleyEmulation:
    """The instrument.  ``handle_line`` is one received line; see the module docstring."""

    def __init__(self, lab: LabPort, *, model: str = "6485", serial: str = "4093812",
                 firmware: str = "B04   Jun 13 2003 09:25:40/A02  /E",
                 line_frequency_hz: int = 60, offset_a: float = 3.0e-13,
                 zero_noise_a: float = 2.0e-15, seed: int = 6485,
                 pace_integration: bool = True, head: str = "sphere") -> None:
        if model not in BUFFER_SIZE:
            raise ValueError(f"model must be '6485' or '6487' (got {model!r})")
        if line_frequency_hz not in (50, 60):
            raise ValueError(f"line_frequency_hz must be 50 or 60 (got {line_frequency_hz!r})")
        if head not in HEADS:
            raise ValueError(f"head must be one of {', '.join(HEADS)} (got {head!r})")
        self.lab = lab
        self.head = head
        self.model = model
        self.serial = serial
        self.firmware = firmware
        self.line_frequency_hz = line_frequency_hz
        self.offset_a = offset_a
        self.zero_noise_a = zero_noise_a
        self.pace_integration = pace_integration
        self._rng = random.Random(seed)
        self.errors: deque[tuple[int, str]] = deque()
        self._commands: list[tuple[re.Pattern[str], Callable[[list[str]], None] | None,
                                   Callable[[list[str]], str] | None]] = []
        self._build_table()
        self.reset()
        self.conversions = 0

    # --- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        self.autorange = True
        self.range_a = 2e-2
        self.upper_limit_a = 2e-2
        self.lower_limit_a = 2e-9
        self.nplc = 6.0 if self.line_frequency_hz == 60 else 5.0
        self.autozero = True
        self.average = False
        self.average_moving = False
        self.average_count = 10
        self.median = False
        self.median_rank = 1
        self.zero_check = True
        self.zero_correct = False
        self.zero_offset_a = 0.0
        self.elements = ["READ", "UNIT", "TIME", "STAT"]
        self.trigger_count = 1
        self.trace_points = 100
        self.trace_feed = "SENS"
        self.trace_next = False
        self.buffer: list[_Stored] = []
        self.calc3 = "MEAN"
        self.last: list[_Stored] = []
        self._window: deque[float] = deque()
        self.t0_s = self.lab.clock.now()

    def push_error(self, code: int, message: str) -> None:
        if len(self.errors) >= QUEUE_DEPTH:
            self.errors[-1] = (-350, "Queue overflow")
            return
        self.errors.append((code, message))

    def device_error(self, code: int, message: str) -> str | None:
        self.push_error(code, message)
        return None  # the command itself still runs; the error waits in the queue

    # --- measuring ---------------------------------------------------------------------------
    def integration_s(self) -> float:
        return self.nplc / self.line_frequency_hz

    def _conversion(self) -> float:
        """One A/D conversion of the input, in A."""
        t = self.integration_s()
        self.conversions += 1
        # the conversion spans t of lab time; the lab is sampled mid-window, which is the
        # window's mean for a signal drifting linearly (a lamp warming up)
        if self.pace_integration:
            self.lab.clock.sleep(t / 2)
        if self.zero_check:  # input shorted internally: only the instrument's own offset
            value = self.offset_a + self._rng.gauss(0.0, self.zero_noise_a)
        else:
            value = self._input_a(t) + self.offset_a
        if self.pace_integration:
            self.lab.clock.sleep(t / 2)
        if self.zero_correct:
            value -= self.zero_offset_a
        return value

    def _input_a(self, integration_s: float) -> float:
        """The photocurrent of the head on the input: the sphere's photometer head, or the
        reference (illuminance) head of the absolute method."""
        if self.head == "reference":
            return float(self.lab.reference_head_current_a(integration_s))  # type: ignore[attr-defined]
        return self.lab.photometer_current_a(integration_s)

    def _filtered(self) -> float:
        def one() -> float:
            if self.median:
                return statistics.median(self._conversion()
                                         for _ in range(2 * self.median_rank + 1))
            return self._conversion()

        if not self.average:
            return one()
        if self.average_moving:
            if not self._window:
                self._window.extend(one() for _ in range(self.average_count))
            else:
                self._window.append(one())
            while len(self._window) > self.average_count:
                self._window.popleft()
            return math.fsum(self._window) / len(self._window)
        return math.fsum(one() for _ in range(self.average_count)) / self.average_count

    def measure(self) -> _Stored:
        value = self._filtered()
        status = (2 if self.average else 0) | (512 if self.zero_check else 0) \
            | (1024 if self.zero_correct else 0)
        if self.autorange:
            candidates = [r for r in RANGES_A if self.lower_limit_a <= r <= self.upper_limit_a]
            chosen = next((r for r in candidates if abs(value) <= r * 1.05), None)
        else:
            chosen = self.range_a if abs(value) <= self.range_a * 1.05 else None
        stamp = self.lab.clock.now() - self.t0_s
        if chosen is None:
            return _Stored(OVERFLOW, stamp, status | 1)
        step = chosen * 5e-6  # 5½ digits: 10 fA on the 2 nA range
        return _Stored(round(value / step) * step, stamp, status)

    def _format(self, stored: list[_Stored]) -> str:
        fields = []
        for s in stored:
            if "READ" in self.elements:
                fields.append(_sci(s.current_a) + ("A" if "UNIT" in self.elements else ""))
            if "TIME" in self.elements:
                fields.append(_sci(s.time_s))
            if "STAT" in self.elements:
                fields.append(_sci(float(s.status)))
        return ",".join(fields)

    def _trigger(self) -> None:
        """INIT: ``trigger_count`` readings, fed to the buffer while feed control is NEXT."""
        self.last = []
        for _ in range(self.trigger_count):
            reading = self.measure()
            self.last.append(reading)
            if self.trace_next and self.trace_feed == "SENS":
                self.buffer.append(reading)
                if len(self.buffer) >= self.trace_points:
                    self.trace_next = False  # buffer full: feed control drops to NEVER

    # --- SCPI --------------------------------------------------------------------------------
    def handle_line(self, line: str) -> str | None:
        replies: list[str] = []
        previous_path = ""
        for raw in _split_commands(line):
            command = raw.strip()
            if not command:
                continue
            header, _, rest = command.partition(" ")
            args = [a.strip() for a in rest.split(",")] if rest.strip() else []
            try:
                reply, path = self._dispatch(header, args, previous_path)
                previous_path = path
                if reply is not None:
                    replies.append(reply)
            except ScpiError as exc:
                self.push_error(exc.code, exc.message)
        return ";".join(replies) if replies else None

    def _dispatch(self, header: str, args: list[str], previous_path: str
                  ) -> tuple[str | None, str]:
        query = header.endswith("?")
        name = header[:-1] if query else header
        candidates = [name.lstrip(":")]
        if not name.startswith((":", "*")) and previous_path:
            candidates.append(f"{previous_path}:{name}")
        for candidate in candidates:
            for pattern, setter, getter in self._commands:
                if pattern.fullmatch(candidate):
                    path = candidate.rsplit(":", 1)[0] if ":" in candidate else ""
                    if query:
                        if getter is None:
                            raise UNDEFINED
                        return getter(args), path
                    if setter is None:
                        raise UNDEFINED
                    setter(args)
                    return None, path
        raise UNDEFINED

    def _build_table(self) -> None:
        add = self._add
        add("*IDN", None, lambda a: f"KEITHLEY INSTRUMENTS INC.,MODEL {self.model},"
                                    f"{self.serial},{self.firmware}")
        add("*RST", lambda a: self.reset(), None)
        add("*CLS", lambda a: self.errors.clear(), None)
        add("*OPC", lambda a: None, lambda a: "1")
        add("*ESR", None, lambda a: "0")
        add("*STB", None, lambda a: "0")
        add("*WAI", lambda a: None, None)
        add("SYSTem:ERRor[:NEXT]", None, self._next_error)
        add("SYSTem:LFRequency", self._set_lfr, lambda a: str(self.line_frequency_hz))
        add("SYSTem:AZERo[:STATe]", lambda a: setattr(self, "autozero", _bool(a)),
            lambda a: str(int(self.autozero)))
        add("SYSTem:ZCHeck[:STATe]", lambda a: setattr(self, "zero_check", _bool(a)),
            lambda a: str(int(self.zero_check)))
        add("SYSTem:ZCORrect[:STATe]", lambda a: setattr(self, "zero_correct", _bool(a)),
            lambda a: str(int(self.zero_correct)))
        add("SYSTem:ZCORrect:ACQuire", self._acquire_zero, None)
        add("[SENSe:]CURRent[:DC]:RANGe[:UPPer]", self._set_range, lambda a: _sci(self.range_a))
        add("[SENSe:]CURRent[:DC]:RANGe:AUTO", self._set_auto,
            lambda a: str(int(self.autorange)))
        add("[SENSe:]CURRent[:DC]:RANGe:AUTO:ULIMit", self._set_ulim,
            lambda a: _sci(self.upper_limit_a))
        add("[SENSe:]CURRent[:DC]:RANGe:AUTO:LLIMit", self._set_llim,
            lambda a: _sci(self.lower_limit_a))
        add("[SENSe:]CURRent[:DC]:NPLCycles", self._set_nplc, lambda a: f"{self.nplc:.2f}")
        add("[SENSe:]AVERage[:STATe]", self._set_average, lambda a: str(int(self.average)))
        add("[SENSe:]AVERage:TCONtrol", self._set_tcon,
            lambda a: "MOV" if self.average_moving else "REP")
        add("[SENSe:]AVERage:COUNt", self._set_average_count,
            lambda a: str(self.average_count))
        add("[SENSe:]MEDian[:STATe]", lambda a: setattr(self, "median", _bool(a)),
            lambda a: str(int(self.median)))
        add("[SENSe:]MEDian:RANK", self._set_rank, lambda a: str(self.median_rank))
        add("FORMat:ELEMents", self._set_elements, lambda a: ",".join(self.elements))
        add("INITiate[:IMMediate]", lambda a: self._trigger(), None)
        add("ABORt", lambda a: None, None)
        add("READ", None, self._read)
        add("FETCh", None, lambda a: self._format(self.last) if self.last
            else self._stale(""))
        add("MEASure[:CURRent[:DC]]", None, self._read)
        add("TRIGger[:SEQuence]:COUNt", self._set_trigger_count,
            lambda a: str(self.trigger_count))
        add("TRACe:CLEar", lambda a: self.buffer.clear(), None)
        add("TRACe:POINts", self._set_points, lambda a: str(self.trace_points))
        add("TRACe:POINts:ACTual", None, lambda a: str(len(self.buffer)))
        add("TRACe:FEED", self._set_feed, lambda a: self.trace_feed)
        add("TRACe:FEED:CONTrol", self._set_feed_control,
            lambda a: "NEXT" if self.trace_next else "NEV")
        add("TRACe:DATA", None, lambda a: self._format(self.buffer) if self.buffer
            else self._stale(""))
        add("CALCulate3:FORMat", self._set_calc3, lambda a: self.calc3)
        add("CALCulate3:DATA", None, self._calc3_data)

    def _add(self, pattern: str, setter: Callable[[list[str]], None] | None,
             getter: Callable[[list[str]], str] | None) -> None:
        self._commands.append((_compile(pattern), setter, getter))

    def _stale(self, reply: str) -> str:
        self.push_error(STALE.code, STALE.message)
        return reply

    def _next_error(self, args: list[str]) -> str:
        if not self.errors:
            return '0,"No error"'
        code, message = self.errors.popleft()
        return f'{code},"{message}"'

    def _set_lfr(self, args: list[str]) -> None:
        value = _number(args, 50, 60)
        if value not in (50, 60):
            raise OUT_OF_RANGE
        self.line_frequency_hz = int(value)
        self.nplc = min(self.nplc, 6.0 if value == 60 else 5.0)

    def _set_nplc(self, args: list[str]) -> None:
        high = 6.0 if self.line_frequency_hz == 60 else 5.0
        self.nplc = _number(args, 0.01, high, default=high)

    def _set_range(self, args: list[str]) -> None:
        value = _number(args, -0.021, 0.021, default=2e-2)
        self.range_a = _nominal(value if value != -0.021 else 2e-9)
        self.autorange = False  # a fixed range turns autorange off

    def _set_auto(self, args: list[str]) -> None:
        self.autorange = _bool(args)

    def _set_ulim(self, args: list[str]) -> None:
        self.upper_limit_a = _nominal(_number(args, 2e-9, 0.021, default=2e-2))
        self.lower_limit_a = min(self.lower_limit_a, self.upper_limit_a)

    def _set_llim(self, args: list[str]) -> None:
        self.lower_limit_a = _nominal(_number(args, 2e-9, 0.021, default=2e-9))
        self.upper_limit_a = max(self.lower_limit_a, self.upper_limit_a)

    def _set_average(self, args: list[str]) -> None:
        self.average = _bool(args)
        self._window.clear()

    def _set_tcon(self, args: list[str]) -> None:
        mode = _choice(args, {"MOV": "MOV", "MOVING": "MOV", "REP": "REP", "REPEAT": "REP"})
        self.average_moving = mode == "MOV"
        self._window.clear()

    def _set_average_count(self, args: list[str]) -> None:
        value = _number(args, 2, 100, default=10)
        if value != int(value):
            raise OUT_OF_RANGE
        self.average_count = int(value)
        self._window.clear()

    def _set_rank(self, args: list[str]) -> None:
        value = _number(args, 1, 5, default=1)
        if value != int(value):
            raise OUT_OF_RANGE
        self.median_rank = int(value)

    def _set_elements(self, args: list[str]) -> None:
        names = {"READ": "READ", "READING": "READ", "UNIT": "UNIT", "UNITS": "UNIT",
                 "TIME": "TIME", "STAT": "STAT", "STATUS": "STAT"}
        if not args:
            raise MISSING
        chosen = {_choice([a], names) for a in args}
        self.elements = [e for e in ("READ", "UNIT", "TIME", "STAT") if e in chosen]

    def _acquire_zero(self, args: list[str]) -> None:
        if not self.zero_check:
            raise CONFLICT  # the offset must be acquired with the input shorted
        was = self.zero_correct
        self.zero_correct = False
        self.zero_offset_a = self._conversion()
        self.zero_correct = was

    def _read(self, args: list[str]) -> str:
        self._trigger()
        return self._format(self.last)

    def _set_trigger_count(self, args: list[str]) -> None:
        value = _number(args, 1, TRIGGER_COUNT_MAX, default=1)
        if value != int(value):
            raise OUT_OF_RANGE
        self.trigger_count = int(value)

    def _set_points(self, args: list[str]) -> None:
        value = _number(args, 1, BUFFER_SIZE[self.model], default=100)
        if value != int(value):
            raise OUT_OF_RANGE
        self.trace_points = int(value)

    def _set_feed(self, args: list[str]) -> None:
        self.trace_feed = _choice(args, {"SENS": "SENS", "SENSE": "SENS", "SENS1": "SENS",
                                         "CALC": "CALC", "CALC1": "CALC", "CALC2": "CALC2",
                                         "CALCULATE": "CALC"})

    def _set_feed_control(self, args: list[str]) -> None:
        self.trace_next = _choice(args, {"NEXT": "NEXT", "NEV": "NEV", "NEVER": "NEV"}) \
            == "NEXT"

    def _set_calc3(self, args: list[str]) -> None:
        self.calc3 = _choice(args, {"MEAN": "MEAN", "SDEV": "SDEV", "SDEVIATION": "SDEV",
                                    "MAX": "MAX", "MAXIMUM": "MAX", "MIN": "MIN",
                                    "MINIMUM": "MIN", "PKPK": "PKPK"})

    def _calc3_data(self, args: list[str]) -> str:
        values = [s.current_a for s in self.buffer]
        if not values:
            return self._stale(_sci(OVERFLOW))
        if self.calc3 == "MEAN":
            result = math.fsum(values) / len(values)
        elif self.calc3 == "SDEV":
            result = statistics.stdev(values) if len(values) > 1 else 0.0
        elif self.calc3 == "MAX":
            result = max(values)
        elif self.calc3 == "MIN":
            result = min(values)
        else:
            result = max(values) - min(values)
        return _sci(result)


def _split_commands(line: str) -> list[str]:
    """Split on ``;`` outside quoted strings."""
    parts, current, quote = [], [], ""
    for ch in line:
        if quote:
            current.append(ch)
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
            current.append(ch)
        elif ch == ";":
            parts.append("".join(current))
            current = []
        else:
            current.append(ch)
    parts.append("".join(current))
    return parts


def serve(lab: LabPort, name: str = "photometer", *, model: str = "6485", pty: bool = True,
          tcp: bool = False, tcp_port: int = 0, baud: int = 9600, pace_baud: bool = False,
          terminator: bytes = b"\n", **emulation_options: object
          ) -> tuple[KeithleyEmulation, LineServer]:
    """Start one emulated picoammeter; returns the emulation (state) and its running server."""
    emulation = KeithleyEmulation(lab, model=model, **emulation_options)  # type: ignore[arg-type]
    server = LineServer(emulation, lab, name, pty=pty, tcp=tcp, tcp_port=tcp_port,
                        terminator=terminator, baud=baud if pace_baud else None)
    server.start()
    return emulation, server


_TERMINATORS = {"LF": b"\n", "CR": b"\r", "CRLF": b"\r\n"}


def start_servers(lab: LabPort) -> list[Endpoint]:
    """Serve every scenario photometer of model keithley6485/keithley6487.

    Instrument params: ``serial``, ``firmware``, ``baud`` (9600), ``pty`` (true), ``tcp``
    (false) / ``tcp_port`` (serve TCP too, 0 = any free port), ``pace_baud`` (false),
    ``line_frequency_hz`` (60), ``offset_a``, ``seed``, ``head`` (``sphere``: the sphere's
    photometer head; ``reference``: the lab's reference photometer at the aperture)."""
    endpoints = []
    for spec in lab.instruments:
        if spec.kind != "photometer" or spec.model not in MODELS:
            continue
        p = dict(spec.params)
        baud = int(p.get("baud", 9600))
        want_tcp = bool(p.get("tcp", False)) or "tcp_port" in p
        want_pty = bool(p.get("pty", True))
        options = {k: p[k] for k in ("serial", "firmware", "line_frequency_hz", "offset_a",
                                     "seed", "head") if k in p}
        if "serial" in options:
            options["serial"] = str(options["serial"])
        _, server = serve(lab, spec.name, model=MODELS[spec.model], pty=want_pty,
                          tcp=want_tcp, tcp_port=int(p.get("tcp_port", 0)), baud=baud,
                          pace_baud=bool(p.get("pace_baud", False)),
                          terminator=_TERMINATORS[str(p.get("terminator", "LF")).upper()],
                          **options)
        urls = []
        if server.pty_path:
            urls.append(f"serial://{server.pty_path}?baud={baud}")
        if server.tcp_port:
            urls.append(f"socket://127.0.0.1:{server.tcp_port}")
        endpoints.append(Endpoint(name=spec.name, kind="photometer", driver="keithley6485",
                                  transport=urls[0],
                                  extra={"model": MODELS[spec.model], "transports": urls},
                                  close=server.close))
    return endpoints
