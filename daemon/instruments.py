"""Build the station's concrete drivers, one :class:`InstrumentWorker` each, from the station file.

Only this module knows which concrete driver serves which role (docs/architecture.md, "Layers
and arrows"): the protocols see :class:`spherelab.protocols.instruments.Instruments`, whose
attributes are the driver *interfaces* (Photometer, PowerSupply, Spectrometer, RelayBoard,
ClimateSensor, Camera), each wrapped so that every call runs on that instrument's own worker
thread (decision 0001).

Station file keys used (``docs/station-file.md``): ``[instruments.NAME]`` with ``driver``,
``transport`` and ``kind`` (or ``role``), and the recovery knobs ``retries`` /
``reconnect_s`` / ``timeout_s`` (one vocabulary for every driver, drivers/recovery.py);
``[clock]`` ``time_scale`` / ``epoch_unix`` (the lab
clock shared with the virtual lab); ``[calibrations]`` record files (JSON, each with a
``kind``); ``[simulator] control`` (the virtual lab's operator endpoint).  Virtual-lab
transports (``usb://…&socket=PATH``, ``hid://…&socket=PATH``) get the matching socket
transport of drivers/ (``sim_usb``, ``sim_hid``) — the simulator is chosen by configuration,
never by patching a driver, and the daemon imports nothing of the simulators.
"""

from __future__ import annotations

import json
import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spherelab.drivers.clock import ClockError, StationClock
from spherelab.drivers.recovery import knob_problems
from spherelab.drivers.worker import InstrumentWorker
from spherelab.protocols.instruments import Instruments

from .config import StationConfigError
from .last_known import LastKnown
from .realtime import lent


def station_clock(time_scale: float = 1.0, epoch_unix: float | None = None) -> StationClock:
    """The station's lab clock from its ``[clock]`` numbers (shared with the virtual lab)."""
    try:
        return StationClock(time_scale, epoch_unix)
    except ClockError as exc:
        raise StationConfigError(str(exc)) from None


class OnWorker:
    """A driver seen through its worker: every method call and property read runs on the
    instrument's thread, so protocols never touch a port from their own thread."""

    def __init__(self, target: Any, worker: InstrumentWorker,
                 on_result: Callable[[str, Any], None] | None = None) -> None:
        object.__setattr__(self, "_target", target)
        object.__setattr__(self, "_worker", worker)
        object.__setattr__(self, "_methods", {})
        # sees what each call returned (the station's last-known values, daemon/last_known.py)
        object.__setattr__(self, "_on_result", on_result)

    def __getattr__(self, name: str) -> Any:
        target, worker = self._target, self._worker
        if isinstance(getattr(type(target), name, None), property):
            with lent(getattr(worker, "native_id", None)):  # a property may talk to the device
                return worker.run(getattr, target, name)
        cached = self._methods.get(name)
        if cached is not None:
            return cached
        value = getattr(target, name)  # a bound method or a plain attribute: no I/O
        if not callable(value):
            return value

        on_result = self._on_result

        def call(*args: Any, **kwargs: Any) -> Any:
            # from the sequencer's real-time sampling: the worker does the I/O at its priority
            with lent(getattr(worker, "native_id", None)):
                result = worker.run(value, *args, **kwargs)
            if on_result is not None:
                try:
                    on_result(name, result)
                except Exception:  # bookkeeping must never fail a measurement
                    pass
            return result

        call.__name__ = name
        self._methods[name] = call  # one wrapper per method, one worker round trip per call
        return call

    def __repr__(self) -> str:
        return f"OnWorker({self._target!r})"


@dataclass
class Instrument:
    name: str
    kind: str
    driver_name: str
    transport: str
    driver: Any  # the concrete driver (daemon-only)
    worker: InstrumentWorker
    options: dict[str, Any] = field(default_factory=dict)
    last_known: LastKnown | None = None  # what its calls returned (the console's station view)

    @property
    def proxy(self) -> Any:
        lk = self.last_known
        on_result = None if lk is None else (lambda m, r: lk.record(self.name, m, r))
        return OnWorker(self.driver, self.worker, on_result)


