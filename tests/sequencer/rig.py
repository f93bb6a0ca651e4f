"""The virtual lab with every instrument server in this process, and a station built from the
station file it would write — the sequencer then talks to it through the real drivers over the
real transports (pty, Modbus TCP/RTU, the pyusb socket backend, the HID stand-ins)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from spherelab.daemon.instruments import Station, build_station
from spherelab.simulators import hid_devices, keithley, ocean, p9710, supplies
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.process import station_document, write_station_file
from spherelab.simulators.records import station_records
from spherelab.simulators.scenario import load_scenario
from spherelab.simulators.truth import truth

ADDED = {
    "spectrometer": """

[instruments.spectrometer]
kind = "spectrometer"
model = "sts"
serial = "SIM123"
""",
    "relay": """

[instruments.relay]
kind = "relay"
model = "usbrelay"
serial = "SIM01"
""",
    "climate": """

[instruments.climate]
kind = "climate"
model = "temper"
firmware = "TEMPerX_V3.3"
""",
}


CAMERA = """

[instruments.fisheye]
kind = "camera"
model = "fisheye-sim"
width = {size}
height = {size}
"""


def scenario_with_instruments(name: str, directory: Path, camera_px: int = 0) -> Path:
    """The shipped scenario plus a spectroradiometer, relay board and climate sensor."""
    src = load_scenario(name).file
    path = directory / f"{name}_rig.toml"
    text = src.read_text(encoding="utf-8")
    # a '+' in a serial number reaches the driver as a space through the USB URL's query
    # (reported): keep serials URL-safe here
    text = text.replace('serial = "USB2+H1234"', 'serial = "USB2-H1234"')
    for kind, block in ADDED.items():  # only what the shipped scenario does not have yet
        if f'kind = "{kind}"' not in text:
            text += block
    # the shipped default scenario declares a 1024² fisheye camera; the rig chooses its own
    # (none, or a small one for speed)
    shipped = re.search(r"\[instruments\.fisheye\][^\[]*", text)
    render = re.search(r'^render = "\w+"', shipped.group(0), re.M) if shipped else None
    text = re.sub(r"\[instruments\.fisheye\][^\[]*", "", text)
    if camera_px:  # rendered as the shipped camera is
        text += CAMERA.format(size=int(camera_px)) + (render.group(0) + "\n" if render else "")
    path.write_text(text, encoding="utf-8")
    return path


def distribution_records(lab: VirtualLab) -> dict[str, dict[str, Any]]:
    """Each DUT's true relative intensity distribution exported as a goniophotometer record."""
    g = lab.sphere.grid
    out = {}
    for name in lab.lamps_of_kind("dut"):
        out[f"distribution.{name}"] = {
            "kind": "intensity_distribution", "lamp": name,
            "provenance": {"source": "goniophotometer (virtual lab export)", "exact": True},
            "theta_deg": g.theta_deg.tolist(), "phi_deg": g.phi_deg.tolist(),
            "relative_intensity": np.round(lab.lamp(name).intensity_per_lm, 12).tolist(),
        }
    return out


class Rig:
    def __init__(self, tmp: Path, scenario: str = "default", seed: int = 0,
                 clock: Any = None, extra: bool = True, connect: bool = True,
                 camera_px: int = 0, stage: bool = False) -> None:
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.clock = clock or ManualClock(time_scale=1000.0)
        scen = (scenario_with_instruments(scenario, self.tmp, camera_px) if extra
                else scenario)
        self.lab = VirtualLab.from_scenario(scen, clock=self.clock, seed=seed)
        self.endpoints = []
        try:
            modules = [keithley, p9710, supplies, ocean, hid_devices]
            if camera_px:
                from spherelab.simulators import fisheye_camera
                modules.append(fisheye_camera)
            if stage:  # the rotation stage of the calibration protocols
                from spherelab.simulators import zaber
                modules.append(zaber)
            for module in modules:
                self.endpoints += module.start_servers(self.lab)
            self.truth = truth(self.lab)
            # the quick start's records (`sim --calibrations all`), the camera's among them
            records = {**station_records(self.lab, "all"), **distribution_records(self.lab)}
            cal_dir = self.tmp / "calibrations"
            cal_dir.mkdir(exist_ok=True)
            paths = {}
            for key, rec in records.items():
                p = cal_dir / f"{key}.json"
                p.write_text(json.dumps(rec), encoding="utf-8")
                paths[key] = p
            doc = station_document(self.lab, "http://127.0.0.1:9", self.endpoints, paths)
            doc["simulator"].pop("control")
            self.station_path = write_station_file(self.tmp / "station.toml", doc)
            self.station: Station | None = None
            if connect:
                self.station = build_station(self.station_path, clock=self.clock)
        except BaseException:
            self.close()
            raise

    def endpoint(self, name: str):
        return next(e for e in self.endpoints if e.name == name)

    def close(self) -> None:
        if getattr(self, "station", None) is not None:
            self.station.close()
            self.station = None
        for ep in reversed(self.endpoints):
            try:
                ep.close()
            except Exception:
                pass
        self.endpoints = []
