"""The station file: which instruments a station has and how to reach them.

TOML, in the format of ``docs/station-file.md``::

    [station]            name = "sphere-1"                    (optional)
                         id = "sphere-1"  (required when the database is shared: PostgreSQL),
                         heartbeat_s = 5, lamp_busy = "wait" | "refuse",
                         realtime_priority = 10 (SCHED_FIFO of the sampling; 0 = off)
    [simulator]          control = "http://127.0.0.1:PORT"    (virtual lab only)
    [clock]              time_scale = 600, epoch_unix = 1.7e9
    [instruments.NAME]   driver = "…", transport = "serial:///dev/ttyUSB0?baud=9600", role, …
                         retries, reconnect_s, timeout_s (recovery knobs, drivers/recovery.py)
    [lamps.NAME]         kind, certificate_flux_lm, certificate_current_a, max_current_a, …
    [calibrations]       NAME = "file.json"  or  NAME = { kind = "srdf", path = "srdf.json" }
    [limits], [watchers] free-form tables of numbers the sequencer uses
    [api]                cors_origins = [...], metrics_public = false, allow_anonymous_read = false,
                         max_event_streams[_per_token], max_archive_{uncompressed_bytes,members}

:func:`check_station` returns every problem with its line, so ``spherelab check-config`` can
explain all of them at once; :func:`load_station` raises :class:`StationConfigError` with them.
Paths in the file are relative to the file's directory and must stay inside it or be absolute.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from spherelab.drivers.lamp_controller import parse_interlock
from spherelab.drivers.recovery import knob_problems

TRANSPORT_SCHEMES = (
    "serial",
    "socket",
    "tcp",
    "modbus+tcp",
    "modbus+rtu",
    "usb",
    "hid",
    "aravis",
    "v4l2",
)
KNOWN_SECTIONS = (
    "station",
    "simulator",
    "clock",
    "instruments",
    "lamps",
    "calibrations",
    "limits",
    "watchers",
    "api",
)
CALIBRATION_KINDS = (
    "srdf",
    "photometer_s_rel",
    "sphere_t_rel",
    "camera_intrinsics",
    "flat_field",
    "lamp_certificate",
    "spectrometer_certificate",
    "intensity_distribution",  # a lamp's relative distribution (goniophotometer), for ks
    "sphere_geometry",  # the sphere's drawing: radius, baffles, holder, ports (fisheye method)
    "external_aperture",  # absolute method: aperture area (certificate), ka and β (characterised)
    "reference_photometer",  # absolute method: the illuminance head's certificate (A/lx, s_rel)
)
# a record file's own "kind" field, as the virtual lab writes it -> our kind
RECORD_KIND_ALIASES = {"standard_lamp_certificate": "lamp_certificate"}
# groups of records under [calibrations.GROUP], by the kind of each member
CALIBRATION_GROUPS = {
    "standard_lamps": "lamp_certificate",
    "lamp_certificates": "lamp_certificate",
    "spectrometers": "spectrometer_certificate",
    "distributions": "intensity_distribution",  # record "distribution.<lamp>"
}
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")
# kept in step with storage.models.STATION_ID_PATTERN (config does not import storage)
_STATION_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
LAMP_BUSY_POLICIES = ("wait", "refuse")
DEFAULT_HEARTBEAT_S = 5.0
# SCHED_FIFO priority of the sequencer's sampling (daemon/realtime.py, decision 0019; kept in
# step with realtime.DEFAULT_PRIORITY, config does not import it); 0 samples normally
DEFAULT_REALTIME_PRIORITY = 10
MAX_REALTIME_PRIORITY = 99  # Linux's SCHED_FIFO range is 1…99


@dataclass(frozen=True)
class ConfigProblem:
    line: int | None
    key: str
    message: str

    def format(self, path: str) -> str:
        where = f"{path}:{self.line}" if self.line else path
        return f"{where}: {self.key}: {self.message}" if self.key else f"{where}: {self.message}"


class StationConfigError(ValueError):
    """The station file is wrong; the message names the key and the fix.

    The one error for a bad station file: :func:`load_station` raises it with ``problems``
    (each with its line), the instrument builder (``daemon/instruments.py``) with a message
    for what only building the station finds (a transport it cannot open, no photometer)."""

    def __init__(self, message: str, *, path: Path | None = None,
                 problems: list[ConfigProblem] | None = None):
        self.path = path
        self.problems = list(problems or [])
        super().__init__(message)

    @classmethod
    def from_problems(cls, path: Path, problems: list[ConfigProblem]) -> StationConfigError:
        lines = "\n".join(p.format(str(path)) for p in problems)
        return cls(f"station file {path} has {len(problems)} problem(s):\n{lines}", path=path,
                   problems=problems)


@dataclass
class InstrumentConfig:
    name: str
    driver: str
    transport: str
    role: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class StationConfig:
    path: Path
    name: str
    instruments: dict[str, InstrumentConfig]
    simulator_control: str | None
    clock: dict[str, Any]
    lamps: dict[str, dict[str, Any]]
    calibrations: dict[str, dict[str, Any]]  # name -> {"kind": …, "path": Path}
    limits: dict[str, Any]
    watchers: dict[str, Any]
    api: dict[str, Any]
    raw: dict[str, Any]
    # [station] id: the station's identity in a shared database (None: not given; a database
    # of its own then calls it "default") — see station_id()
    id: str | None = None
    heartbeat_s: float = DEFAULT_HEARTBEAT_S
    lamp_busy: str = "wait"  # a standard lamp another station has out: wait for it, or refuse
    realtime_priority: int = DEFAULT_REALTIME_PRIORITY  # the sampling's SCHED_FIFO; 0 = off

    def station_id(self, db_url: str | None) -> str:
        """The id this station writes as on ``db_url``: ``[station] id``; on a database of its
        own (SQLite) "default" when the file names none; required on a shared one
        (PostgreSQL), else :class:`StationConfigError` saying so."""
        if self.id is not None:
            return self.id
        if db_url and db_url.split(":", 1)[0].startswith("postgres"):
            raise StationConfigError(
                f"station file {self.path}: [station] id is required when the database is "
                'shared (PostgreSQL): add [station] id = "sphere-1" — one id per station, '
                "unique among the stations of the database", path=self.path)
        return "default"

    def lamp_names(self) -> set[str]:
        """Lamps the station knows: [lamps.NAME] and the lamps of its lamp certificates."""
        names = set(self.lamps)
        for rec in self.calibrations.values():
            if rec["kind"] == "lamp_certificate" and rec.get("lamp"):
                names.add(rec["lamp"])
        return names

    def public(self) -> dict[str, Any]:
        """What GET /station shows: no filesystem paths beyond file names."""
        return {
            "name": self.name,
            "id": self.id,
            "file": self.path.name,
            "simulator": {"control": self.simulator_control} if self.simulator_control else None,
            "clock": self.clock,
            "instruments": {
                n: {"driver": i.driver, "role": i.role, "transport": i.transport}
                for n, i in self.instruments.items()
            },
            "lamps": self.lamps,
            "calibrations": {
                n: {"kind": c["kind"], "file": Path(c["path"]).name}
                for n, c in self.calibrations.items()
            },
            "limits": self.limits,
            "watchers": self.watchers,
        }


# ----------------------------------------------------------------------------- line map
_HEADER_RE = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY_RE = re.compile(
    r"""^\s*((?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')(?:\s*\.\s*(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*'))*)\s*="""
)


def _split_key(dotted: str) -> list[str]:
    parts = re.findall(r"""[A-Za-z0-9_-]+|"[^"]*"|'[^']*'""", dotted)
    return [p[1:-1] if p[:1] in "\"'" else p for p in parts]


