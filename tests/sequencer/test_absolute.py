"""The absolute-method sequence (small scenario: external reference source through a precision
aperture) recovers every DUT's true flux within 0.1 %."""

from __future__ import annotations

from labkit import Lab

from spherelab.daemon.sequencer import wait_for


def _submit_absolute(lab, duts, **extra):
    """The absolute run as a lab would submit it: where its beam first hits the wall (the
    set-up's geometry); Ev, A, ka, β and F_ref are measured or on record."""
    ext = lab.rig.lab.lamp("reference")
    return lab.submit(
        "absolute", duts=duts, first_hit_theta_deg=ext.first_hit_theta_deg,
        first_hit_phi_deg=ext.first_hit_phi_deg, **extra)  # the shipped protocol defaults


def test_absolute_method_within_0_1_percent(tmp_path):
    lab = Lab(tmp_path, scenario="small", seed=3)
    try:
        truth = lab.rig.truth
        duts = lab.rig.lab.lamps_of_kind("dut")
        rid = _submit_absolute(lab, duts)
        run = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert run["state"] == "completed", run["failure_reason"]
        result = lab.store.get_result(rid)
        for dut in duts:
            r = result["duts"][dut]
            t = truth["duts"][dut]["absolute"]["reference"]
            err = r["flux_lm"] / truth["lamps"][dut]["flux_lm"] - 1
            print(f"{dut}: {r['flux_lm']:.4f} lm, error {100 * err:+.4f} %")
            assert abs(err) < 1e-3  # the target is 0.1 %; measured ≤ 0.001 %
            # (3.12) on the 1° record grid against the twin's signal ratio: the record is the
            # twin's piecewise-constant K resampled, so a narrow DUT's ∫K·I differs by ~2e-4
            assert abs(r["ks"] / t["ks"] - 1) < 3e-4
            # K_ext by default over the beam's footprint from the set-up's geometry (the
            # records' aperture, port, lamp distance): the twin's beam lights the same area
            print(f"  K_ext {r['srdf_ext']:.6f} over {r['first_hit_radius_deg']:.2f}° (twin "
                  f"{t['srdf_ext']:.6f}); point {r['srdf_ext_point']:.6f} (twin "
                  f"{t['srdf_ext_point']:.6f})")
            assert r["first_hit_radius_deg"] > 0
            assert abs(r["srdf_ext"] / t["srdf_ext"] - 1) < 5e-5
            assert {"external_aperture", "sphere_geometry"} <= {
                x["record"] for x in r["correction_sources"]["ks"]["records"]}
            assert abs(r["alpha_v"] / t["alpha_v"] - 1) < 5e-4
            assert abs(r["F"] / t["F_dut"] - 1) < 5e-4
            # Ev measured with the reference photometer (noise, dark): Φ_ref within its type A
            # and F_ref against the twin's noise-free reading
            print(f"  Φ_ref {r['flux_ref_lm']:.6f} lm (twin {t['flux_ref_lm']:.6f}), F_ref "
                  f"{r['F_ref']:.6f} (twin {t['F_ref']:.6f})")
            assert abs(r["flux_ref_lm"] / t["flux_ref_lm"] - 1) < 2e-4
            assert abs(r["F_ref"] / t["F_ref"] - 1) < 2e-4
    finally:
        lab.close()


def test_absolute_method_takes_ks_from_the_fisheye_camera(tmp_path):
    """With a camera and no distribution record on file, ks (3.12) comes from the fisheye
    pipeline: the auxiliary-lamp reference image with the DUT mounted, then the DUT lit."""
    lab = Lab(tmp_path, scenario="small", seed=4, camera_px=512)
    try:
        for key in [k for k in lab.rig.station.calibrations if k.startswith("distribution.")]:
            del lab.rig.station.calibrations[key]  # nothing but the camera can give ks
        truth = lab.rig.truth
        duts = lab.rig.lab.lamps_of_kind("dut")
        rid = _submit_absolute(lab, duts, ks_source="fisheye")
        run = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert run["state"] == "completed", run["failure_reason"]
        result = lab.store.get_result(rid)
        for dut in duts:
            r = result["duts"][dut]
            t = truth["duts"][dut]["absolute"]["reference"]
            err = r["flux_lm"] / truth["lamps"][dut]["flux_lm"] - 1
            print(f"{dut}: ks {r['ks']:.6f} (true {t['ks']:.6f}), flux error {100 * err:+.4f} %")
            assert abs(r["ks"] / t["ks"] - 1) < 5e-4  # the fisheye ks, not the true record
            assert r["ks_source"] == "fisheye"
            assert abs(err) < 1e-3
    finally:
        lab.close()


def test_the_dry_run_names_the_missing_absolute_records(tmp_path):
    lab = Lab(tmp_path, scenario="small", seed=3)
    try:
        cal = lab.rig.station.calibrations
        for key in ("external_aperture", "reference_photometer"):
            cal.pop(key)
        report = lab.sequencer.validate("absolute", {"duts": ["led_small"]})
        assert not report.valid
        messages = " ".join(p.message for p in report.problems)
        assert "'external_aperture'" in messages and "'reference_photometer'" in messages
    finally:
        lab.close()


def test_a_station_without_the_reference_photometer_fails_saying_which(tmp_path):
    lab = Lab(tmp_path, scenario="small", seed=3)
    inst = lab.rig.station.instruments.pop("reference_photometer")  # the station lacks it
    try:
        report = lab.sequencer.validate("absolute", {"duts": ["led_small"]})
        assert not report.valid
        assert any(p.parameter == "instruments" and "[instruments.reference_photometer]"
                   in p.message for p in report.problems), report.problems
        rid = _submit_absolute(lab, ["led_small"], readings_n=3, readings_bursts=1)
        run = wait_for(lab.store, rid, ("completed", "failed"), 300)
        assert run["state"] == "failed"
        assert "no reference photometer 'reference_photometer'" in run["failure_reason"]
        assert "[instruments.reference_photometer]" in run["failure_reason"]
    finally:
        lab.close()
        inst.worker.run(inst.driver.close)
