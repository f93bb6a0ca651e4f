"""The product calibrates the fisheye camera's lens itself: ``fisheye_calibration``'s geometric
half prompts the operator for each checkerboard pose (``awaiting_operator``); a robot operator
presents the target through the simulator's control endpoint (``PUT /camera_view``), and the
run's ``camera_intrinsics`` record is judged against the lens the control endpoint reports
(``GET /truth/camera``) — the product never sees it."""

from __future__ import annotations

import json
import re
import threading
import time
import urllib.request

import numpy as np
import pytest
from labkit import Lab

from spherelab.daemon.sequencer import wait_for
from spherelab.protocols.calibration import checkerboard_poses
from spherelab.simulators import fisheye_camera as cam_sim
from spherelab.simulators.control import ControlServer
from spherelab.simulators.records import station_records

CAL_PX = 1024  # the checkerboard's corners need this many pixels


def _call(url: str, method: str = "GET", body=None) -> dict:
    data = None if body is None and method == "GET" else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _robot(lab: Lab, control: ControlServer, stop: threading.Event, prompts: list[str]
           ) -> threading.Thread:
    """The operator of fisheye_calibration: shows the target where asked and mounts the camera
    on the stage, through the lab's control side; any other prompt (a DUT run's) is a mount."""
    poses = checkerboard_poses()

    def operator() -> None:
        while not stop.is_set():
            for r in lab.store.list_runs(state="awaiting_operator"):
                prompt = r["awaiting"]["prompt"]
                m = re.match(r"checkerboard pose (\d+) of", prompt)
                if m:
                    rvec, tvec = poses[int(m.group(1)) - 1]
                    _call(control.url + "/camera_view", "PUT",
                          {"scene": "checkerboard", "board_rvec": rvec, "board_tvec": tvec})
                elif "rotation stage before" in prompt:
                    _call(control.url + "/stage", "PUT", {"holds": "camera"})
                    _call(control.url + "/camera_view", "PUT", {"scene": "flat_scan"})
                elif r["awaiting"].get("mount"):
                    lab.rig.lab.mount(r["awaiting"]["mount"])
                else:
                    _call(control.url + "/stage", "PUT", {"holds": "beam"})
                    _call(control.url + "/camera_view", "PUT", None)
                prompts.append(prompt)
                try:
                    lab.service.confirm(r["id"])
                except Exception:
                    pass
            time.sleep(0.02)

    robot = threading.Thread(target=operator, daemon=True)
    robot.start()
    return robot


def _dut_ks(lab: Lab, dut: str) -> tuple[float, dict, dict]:
    rid = lab.submit("dut", standard_lamp="std_1", dut=dut)
    run = wait_for(lab.store, rid, ("completed", "failed"), 900)
    assert run["state"] == "completed", run["failure_reason"]
    r = lab.store.get_result(rid)["duts"][dut]
    assert r["ks_source"] == "fisheye"
    return r["ks"], r["provenance"]["calibrations"], r


DUT = "led_spot"


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One lab whose station holds what a lab has before it calibrates its camera — the lens's
    datasheet (equisolid, nominal focal length, principal point at the sensor centre, square in
    its port), no flat field, the sphere's drawing — while the camera as built differs from it.
    A DUT run takes ks with those records; then ``fisheye_calibration`` runs, with a robot
    operator presenting the checkerboard. Both tests judge this one calibration run, the
    module's main cost."""
    lab = Lab(tmp_path_factory.mktemp("fisheye-cal"), seed=5, camera_px=CAL_PX, stage=True)
    lab.auto_confirm = False
    control = ControlServer(lab.rig.lab)
    stop = threading.Event()
    prompts: list[str] = []
    _robot(lab, control, stop, prompts)
    try:
        cal = lab.rig.station.calibrations
        geometry = cal["sphere_geometry"]
        lens, _ = cam_sim.datasheet_lens(CAL_PX, CAL_PX)
        cal["camera_intrinsics"] = {
            "kind": "camera_intrinsics",
            **cam_sim.intrinsics_record(lens, cam_sim.Mount(geometry["radius_m"], 0.0, 0.0),
                                        CAL_PX, CAL_PX),
            "provenance": {"source": "the lens's and the camera's datasheets",
                           "label": "datasheet"}}
        del cal["flat_field"]
        cal["sphere_geometry"] = station_records(lab.rig.lab, "certificates")["sphere_geometry"]
        before = _dut_ks(lab, DUT)

        t0 = lab.rig.clock.now()
        rid = lab.submit("fisheye_calibration")
        run = wait_for(lab.store, rid, ("completed", "failed"), 1800)
        assert run["state"] == "completed", run["failure_reason"]
        yield {"lab": lab, "control": control, "rid": rid, "lab_s": lab.rig.clock.now() - t0,
               "prompts": list(prompts), "before": before}
    finally:
        stop.set()
        control.close()
        lab.close()


