"""``spherelab sim`` and ``spherelab sim truth`` as real processes, and the station file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from spherelab.simulators.process import SimProcess, station_document
from spherelab.simulators.scenario import SCENARIO_DIR

SPHERELAB = Path(sys.executable).with_name("spherelab")
DEFAULT = tomllib.loads((SCENARIO_DIR / "default.toml").read_text(encoding="utf-8"))


def test_sim_truth_prints_contract_json():
    out = subprocess.run([str(SPHERELAB), "sim", "truth", "--scenario", "default"],
                         capture_output=True, text=True, timeout=120, check=True)
    data = json.loads(out.stdout)
    for lamp in data["lamps"].values():
        assert lamp["kind"] in ("standard", "auxiliary", "dut", "beam")
        assert isinstance(lamp["flux_lm"], float)
    assert data["lamps"]["std_1"]["flux_lm"] == DEFAULT["lamps"]["std_1"]["certified_flux_lm"]
    assert data["lamps"]["led_filament"]["flux_lm"] == pytest.approx(708.8, rel=1e-12)
    assert set(data["duts"]) == {"led_omni", "led_panel", "led_spot", "led_filament"}
    for dut in data["duts"].values():
        c = dut["vs"]["std_1"]
        assert set(c) == {"ks", "F", "alpha_v", "cv"}
        # cv is the twin's own ratio of signals; the method's ks·αv·F reproduces it to the
        # sphere's cross term (a few 1e-4 at most here)
        assert c["cv"] == pytest.approx(c["ks"] * c["alpha_v"] * c["F"], rel=3e-4)
        assert dut["cross_term"]["std_1"] == pytest.approx(
            c["cv"] / (c["ks"] * c["alpha_v"] * c["F"]) - 1, abs=1e-15)
        assert 1000 < dut["cct_k"] < 7000
    # LED-B2 is a 2998 K illuminant (CIE 15:2018 table)
    assert data["duts"]["led_omni"]["cct_k"] == pytest.approx(2998, abs=10)


def test_sim_truth_bad_scenario_exits_2_with_the_reason(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nname = 1\n", encoding="utf-8")
    out = subprocess.run([str(SPHERELAB), "sim", "truth", "--scenario", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert str(bad) in out.stderr and "[scenario] name" in out.stderr


def test_sim_rejects_a_bad_time_scale():
    out = subprocess.run([str(SPHERELAB), "sim", "--time-scale", "-5"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--time-scale must be > 0" in out.stderr


def _wait_for(path: Path, proc: subprocess.Popen, limit_s: float = 60.0) -> None:
    deadline = time.monotonic() + limit_s
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"sim exited early: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no station file after {limit_s} s: {proc.communicate()}")
        time.sleep(0.1)


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT])
def test_sim_process_writes_station_file_answers_control_and_stops_on_signal(tmp_path,
                                                                              stop_signal):
    station = tmp_path / "lab" / "station.toml"
    proc = subprocess.Popen(
        [str(SPHERELAB), "sim", "--scenario", "default", "--time-scale", "600",
         "--station-out", str(station), "--seed", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        _wait_for(station, proc)
        doc = tomllib.loads(station.read_text(encoding="utf-8"))
        assert doc["clock"]["time_scale"] == 600.0
        assert doc["simulator"]["seed"] == 5
        url = doc["simulator"]["control"]
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "/mounted", timeout=10) as resp:
            assert json.loads(resp.read()) == {"mounted": None}
        with urllib.request.urlopen(url + "/clock", timeout=10) as resp:
            clock = json.loads(resp.read())
        assert clock["epoch_unix"] == doc["clock"]["epoch_unix"]
        # calibration records beside the station file, readable and matching the scenario
        srdf = json.loads(Path(doc["calibrations"]["srdf"]).read_text())
        assert np.asarray(srdf["srdf"]).shape == (181, 361)
        cert = json.loads(Path(doc["calibrations"]["standard_lamps"]["std_1"]).read_text())
        assert cert["certified_flux_lm"] == DEFAULT["lamps"]["std_1"]["certified_flux_lm"]
        assert Path(doc["calibrations"]["photometer_s_rel"]).parent == station.parent / (
            "station.calibrations")
        for inst in doc.get("instruments", {}).values():
            assert {"kind", "driver", "transport"} <= set(inst)
    finally:
        proc.send_signal(stop_signal)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "control  http://127.0.0.1:" in out
    assert "stopped" in out


def test_sim_process_in_python_without_instrument_modules(tmp_path):
    sim = SimProcess("small", time_scale=100.0, station_out=tmp_path / "s.toml", modules=())
    sim.start()
    try:
        doc = tomllib.loads((tmp_path / "s.toml").read_text(encoding="utf-8"))
        assert doc["instruments"] == {}
        assert doc["simulator"]["scenario"] == "small"
        with urllib.request.urlopen(doc["simulator"]["control"] + "/truth", timeout=10) as r:
            data = json.loads(r.read())
        assert "absolute" in data["duts"]["led_small"]
        assert set(doc["calibrations"]) == {"srdf", "photometer_s_rel", "sphere_t_rel",
                                            "standard_lamps", "spectrometers",
                                            "sphere_geometry", "reference_photometer",
                                            "external_aperture"}
        # no camera served: the truth is the declared camera's, built as a server would
        assert set(data["cameras"]) == {"fisheye"}
    finally:
        sim.close()


def _small_camera_scenario(tmp_path: Path) -> Path:
    text = (SCENARIO_DIR / "default.toml").read_text(encoding="utf-8")
    text = text.replace("width = 1024\nheight = 1024", "width = 96\nheight = 96")
    assert "width = 96" in text
    path = tmp_path / "cam96.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _records(doc):
    out = {}
    for key, value in doc["calibrations"].items():
        items = value.items() if isinstance(value, dict) else [(None, value)]
        for item, path in items:
            out[key if item is None else f"{key}.{item}"] = json.loads(Path(path).read_text())
    return out


@pytest.mark.parametrize("mode", ["all", "certificates"])
def test_calibrations_modes_and_their_labels(tmp_path, mode):
    sim = SimProcess(_small_camera_scenario(tmp_path), station_out=tmp_path / "s.toml",
                     modules=("spherelab.simulators.fisheye_camera",), calibrations=mode)
    sim.start()
    try:
        doc = tomllib.loads((tmp_path / "s.toml").read_text(encoding="utf-8"))
        records = _records(doc)
        labels = {k: r["provenance"]["label"] for k, r in records.items()}
        certificates = {"photometer_s_rel", "standard_lamps.std_1",
                        "spectrometers.spectroradiometer"}
        assert {k: labels[k] for k in certificates} == dict.fromkeys(certificates,
                                                                     "certificate")
        geometry = records["sphere_geometry"]
        # the drawing's occluders: both baffles and the holder (the radiosity render's camera
        # sees the auxiliary baffle behind the detector baffle's rim)
        assert {o["name"] for o in geometry["occluders"]} == {
            "detector baffle", "auxiliary baffle", "lamp holder plate", "lamp holder rod"}
        assert "detector port" in {p["name"] for p in geometry["ports"]}
        with urllib.request.urlopen(doc["simulator"]["control"] + "/truth", timeout=30) as r:
            truth = json.loads(r.read())
        cam_truth = truth["cameras"]["fisheye"]
        if mode == "certificates":
            assert set(records) == certificates | {"sphere_geometry"}
            assert labels["sphere_geometry"] == "drawing"
            return
        derived = {"srdf", "sphere_t_rel", "sphere_geometry", "camera_intrinsics", "flat_field"}
        assert set(records) == certificates | derived
        assert {k: labels[k] for k in derived} == dict.fromkeys(derived, "virtual-lab-truth")
        # the records are the truth the control endpoint reports (and only it reports)
        intr = {k: v for k, v in records["camera_intrinsics"].items()
                if k not in ("kind", "provenance")}
        assert intr == cam_truth["intrinsics"]
        np.testing.assert_allclose(records["srdf"]["srdf"], truth["srdf_grid"]["srdf"],
                                   atol=1e-8)
        flat = np.asarray(records["flat_field"]["flat"])
        assert flat.shape == (96, 96) and flat[flat > 0].mean() == pytest.approx(1, abs=1e-4)
        # the camera as built is not its datasheet
        lens, sheet = cam_truth["lens"], cam_truth["datasheet"]
        assert 0.02 < 1 - lens["focal_x_px"] / sheet["focal_px"] < 0.08
        assert any(abs(k) > 1e-3 for k in lens["kb"])
        assert 2.0 <= abs(cam_truth["pose"]["pitch_deg"]) <= 6.0
        assert 2.0 <= abs(cam_truth["pose"]["roll_deg"]) <= 6.0
        vig = np.asarray(cam_truth["flat_field"]["values"])
        assert vig.max() / vig[vig > 0].min() > 1.3  # vignetting (and PRNU) to calibrate
    finally:
        sim.close()


def test_station_document_lists_each_endpoint(vlab):
    from spherelab.simulators.lab_api import Endpoint

    doc = station_document(vlab, "http://127.0.0.1:1", [
        Endpoint("photometer", "photometer", "keithley6485", "serial:///dev/pts/9?baud=9600",
                 {"serial": "4102711", "none": None})], {})
    assert doc["instruments"]["photometer"] == {
        "kind": "photometer", "driver": "keithley6485",
        "transport": "serial:///dev/pts/9?baud=9600", "serial": "4102711"}
    assert doc["clock"]["time_scale"] == 1.0