def line_map(text: str) -> dict[tuple[str, ...], int]:
    """Map each table and key path to the line (1-based) that defines it.  Multi-line values
    are skipped roughly; good enough to point a person at the right place."""
    lines: dict[tuple[str, ...], int] = {}
    prefix: tuple[str, ...] = ()
    array_counts: dict[tuple[str, ...], int] = {}
    in_multiline: str | None = None
    for no, raw in enumerate(text.splitlines(), start=1):
        if in_multiline:
            if in_multiline in raw:
                in_multiline = None
            continue
        m = _HEADER_RE.match(raw)
        if m and not raw.lstrip().startswith("#"):
            path = tuple(_split_key(m.group(2)))
            if m.group(1) == "[[":
                idx = array_counts.get(path, 0)
                array_counts[path] = idx + 1
                path = (*path, str(idx))
            prefix = path
            lines.setdefault(prefix, no)
            continue
        k = _KEY_RE.match(raw)
        if k:
            key = (*prefix, *_split_key(k.group(1)))
            lines.setdefault(key, no)
            rest = raw[k.end() :]
            for q in ('"""', "'''"):
                if rest.count(q) == 1:
                    in_multiline = q
    return lines


# ----------------------------------------------------------------------------- checks
class _Checker:
    def __init__(self, path: Path, lines: dict[tuple[str, ...], int]):
        self.path = path
        self.lines = lines
        self.problems: list[ConfigProblem] = []

    def line(self, *key: str) -> int | None:
        k = tuple(key)
        while k:
            if k in self.lines:
                return self.lines[k]
            k = k[:-1]
        return None

    def add(self, key: tuple[str, ...], message: str) -> None:
        self.problems.append(ConfigProblem(self.line(*key), ".".join(key), message))

    def number(
        self,
        table: dict[str, Any],
        key: tuple[str, ...],
        *,
        positive: bool = False,
        required: bool = False,
    ) -> float | None:
        name = key[-1]
        if name not in table:
            if required:
                self.add(key, "missing; give a number")
            return None
        v = table[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.add(key, f"must be a finite number, not {v!r}")
            return None
        if positive and v <= 0:
            self.add(key, f"must be > 0, not {v!r}")
            return None
        return float(v)


def _check_transport(c: _Checker, key: tuple[str, ...], url: Any) -> None:
    if not isinstance(url, str) or not url:
        c.add(key, "missing or not a string; give a URL such as serial:///dev/ttyUSB0?baud=9600")
        return
    scheme = urlsplit(url).scheme
    if not scheme:
        c.add(key, f"{url!r} has no scheme; write e.g. socket://127.0.0.1:5025")
        return
    if scheme not in TRANSPORT_SCHEMES and not scheme.startswith("sim"):
        c.add(
            key,
            f"scheme {scheme!r} is unknown; use one of {', '.join(TRANSPORT_SCHEMES)} or sim://…",
        )
        return
    parts = urlsplit(url)
    if scheme in ("socket", "tcp", "modbus+tcp"):
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            c.add(key, f"{url!r} needs host and port, e.g. {scheme}://127.0.0.1:502")
    if scheme in ("serial", "modbus+rtu", "v4l2") and not parts.path:
        c.add(key, f"{url!r} needs a device path, e.g. {scheme}:///dev/ttyUSB0")


def _record_kind(path: Path) -> str | None:
    try:
        kind = json.loads(path.read_text(encoding="utf-8")).get("kind")
    except (OSError, ValueError, AttributeError):
        return None
    return RECORD_KIND_ALIASES.get(kind, kind) if isinstance(kind, str) else None


def check_station(path: Path | str) -> tuple[StationConfig | None, list[ConfigProblem]]:
    """Parse and validate a station file; return the config (None if unusable) and problems."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [ConfigProblem(None, "", "file not found; give the path of a station file")]
    except (OSError, UnicodeDecodeError) as exc:
        return None, [ConfigProblem(None, "", f"cannot read it ({exc})")]
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"line (\d+)", msg)
        return None, [ConfigProblem(int(m.group(1)) if m else None, "", f"not valid TOML: {msg}")]
    c = _Checker(path, line_map(text))
    base = path.parent.resolve()

    for section in raw:
        if section not in KNOWN_SECTIONS:
            c.add((section,), f"unknown section; known: {', '.join(KNOWN_SECTIONS)}")

    def table(name: str) -> dict[str, Any]:
        v = raw.get(name, {})
        if not isinstance(v, dict):
            c.add((name,), f"must be a table ([{name}]), not {type(v).__name__}")
            return {}
        return v

    station = table("station")
    name = station.get("name", path.stem)
    if not isinstance(name, str) or not name:
        c.add(("station", "name"), "must be a non-empty string")
        name = path.stem
    for key in station:
        if key not in ("name", "id", "heartbeat_s", "lamp_busy", "realtime_priority"):
            c.add(("station", key), "unknown key; [station] takes name, id, heartbeat_s, "
                  "lamp_busy, realtime_priority")
    station_id = station.get("id")
    if station_id is not None and (not isinstance(station_id, str)
                                   or not _STATION_ID_RE.match(station_id)):
        c.add(("station", "id"), f"{station_id!r} must be 1-64 letters, digits, '_', '.' or "
              "'-', unique among the stations sharing the database")
        station_id = None
    heartbeat_s = c.number(station, ("station", "heartbeat_s"), positive=True)
    if heartbeat_s is not None and not 0.05 <= heartbeat_s <= 300:
        c.add(("station", "heartbeat_s"), f"{heartbeat_s:g} s: give 0.05…300 s (the lease "
              "lasts three heartbeats)")
        heartbeat_s = None
    lamp_busy = station.get("lamp_busy", "wait")
    if lamp_busy not in LAMP_BUSY_POLICIES:
        c.add(("station", "lamp_busy"), f"{lamp_busy!r}: use \"wait\" (a run waits for a "
              "standard lamp another station has out) or \"refuse\" (it fails, naming the "
              "holder)")
        lamp_busy = "wait"
    realtime_priority = station.get("realtime_priority", DEFAULT_REALTIME_PRIORITY)
    if (isinstance(realtime_priority, bool) or not isinstance(realtime_priority, int)
            or not 0 <= realtime_priority <= MAX_REALTIME_PRIORITY):
        c.add(("station", "realtime_priority"), f"{realtime_priority!r}: give the SCHED_FIFO "
              f"priority of the sequencer's sampling, 1…{MAX_REALTIME_PRIORITY} (the service "
              "needs LimitRTPRIO= at least that), or 0 to sample under the normal scheduler")
        realtime_priority = DEFAULT_REALTIME_PRIORITY

    sim = table("simulator")
    control = sim.get("control")
    if control is not None:
        parts = urlsplit(control) if isinstance(control, str) else None
        ok = parts is not None and parts.scheme in ("http", "https") and parts.hostname
        if not ok:
            c.add(("simulator", "control"), f"{control!r} must be an http://HOST:PORT URL")
            control = None

    clock = table("clock")
    c.number(clock, ("clock", "time_scale"), positive=True)
    c.number(clock, ("clock", "epoch_unix"), positive=True)

    instruments: dict[str, InstrumentConfig] = {}
    inst_tab = table("instruments")
    if not inst_tab:
        c.add(("instruments",), "no instruments; add [instruments.NAME] with driver and transport")
    for iname, spec in inst_tab.items():
        key = ("instruments", iname)
        if not _NAME_RE.match(iname):
            c.add(key, "instrument names use letters, digits, _ . - (at most 100)")
        if not isinstance(spec, dict):
            c.add(key, "must be a table [instruments.NAME]")
            continue
        driver = spec.get("driver")
        if not isinstance(driver, str) or not driver:
            c.add((*key, "driver"), 'missing; name the driver, e.g. driver = "keithley6485"')
        _check_transport(c, (*key, "transport"), spec.get("transport"))
        for knob, problem in knob_problems(spec):
            c.add((*key, knob), problem)
        wd = c.number(spec, (*key, "watchdog_s"), positive=True)
        if wd is not None and not 1.0 <= wd <= 255.0:
            c.add((*key, "watchdog_s"), f"{wd:g} s: a relay board's watchdog takes 1…255 "
                  "wall seconds")
        role = spec.get("role", iname)
        if not isinstance(role, str):
            c.add((*key, "role"), "must be a string")
            role = iname
        instruments[iname] = InstrumentConfig(
            name=iname,
            driver=str(driver or ""),
            transport=str(spec.get("transport") or ""),
            role=role,
            options={k: v for k, v in spec.items() if k not in ("driver", "transport", "role")},
        )

    lamps: dict[str, dict[str, Any]] = {}
    for lname, spec in table("lamps").items():
        key = ("lamps", lname)
        if not isinstance(spec, dict):
            c.add(key, "must be a table [lamps.NAME]")
            continue
        kind = spec.get("kind", "standard")
        if kind not in ("standard", "auxiliary", "dut", "external", "beam"):
            c.add((*key, "kind"), f"{kind!r} must be standard, auxiliary, dut, external "
                  "(the absolute method's reference source) or beam (the SRDF scan's lamp)")
        for num in (
            "certificate_flux_lm",
            "certificate_current_a",
            "max_current_a",
            "max_burn_hours",
            "rated_current_a",
            "ramp_rate_a_per_s",
        ):
            c.number(spec, (*key, num), positive=True)
        if "interlock" in spec:
            try:
                board, _ = parse_interlock(spec["interlock"])
            except ValueError as exc:
                c.add((*key, "interlock"), str(exc))
            else:
                if board not in inst_tab:
                    c.add((*key, "interlock"), f"names relay board {board!r}, which "
                          f"[instruments] lacks; add [instruments.{board}] (a relay board)")
        cur = spec.get("certificate_current_a")
        mx = spec.get("max_current_a")
        if isinstance(cur, int | float) and isinstance(mx, int | float) and 0 < mx < cur:
            c.add((*key, "max_current_a"), f"{mx} A is below the certificate current {cur} A")
        lamps[lname] = dict(spec)

    calibrations: dict[str, dict[str, Any]] = {}

    def calibration(key: tuple[str, ...], cname: str, spec: Any, kind_default: str) -> None:
        if isinstance(spec, str):
            spec = {"path": spec, "kind": kind_default}
        if not isinstance(spec, dict):
            c.add(key, 'must be a file name or { kind = "…", path = "…" }')
            return
        p = spec.get("path")
        if not isinstance(p, str) or not p:
            c.add(key, "needs a path to the record's file")
            return
        full = (base / p).resolve() if not Path(p).is_absolute() else Path(p)
        kind = spec.get("kind", kind_default)
        if kind not in CALIBRATION_KINDS and "." in kind:
            kind = kind.split(".", 1)[0]  # "spectrometer_certificate.spectroradiometer"
        if not full.is_file():
            c.add(key, f"file {p!r} does not exist (looked at {full})")
        elif kind not in CALIBRATION_KINDS:
            kind = _record_kind(full) or kind  # the record says what it is
        if kind not in CALIBRATION_KINDS:
            c.add(key, f"kind {kind!r} is unknown; use one of {', '.join(CALIBRATION_KINDS)}")
        calibrations[cname] = {
            "kind": kind,
            "path": str(full),
            **({"lamp": spec["lamp"]} if "lamp" in spec else {}),
        }

    for cname, spec in table("calibrations").items():
        key = ("calibrations", cname)
        if isinstance(spec, dict) and "path" not in spec and "kind" not in spec:
            # a group, e.g. [calibrations.standard_lamps]: one certificate per lamp
            group_kind = CALIBRATION_GROUPS.get(cname, cname)
            for member, mspec in spec.items():
                if isinstance(mspec, str):
                    mspec = {"path": mspec, "kind": group_kind, "lamp": member}
                calibration((*key, member), f"{cname}.{member}", mspec, group_kind)
            continue
        calibration(key, cname, spec, cname)

    limits = table("limits")
    for k, v in limits.items():
        if isinstance(v, dict):
            for k2 in v:
                c.number(v, ("limits", k, k2))
        else:
            c.number(limits, ("limits", k))
    watchers = table("watchers")

    api = table("api")
    origins = api.get("cors_origins", [])
    if not isinstance(origins, list) or not all(isinstance(o, str) for o in origins):
        c.add(("api", "cors_origins"), 'must be a list of origins, e.g. ["http://127.0.0.1:3000"]')
    elif "*" in origins:
        c.add(("api", "cors_origins"), '"*" would open the API to every web page; list origins')
    for flag in ("metrics_public", "allow_anonymous_read"):
        if flag in api and not isinstance(api[flag], bool):
            c.add(("api", flag), "must be true or false")
    for count in ("max_event_streams", "max_event_streams_per_token",
                  "max_archive_uncompressed_bytes", "max_archive_members"):
        v = api.get(count)
        if count in api and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            c.add(("api", count), f"{v!r} must be a positive integer")

    cfg = StationConfig(
        path=path.resolve(),
        name=name,
        instruments=instruments,
        simulator_control=control,
        clock=dict(clock),
        lamps=lamps,
        calibrations=calibrations,
        limits=dict(limits),
        watchers=dict(watchers),
        api=dict(api),
        raw=raw,
        id=station_id,
        heartbeat_s=heartbeat_s or DEFAULT_HEARTBEAT_S,
        lamp_busy=str(lamp_busy),
        realtime_priority=int(realtime_priority),
    )
    return cfg, sorted(c.problems, key=lambda p: p.line or 0)


def load_station(path: Path | str) -> StationConfig:
    cfg, problems = check_station(path)
    if problems or cfg is None:
        raise StationConfigError.from_problems(Path(path), problems)
    return cfg
