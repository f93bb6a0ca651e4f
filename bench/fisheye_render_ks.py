"""Fisheye ks of every default DUT against the twin's truth, per camera render.

Noise-free frames of the simulated camera (luminance × the sensor's response, no dark) through
the product's pipeline (``photometry.fisheye``) with the records ``spherelab sim --calibrations
all`` derives from the truth, for the ``lab`` and ``radiosity`` renders, and for the radiosity
render with the reference frame made of the auxiliary lamp's inter-reflected light only (the
premise of docs/decisions/0007, the lamp then left out of the geometry; decision 0016 takes its
direct light out instead). Prints ks, the twin's ks, the deviation and the
closeness of the recovered distribution.

    .venv/bin/python bench/fisheye_render_ks.py [size_px]
"""

from __future__ import annotations

import math
import sys

import numpy as np

from spherelab.photometry import fisheye as fe
from spherelab.simulators import truth
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.records import station_records


def _set(lab, clock, channel: str, current_a: float, voltage_v: float) -> None:
    a = 0.0
    while a < current_a:
        a = min(current_a, a + 0.1)
        lab.set_supply(channel, output_on=True, voltage_set_v=voltage_v, current_set_a=a)
        clock.advance(5.0)


def _off(lab, channel: str) -> None:
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


def only_indirect_light(sim, lab, clock, ref) -> None:
    """Diagnostic (bench only, from the twin's insides): replace the wall pixels of the
    reference frame by the auxiliary lamp's indirect light alone, its direct light taken out."""
    sc = sim._scene
    x = sc.state()[1]
    term = sc._source("aux")[2]
    ind = (sc.arriving("aux", x) - term.irradiance / term.flux)[sc.cell]
    flux = lab.lamp("aux").flux_lm(clock.now())
    inside = ref[sim._in_circle]
    ref[sim._in_circle] = np.where(sc.pix_wall, flux * sc.rho_px / math.pi * ind, inside)


def run(render: str, size: int, indirect_reference: bool = False) -> list[tuple]:
    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=1)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=size, height=size), seed=7,
                           render=render)
    lab.camera_sims = {"fisheye": sim}
    rec = station_records(lab, "all")
    theta = np.array(rec["srdf"]["theta_deg"])
    phi = np.array(rec["srdf"]["phi_deg"])
    srdf = np.array(rec["srdf"]["srdf"])
    i_std = np.array(rec["standard_lamp.std_1"]["relative_intensity"])
    geometry = rec["sphere_geometry"]
    if indirect_reference:  # decision 0007's premise: no lamp whose direct light to take out
        geometry = {k: v for k, v in geometry.items()
                    if k not in ("auxiliary_lamp", "wall_reflectance")}
    lut = fe.build_lut(fe.camera_from_record(rec["camera_intrinsics"]),
                       fe.geometry_from_record(geometry), (size, size), theta, phi)
    flat = np.array(rec["flat_field"]["flat"], np.float32)
    zero = np.zeros((size, size), np.float32)
    rows = []
    for dut in lab.lamps_of_kind("dut"):
        lamp = lab.lamp(dut)
        lab.mount(dut)
        _set(lab, clock, "supply_aux", 1.6, 14.0)
        clock.advance(300.0)
        ref = sim.sphere_luminance()
        if indirect_reference:
            only_indirect_light(sim, lab, clock, ref)
        _off(lab, "supply_aux")
        _set(lab, clock, "supply_dut", lamp.rated_current_a, 60.0)
        clock.advance(3600.0)
        img = sim.sphere_luminance()
        _off(lab, "supply_dut")
        clock.advance(600.0)
        pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat,
                                  reference=(ref * sim.response).astype(np.float32),
                                  reference_dark=zero)
        dist = pipe.distribution((img * sim.response).astype(np.float32))
        ks = fe.spatial_correction_from_distribution(dist, srdf, i_std)
        kt = truth.spatial_ks(lab, dut, "std_1")
        rows.append((dut, ks, kt, 100 * (ks / kt - 1),
                     fe.closeness_score(theta, phi, dist.intensity_per_lm,
                                        lamp.intensity_per_lm)))
    lab.mount(None)
    return rows


def main(argv: list[str]) -> int:
    size = int(argv[1]) if len(argv) > 1 else 512
    for label, render, indirect in (("lab render", "lab", False),
                                    ("radiosity render", "radiosity", False),
                                    ("radiosity, reference inter-reflected only", "radiosity",
                                     True)):
        print(f"{label} ({size}² px, noise-free)")
        print("  DUT            ks(fisheye)  ks(twin)   deviation  closeness")
        for dut, ks, kt, dev, close in run(render, size, indirect):
            print(f"  {dut:14s} {ks:.6f}     {kt:.6f}   {dev:+.4f} %  {close:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
