"""Test kit: the rig plus store, service, sequencer and a robot operator."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from rig import Rig

from spherelab.daemon.api.service import StorageRunService
from spherelab.daemon.sequencer import Sequencer
from spherelab.daemon.storage import open_store
from spherelab.protocols.catalogue import Catalogue
from spherelab.simulators.process import station_lamps as written_lamps


def station_lamps(rig: Rig) -> dict:
    """The station's lamp table a lab would keep: limits and wiring of every lamp."""
    lab = rig.lab
    lamps: dict = {}
    for name in lab.lamps_of_kind("standard"):
        lamps[name] = {"kind": "standard", "ramp_rate_a_per_s": 0.1,
                       "max_current_a": lab.lamp(name).certified_current_a * 1.03,
                       "compliance_voltage_v": lab.lamp(name).certified_voltage_v * 1.25}
    for name in lab.lamps_of_kind("external"):
        lamp = lab.lamp(name)
        lamps[name] = {"kind": "external", "rated_current_a": lamp.certified_current_a,
                       "max_current_a": lamp.certified_current_a * 1.03,
                       "compliance_voltage_v": lamp.certified_voltage_v * 1.25,
                       "ramp_rate_a_per_s": 0.1, "channel": "supply_ref"}
    aux = lab.lamp("aux")
    lamps["aux"] = {"kind": "auxiliary", "rated_current_a": aux.certified_current_a,
                    "max_current_a": aux.certified_current_a * 1.05,
                    "compliance_voltage_v": aux.certified_voltage_v * 1.25,
                    "ramp_rate_a_per_s": 0.1}
    for name in lab.lamps_of_kind("dut"):
        lamp = lab.lamp(name)
        lamps[name] = {"kind": "dut", "rated_current_a": lamp.rated_current_a,
                       "max_current_a": lamp.rated_current_a * 1.1,
                       "compliance_voltage_v": min(lamp.rated_voltage_v * 1.3, 59.0),
                       "ramp_rate_a_per_s": 0.05}
    # the interlock contacts the scenario wires, as the simulator's station writer declares them
    for name, entry in written_lamps(lab).items():
        if "interlock" in entry and name in lamps:
            lamps[name]["interlock"] = entry["interlock"]
    return lamps


class Lab:
    """Rig + store + service + sequencer + a robot operator that mounts what is asked."""

    def __init__(self, tmp: Path, scenario: str = "default", seed: int = 0, camera_px: int = 0,
                 stage: bool = False, **seq_kw):
        self.rig = Rig(tmp, scenario=scenario, seed=seed, camera_px=camera_px, stage=stage)
        self.rig.station.lamps.update(station_lamps(self.rig))
        self.store = open_store(f"sqlite:///{tmp}/db.sqlite", tmp / "state")
        self.sequencer = Sequencer(self.rig.station, **seq_kw)
        self.service = StorageRunService(self.store, None, executor=self.sequencer,
                                         protocols=Catalogue(self.sequencer.definitions))
        self.auto_confirm = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._operator, daemon=True)
        self._thread.start()

    def _operator(self) -> None:
        while not self._stop.is_set():
            if self.auto_confirm:
                for r in self.store.list_runs(state="awaiting_operator"):
                    prompt = str(r["awaiting"].get("prompt") or "")
                    if prompt.startswith("place the reference photometer head"):
                        self.rig.lab.place_reference_head(True)  # blocks the external beam
                    elif prompt.startswith("take the reference photometer head"):
                        self.rig.lab.place_reference_head(False)
                    else:
                        self.rig.lab.mount(r["awaiting"]["mount"])
                    try:
                        self.service.confirm(r["id"])
                    except Exception:
                        pass
            time.sleep(0.01)

    def submit(self, protocol: str, **parameters) -> str:
        run = self.store.create_run(protocol, parameters)
        self.sequencer.submitted(run["id"])
        return run["id"]

    def close(self) -> None:
        self._stop.set()
        self.sequencer.shutdown(10)
        self.rig.close()
