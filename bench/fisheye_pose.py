"""The camera's pitch and roll in its port (``photometry.fisheye.estimate_pose``) per camera
render, against the pose the simulated camera is built with.

The pose frame of ``fisheye_pose``: the default lab's sphere lit by the auxiliary lamp alone
(warmed 300 s), a noise-free frame of the simulated camera (luminance × the sensor's response:
vignetting and pixel response non-uniformity, no dark), the records ``spherelab sim
--calibrations all`` derives from the truth (the geometry; the intrinsics with pitch and roll
set to 0, as the checkerboard calibration leaves them). Prints the fitted pose's error, its
stated uncertainty and the error in units of it.

    .venv/bin/python bench/fisheye_pose.py [size_px]
"""

from __future__ import annotations

import sys
import time

from spherelab.photometry import fisheye as fe
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.records import station_records


def run(render: str, size: int) -> tuple[fe.PoseEstimate, dict, float]:
    clock = ManualClock()
    lab = VirtualLab.from_scenario("default", clock=clock, seed=2)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=size, height=size), seed=7,
                           render=render)
    lab.camera_sims = {"fisheye": sim}
    rec = station_records(lab, "all")
    a = 0.0
    while a < 1.6:  # the auxiliary lamp's soft start
        a = min(1.6, a + 0.1)
        lab.set_supply("supply_aux", output_on=True, voltage_set_v=14.0, current_set_a=a)
        clock.advance(5.0)
    clock.advance(300.0)
    frame = sim.sphere_luminance() * sim.response
    truth = rec["camera_intrinsics"]
    start = fe.camera_from_record({**truth, "pitch_deg": 0.0, "roll_deg": 0.0})
    t0 = time.perf_counter()
    est = fe.estimate_pose(start, fe.geometry_from_record(rec["sphere_geometry"]), frame)
    return est, truth, time.perf_counter() - t0


def main(argv: list[str]) -> int:
    size = int(argv[1]) if len(argv) > 1 else 1024
    print(f"pose fit on the auxiliary lamp's frame ({size}² px, noise-free)")
    print("  render      pitch error (u)         roll error (u)          fit")
    for render in ("lab", "radiosity"):
        est, truth, secs = run(render, size)
        dp, up = est.pitch_deg - truth["pitch_deg"], est.u_pitch_deg
        dr, ur = est.roll_deg - truth["roll_deg"], est.u_roll_deg
        print(f"  {render:10s} {dp:+.4f}° ({up:.4f}°, {abs(dp) / up:.1f}u)"
              f"  {dr:+.4f}° ({ur:.4f}°, {abs(dr) / ur:.1f}u)  {secs:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