# --- driver factories ----------------------------------------------------------------------


def _knobs(options: dict[str, Any], **names: str) -> dict[str, Any]:
    """The recovery knobs an instrument table sets (``retries``, ``reconnect_s``,
    ``timeout_s``; drivers/recovery.py), as the keyword arguments of one driver: ``names``
    maps a knob to that driver's parameter; a knob the table leaves out keeps the driver's
    default."""
    return {param: options[knob] for knob, param in names.items() if knob in options}


def _photometer(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    knobs = _knobs(options, retries="retries", reconnect_s="reconnect_s")
    timeout_s = float(options.get("timeout_s", 2.0))
    if driver in ("keithley6485", "keithley6487", "keithley"):
        from spherelab.drivers.keithley import KeithleyPicoammeter

        return KeithleyPicoammeter(url, name=name, timeout_s=timeout_s, **knobs)
    if driver == "p9710":
        from spherelab.drivers.p9710 import P9710Optometer

        return P9710Optometer(url, name=name, timeout_s=timeout_s, **knobs)
    raise StationConfigError(
        f"[instruments.{name}] driver={driver!r} is not a photometer driver; "
        "use keithley6485 or p9710"
    )


def _supply(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    # the table's knobs win over the URL's ?retries= / ?reconnect= / ?timeout=
    knobs = _knobs(options, retries="retries", reconnect_s="reconnect_s", timeout_s="timeout_s")
    if driver in ("ea-ps", "ea_ps", "ea-psi"):
        from spherelab.drivers.ea_ps import EaPowerSupply

        return EaPowerSupply(url, name=name, **knobs)
    if driver in ("riden", "riden-rd6006"):
        from spherelab.drivers.riden import RidenPowerSupply

        return RidenPowerSupply(url, name=name, **knobs)
    raise StationConfigError(
        f"[instruments.{name}] driver={driver!r} is not a supply driver; use ea-ps or riden"
    )


def _spectrometer(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    knobs = _knobs(options, retries="retries")
    backend = None
    if "socket=" in url:
        # the virtual lab's pyusb backend, chosen by the transport (station file)
        from spherelab.drivers.sim_usb import backend_for_url

        backend = backend_for_url(url)
    if driver in ("ocean_obp", "sts"):
        from spherelab.drivers.ocean_obp import OceanOBP

        return OceanOBP.from_url(url, backend=backend, name=name, **knobs)
    if driver in ("ocean_ooi", "usb2000plus"):
        from spherelab.drivers.ocean_ooi import OceanOOI

        return OceanOOI.from_url(url, backend=backend, name=name, **knobs)
    raise StationConfigError(
        f"[instruments.{name}] driver={driver!r} is not a spectrometer driver; "
        "use ocean_obp or ocean_ooi"
    )


def _hid_device(url: str) -> Any:
    if "socket=" in url:
        from spherelab.drivers.sim_hid import device_for_url

        return device_for_url(url)
    return None


def _hid_serial(url: str) -> str | None:
    from urllib.parse import parse_qs, urlparse

    return parse_qs(urlparse(url).query).get("serial", [None])[0]


def _relay(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    from spherelab.drivers.hid import UsbRelay

    return UsbRelay(device=_hid_device(url), serial=_hid_serial(url), name=name,
                    watchdog_s=options.get("watchdog_s"),
                    **_knobs(options, retries="retries", reconnect_s="reconnect_s"))


def _climate(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    from spherelab.drivers.hid import Temper

    return Temper(device=_hid_device(url), serial=_hid_serial(url), name=name,
                  **_knobs(options, retries="retries", reconnect_s="reconnect_s"))


def _camera(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    from urllib.parse import urlparse

    scheme = urlparse(url).scheme
    # timeout_s: how long one frame may take (a long exposure wants more than the 5 s default)
    knobs = _knobs(options, retries="retries", timeout_s="frame_timeout_s")
    if scheme == "sim":
        from spherelab.drivers.sim_camera import SimCamera
        return SimCamera(url, **knobs)
    if scheme == "aravis":
        from spherelab.drivers.aravis_camera import AravisCamera
        return AravisCamera(url, **knobs)
    if scheme == "v4l2":
        from spherelab.drivers.v4l2_camera import V4l2Camera
        return V4l2Camera(url)
    raise StationConfigError(f"[instruments.{name}] camera transport {url!r}: use sim://, "
                             "aravis:// or v4l2://")


def _stage(driver: str, url: str, name: str, options: dict[str, Any]) -> Any:
    if driver != "zaber":
        raise StationConfigError(
            f"[instruments.{name}] driver={driver!r} is not a stage driver; use zaber")
    from spherelab.drivers.stage import StageConfigurationError
    from spherelab.drivers.zaber import ZaberStage

    try:
        return ZaberStage.from_options(url, options, name=name)
    except StageConfigurationError as exc:
        raise StationConfigError(f"[instruments.{name}] {exc}") from None


_FACTORIES: dict[str, Callable[[str, str, str, dict[str, Any]], Any]] = {
    "camera": _camera,
    "photometer": _photometer,
    "supply": _supply,
    "spectrometer": _spectrometer,
    "relay": _relay,
    "climate": _climate,
    "stage": _stage,
}
_DRIVER_KINDS = {
    "sim-camera": "camera",
    "keithley6485": "photometer",
    "keithley6487": "photometer",
    "p9710": "photometer",
    "ea-ps": "supply",
    "riden": "supply",
    "ocean_obp": "spectrometer",
    "ocean_ooi": "spectrometer",
    "usbrelay": "relay",
    "temper": "climate",
    "zaber": "stage",
}


@dataclass
class Station:
    """A station's running instruments, clock and calibration records."""

    name: str
    clock: Any
    instruments: dict[str, Instrument]
    calibrations: dict[str, dict[str, Any]]  # record name -> parsed JSON record
    simulator_control: str | None = None
    watchers: dict[str, Any] = field(default_factory=dict)
    lamps: dict[str, dict[str, Any]] = field(default_factory=dict)
    path: Path | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    last_known: LastKnown = field(default_factory=LastKnown, repr=False)

    def __post_init__(self) -> None:
        self.last_known.lab_clock = getattr(self.clock, "now", None)
        for inst in self.instruments.values():
            inst.last_known = self.last_known

    def interfaces(self, photometer: str = "photometer") -> Instruments:
        """The interface view protocols get (every call on the instrument's worker)."""
        phot = self.instruments.get(photometer)
        if phot is None:
            phots = [i for i in self.instruments.values() if i.kind == "photometer"]
            if not phots:
                raise StationConfigError(
                    "the station has no photometer; add [instruments.photometer]")
            phot = phots[0]

        def first(kind: str) -> Any:
            for inst in self.instruments.values():
                if inst.kind == kind:
                    return inst.proxy
            return None

        return Instruments(
            photometer=phot.proxy,
            supplies={i.name: i.proxy for i in self.instruments.values() if i.kind == "supply"},
            spectrometer=first("spectrometer"),
            relay=first("relay"),
            climate=first("climate"),
            camera=first("camera"),
            stage=first("stage"),
            extra_photometers={
                i.name: i.proxy
                for i in self.instruments.values()
                if i.kind == "photometer" and i is not phot
            },
            relays={i.name: i.proxy for i in self.instruments.values() if i.kind == "relay"},
        )

    def connect(self) -> None:
        """Connect every instrument on its worker; a failure closes what was opened."""
        opened: list[Instrument] = []
        try:
            for inst in self.instruments.values():
                inst.worker.run(inst.driver.connect)
                opened.append(inst)
        except BaseException:
            for inst in opened:
                _quiet(inst.worker.run, inst.driver.close)
            raise

    def close(self) -> None:
        for inst in self.instruments.values():
            _quiet(inst.worker.run, inst.driver.close)
            inst.worker.shutdown(wait=True)


def _quiet(fn: Callable[..., Any], *args: Any) -> None:
    try:
        fn(*args)
    except Exception:  # closing must reach every instrument
        pass


# a [calibrations.GROUP] table's records take the slot the store gives the same kind
# (daemon/storage: record_slot), so an uploaded record of the slot takes their place
GROUP_SLOT = {"spectrometers": "spectrometer_certificate"}


def _load_calibrations(base: Path, table: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}

    def load(name: str, spec: Any) -> None:
        path = spec.get("path") if isinstance(spec, dict) else spec
        if not isinstance(path, str):
            raise StationConfigError(
                f'[calibrations] {name}: give a file name or {{ kind = "…", path = "…" }}'
            )
        full = Path(path) if Path(path).is_absolute() else base / path
        try:
            record = json.loads(full.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise StationConfigError(
                f"[calibrations] {name}: cannot read {full} ({exc}); fix the "
                "path or regenerate the record"
            ) from None
        if isinstance(spec, dict) and "kind" in spec:
            record.setdefault("kind", spec["kind"])
        out[name] = record

    for name, spec in table.items():
        if isinstance(spec, dict) and "path" not in spec:
            # a table of records per item: [calibrations.standard_lamps] std_1 = "…" is the
            # record "standard_lamp.std_1"
            singular = GROUP_SLOT.get(name, name[:-1] if name.endswith("s") else name)
            for item, path in spec.items():
                load(f"{singular}.{item}", path)
        else:
            load(name, spec)
    return out


def build_station(path: str | Path, *, clock: Any = None, connect: bool = True) -> Station:
    """Read a station file and build (and by default connect) every instrument it lists."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise StationConfigError(
            f"station file {path}: {exc}; check the path and its TOML") from None
    return station_from_document(raw, base=path.parent, clock=clock, connect=connect, path=path)


def station_from_document(
    raw: dict[str, Any],
    *,
    base: Path,
    clock: Any = None,
    connect: bool = True,
    path: Path | None = None,
) -> Station:
    if clock is None:
        c = raw.get("clock", {})
        clock = station_clock(float(c.get("time_scale", 1.0)), c.get("epoch_unix"))
    instruments: dict[str, Instrument] = {}
    try:
        for name, spec in (raw.get("instruments") or {}).items():
            if not isinstance(spec, dict):
                raise StationConfigError(f"[instruments.{name}] must be a table")
            driver = str(spec.get("driver", ""))
            url = str(spec.get("transport", ""))
            kind = str(spec.get("kind") or _DRIVER_KINDS.get(driver, ""))
            if kind not in _FACTORIES:
                raise StationConfigError(
                    f"[instruments.{name}] kind={kind!r} is unknown; use one of "
                    f"{', '.join(_FACTORIES)}"
                )
            if not url:
                raise StationConfigError(
                    f"[instruments.{name}] has no transport; add e.g. "
                    'transport = "serial:///dev/ttyUSB0?baud=9600"'
                )
            options = {k: v for k, v in spec.items() if k not in ("driver", "transport", "kind")}
            for knob, problem in knob_problems(options):
                raise StationConfigError(f"[instruments.{name}] {knob} {problem}")
            drv = _FACTORIES[kind](driver, url, name, options)
            if kind == "stage":
                # a stage's waits and move timeouts are lab seconds: the station's clock
                drv.clock = clock
            instruments[name] = Instrument(
                name, kind, driver, url, drv, InstrumentWorker(name), options
            )
    except BaseException:
        for inst in instruments.values():
            inst.worker.shutdown(wait=False)
        raise
    station = Station(
        name=str((raw.get("station") or {}).get("name", path.stem if path else "station")),
        clock=clock,
        instruments=instruments,
        calibrations=_load_calibrations(base, raw.get("calibrations") or {}),
        simulator_control=(raw.get("simulator") or {}).get("control"),
        watchers=dict(raw.get("watchers") or {}),
        lamps=dict(raw.get("lamps") or {}),
        path=path,
    )
    if connect:
        try:
            station.connect()
        except BaseException:
            for inst in instruments.values():
                inst.worker.shutdown(wait=False)
            raise
    return station