def test_fisheye_calibration_recovers_the_true_lens_and_flat_field(calibrated):
    lab, control, rid = calibrated["lab"], calibrated["control"], calibrated["rid"]
    poses = checkerboard_poses()
    prompts, lab_s = calibrated["prompts"], calibrated["lab_s"]
    records = [c for c in lab.store.list_calibrations("camera_intrinsics")
               if (c.provenance or {}).get("run") == rid]
    assert len(records) == 1
    rec = json.loads(lab.store.calibration_payload(records[0].id))
    truth = _call(control.url + "/truth/camera")
    fx, fy = rec["focal_length_px"]
    err_f = max(abs(fx / truth["focal_x_px"] - 1), abs(fy / truth["focal_y_px"] - 1))
    err_c = np.hypot(rec["principal_point_px"][0] - truth["cx_px"],
                     rec["principal_point_px"][1] - truth["cy_px"])
    estimate = lab.sequencer.definitions["fisheye_calibration"].estimate_s({})
    print(f"\nfisheye_calibration (geometric, {rec['views_used']} views): lab time "
          f"{lab_s / 60:.1f} min here (the robot's poses take none), dry-run estimate "
          f"{estimate / 60:.0f} min with an operator; RMS "
          f"{rec['rms_px']:.3f} px; focal error {100 * err_f:.3f} % "
          f"(u {100 * rec['std']['fx_px'] / fx:.3f} %), "
          f"principal point off {err_c:.2f} px (u {rec['std']['cx_px']:.2f} px)")
    assert rec["rms_px"] <= 0.2
    assert err_f <= 2e-3
    # the stated uncertainty means something: the focal error is within 3 u
    assert abs(fx / truth["focal_x_px"] - 1) <= 3 * rec["std"]["fx_px"] / fx + 1e-12
    assert sum(p.startswith("checkerboard pose") for p in prompts) == len(poses)
    # the pose in the port (4.4), fitted to the occluders' edges in an in-place frame
    d_pitch = rec["pitch_deg"] - truth["pitch_deg"]
    d_roll = rec["roll_deg"] - truth["roll_deg"]
    print(f"pose in the port: pitch {rec['pitch_deg']:.4f}° (true {truth['pitch_deg']}°, "
          f"u {rec['u_pitch_deg']:.4f}°), roll {rec['roll_deg']:.4f}° (true "
          f"{truth['roll_deg']}°, u {rec['u_roll_deg']:.4f}°)")
    assert abs(d_pitch) <= max(3 * rec["u_pitch_deg"], 0.02)
    assert abs(d_roll) <= max(3 * rec["u_roll_deg"], 0.02)
    assert "fitted to the edges" in records[0].provenance["pitch_roll"]
    # the flat-field half, against the camera's true pixel response
    flats = [c for c in lab.store.list_calibrations("flat_field")
             if (c.provenance or {}).get("run") == rid]
    assert len(flats) == 1
    ff = json.loads(lab.store.calibration_payload(flats[0].id))
    true = np.asarray(_call(control.url + "/truth/flat_field")["response"])
    flat = np.asarray(ff["flat"])
    cov = np.asarray(ff["coverage"]) > 0
    true = true / true[cov].mean()
    rel = flat[cov] / true[cov] - 1
    u = np.asarray(ff["u_flat"])[cov] / flat[cov]
    print(f"flat field: {100 * ff['covered_fraction']:.1f} % of the frame covered, rms "
          f"error {100 * np.sqrt(np.mean(rel ** 2)):.3f} % (median u "
          f"{100 * np.median(u):.3f} %), within 2u for {100 * np.mean(abs(rel) <= 2 * u):.1f}"
          " % of pixels")
    assert np.sqrt(np.mean(rel ** 2)) <= 5e-3
    inside = np.asarray(_call(control.url + "/truth/flat_field")["response"]) > 0
    assert cov[inside].mean() > 0.95, "the scan covers the image circle"


def test_the_fisheye_ks_is_wrong_until_the_camera_is_calibrated_and_right_after(calibrated):
    """The analysis reads no truth: with the datasheet's lens, no flat field and the drawing's
    geometry, ks is wrong; after fisheye_calibration the next run takes the records that run
    produced, and ks is right. Both judged against the twin's truth. (The SRDF and the standard
    lamp's certificate are the station's, the same in both runs.)"""
    lab, rid = calibrated["lab"], calibrated["rid"]
    ks_before, used, _ = calibrated["before"]
    assert used["camera_intrinsics"]["label"] == "datasheet"
    assert "flat_field" not in used
    assert used["sphere_geometry"]["label"] == "drawing"
    ks_true = lab.rig.truth["duts"][DUT]["vs"]["std_1"]["ks"]

    ks_after, used, r = _dut_ks(lab, DUT)
    assert used["camera_intrinsics"]["source"] == f"run:{rid}"
    assert used["flat_field"]["source"] == f"run:{rid}"
    # u(ks) reads the calibration's own uncertainties, not a stand-in
    assert not any("uncertainty" in w and "camera intrinsics" in w
                   for w in r["uncertainty"]["warnings"]), r["uncertainty"]["warnings"]
    err_before, err_after = ks_before / ks_true - 1, ks_after / ks_true - 1
    print(f"\n{DUT} fisheye ks vs the twin's truth {ks_true:.6f}: datasheet lens "
          f"{100 * err_before:+.4f} %, after fisheye_calibration {100 * err_after:+.4f} %")
    assert abs(err_before) > 6e-4  # measured +0.109 %
    assert abs(err_after) < 1e-4  # measured +0.0037 %
