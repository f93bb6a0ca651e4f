"""With a camera in the station, the DUT protocol takes ks from the fisheye pipeline (reference
image with the auxiliary lamp, DUT image when stable) instead of the stored distribution — the
simulated camera served on 127.0.0.1, opened through the camera interface by the daemon."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from labkit import Lab

from spherelab.daemon.sequencer import wait_for
from spherelab.photometry import camera as camera_model
from spherelab.photometry import fisheye as fe
from spherelab.protocols import compute
from spherelab.simulators.truth import truth as lab_truth


def fisheye_problems(r: dict[str, Any], truth: dict[str, Any], dut: str) -> list[str]:
    """What of a DUT result with the fisheye's ks misses the virtual lab's truth (empty: the
    checks hold): ks within 0.05 % of the twin's, the flux within 0.05 % of the true flux."""
    out = []
    ks_true = truth["duts"][dut]["vs"]["std_1"]["ks"]
    if not abs(r["ks"] / ks_true - 1) < 5e-4:
        out.append(f"{dut}: fisheye ks {r['ks']:.6f}, twin {ks_true:.6f} "
                   f"({100 * (r['ks'] / ks_true - 1):+.4f} %)")
    err = r["flux_lm"] / truth["lamps"][dut]["flux_lm"] - 1
    if not abs(err) < 5e-4:
        out.append(f"{dut}: flux {100 * err:+.4f} % off the truth")
    return out


def _fisheye_run(tmp_path, dut: str) -> tuple[Lab, dict[str, Any]]:
    lab = Lab(tmp_path, seed=5, camera_px=512)
    try:
        rid = lab.submit("dut", standard_lamp="std_1", dut=dut)  # the shipped defaults
        run = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert run["state"] == "completed", run["failure_reason"]
        return lab, {"rid": rid, "result": lab.store.get_result(rid)["duts"][dut]}
    except BaseException:
        lab.close()
        raise


@pytest.mark.parametrize("dut", ["led_spot"])
def test_dut_protocol_uses_the_fisheye_ks(tmp_path, dut):
    lab, out = _fisheye_run(tmp_path, dut)
    rid, r = out["rid"], out["result"]
    try:
        truth = lab.rig.truth
        ks_true = truth["duts"][dut]["vs"]["std_1"]["ks"]
        err = r["flux_lm"] / truth["lamps"][dut]["flux_lm"] - 1
        print(f"\n{dut}: fisheye ks {r['ks']:.6f} vs true {ks_true:.6f} "
              f"({100 * (r['ks'] / ks_true - 1):+.4f} %), flux error {100 * err:+.4f} %")
        assert r["ks_source"] == "fisheye"
        # u(ks) propagated from the fisheye method's own inputs (the run keeps the recovered
        # distribution): camera noise, indirect level, intrinsics (pointing), SRDF cells
        ks_u = next(c for c in r["uncertainty"]["components"] if c["name"] == "ks")
        parts = {s["name"]: s["u_relative"] for s in ks_u["sources"]}
        print(f"u(ks) {100 * ks_u['u_relative']:.4f} %: "
              + ", ".join(f"{k} {100 * v:.4f} %" for k, v in parts.items()))
        assert {"indirect level", "intrinsics (pointing)", "srdf cells"} <= set(parts)
        assert not any("isotropic stand-in" in w for w in r["uncertainty"]["warnings"])
        assert fisheye_problems(r, truth, dut) == []
        # the lens model came from the station's camera_intrinsics record, which the twin
        # derived from its truth (`sim --calibrations all`): the result says so
        used = r["provenance"]["calibrations"]
        for kind in ("camera_intrinsics", "sphere_geometry", "flat_field", "srdf"):
            assert used[kind]["source"] == "station"
            assert used[kind]["label"] == "virtual-lab-truth", kind
        assert used["photometer_s_rel"]["label"] == "certificate"
        notes = [x["quantity"] for x in lab.store.readings(rid, limit=10000)]
        assert "fisheye.reference" in notes and "fisheye.ks" in notes
        assert_u_inputs_evaluated(lab, rid, dut, r)
    finally:
        lab.close()


def assert_u_inputs_evaluated(lab: Lab, rid: str, dut: str, r: dict[str, Any]) -> None:
    """The fisheye step stored u(ks)'s fisheye inputs evaluated from its own capture (each
    with its method, none a documented default), and the result's u(ks) is the one those
    stored values give."""
    state = lab.store.readings(rid, kind="note", quantity="checkpoint",
                               limit=10000)[-1]["extra"]["state"]
    entry = state["duts"][dut]["fisheye"]
    defaults = {"indirect_u_rel": compute.DEFAULT_INDIRECT_U_REL,
                "cell_noise_rel": compute.DEFAULT_CELL_NOISE_REL,
                "fill_u_rel": compute.DEFAULT_FILL_U_REL}
    print("evaluated: " + ", ".join(f"{k} {entry.get(k)!r}" for k in defaults))
    for key, default in defaults.items():
        value = entry.get(key)
        assert isinstance(value, float) and 0 < value < 1 and value != default, (key, value)
        assert entry["u_methods"][key], key
    assert not any("documented default" in w and "fisheye" in w
                   for w in r["uncertainty"]["warnings"])
    # the reference capture kept its two halves for the noise estimate (a resumed run has it)
    sha = state["fisheye_reference"][dut]
    with np.load(io.BytesIO(lab.store.files.get(sha))) as z:
        assert {"image_a", "image_b", "dark_a", "dark_b"} <= set(z.files)
    records = lab.rig.station.calibrations
    fac = compute.factors(state, records, dut, "std_1")
    warnings: list[str] = []
    fu = compute.ks_component(fac, records, dut, np.asarray(records["srdf"]["srdf"], float),
                              warnings, cert_name="standard_lamp.std_1")
    ks_u = next(c for c in r["uncertainty"]["components"] if c["name"] == "ks")
    assert fu.u_relative == pytest.approx(ks_u["u_relative"], rel=1e-9)
    assert fu.assumptions == ("fisheye indirect level, cell noise, hidden-cell fill: evaluated "
                              "by the fisheye step from the run's own images",)


def test_without_camera_records_the_fisheye_step_fails_naming_them(tmp_path):
    """A station with a camera but no camera_intrinsics / sphere_geometry record (what `sim
    --calibrations certificates` leaves before the camera is calibrated): the run fails at the
    fisheye step naming the kinds — nothing the camera reports stands in for them."""
    lab = Lab(tmp_path, seed=6, camera_px=128)
    try:
        for key in ("camera_intrinsics", "sphere_geometry", "flat_field"):
            del lab.rig.station.calibrations[key]
        rid = lab.submit("dut", standard_lamp="std_1", dut="led_omni", readings_n=10,
                         readings_bursts=1, stabilise_limit_rel=0.01,
                         stabilise_interval_s=60.0, stabilise_n=5)
        run = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert run["state"] == "failed"
        assert "camera_intrinsics and sphere_geometry" in run["failure_reason"]
        notes = [x["quantity"] for x in lab.store.readings(rid, limit=10000)]
        assert "fisheye.reference" not in notes
    finally:
        lab.close()


# --- mutation: a broken back-projection must fail the fisheye's accuracy checks --------------
_ROTATION = camera_model.rotation_matrix


def _roll_sign_flipped(pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """The camera's roll about its optical axis taken the wrong way round: every pixel's
    back-projection (4.28) lands on the wall mirrored about the pitch plane."""
    return _ROTATION(pitch_deg, -roll_deg)


# A radial break (θ = r/f for the Kannala–Brandt inverse) is not listed: it moves this DUT's
# fisheye ks by < 0.01 % (the SRDF is smooth on the scale of the stretch), so the ks and flux
# checks cannot see it; the distribution's closeness (tests/camera) is what would.
BACK_PROJECTION_BREAKS = {
    "camera roll with its sign flipped (photometry.camera)":
        (camera_model, "rotation_matrix", _roll_sign_flipped),
}


@pytest.mark.mutation
@pytest.mark.parametrize("name", list(BACK_PROJECTION_BREAKS))
def test_broken_back_projection_fails_the_fisheye_accuracy_checks(tmp_path, monkeypatch,
                                                                  name):
    """The break acts in this process — the daemon's side, where the fisheye step builds its
    look-up table and back-projects the frames; the camera simulator renders with its own
    optics (tests/unit/test_layering.py) — and the run's fisheye ks misses the twin's truth,
    which stays put."""
    module, attr, broken = BACK_PROJECTION_BREAKS[name]
    monkeypatch.setattr(module, attr, broken)
    monkeypatch.setattr(fe, "_LUT_CACHE", {})  # no table built by the unbroken analysis
    lab, out = _fisheye_run(tmp_path, "led_spot")
    try:
        before = lab_truth(lab.rig.lab)["duts"]["led_spot"]["vs"]["std_1"]["ks"]
        problems = fisheye_problems(out["result"], lab.rig.truth, "led_spot")
        print(f"\n{name}: ks {out['result']['ks']:.6f}\n  " + "\n  ".join(problems))
        assert problems, f"{name}: the fisheye accuracy checks did not notice"
        assert out["result"]["ks_source"] == "fisheye"
        # the judge is unaffected: the twin computes its truth without the analysis
        assert lab_truth(lab.rig.lab)["duts"]["led_spot"]["vs"]["std_1"]["ks"] == before
    finally:
        lab.close()
