"""Fisheye ks (3.12) of the small sphere's DUTs against the twin's truth, one thing switched at a
time: where the radiosity render's error on the 0.5 m sphere comes from.

The small scenario (``simulators/scenarios/small.toml``), noise-free frames of the simulated
camera (luminance × the sensor's response, no dark), the records ``spherelab sim
--calibrations all`` derives from the truth, the product's pipeline (``photometry.fisheye``) and
the absolute method's ks (3.12) with K_ext the SRDF at the beam's first hit, as
``protocols.fisheye`` computes it. Per DUT: the fisheye ks against the twin's
(``truth.absolute_truth``), and against (3.12) of the lamp's own distribution with the same
record (``ideal``: what a perfect distribution gives; its gap to the twin is the record's).

A case is ``base`` (radiosity render, truth records, the pipeline as it is) or switches joined
by ``+`` (e.g. ``noise+no-ports``):

* ``lab``: the camera renders the analysis' own image model;
* ``ind-ref``: the reference frame made of the auxiliary lamp's inter-reflected light only and
  the lamp left out of the geometry (decision 0007's premise: no β to fit);
* ``pose-fit``: the pose fitted from the auxiliary lamp's frame (``estimate_pose`` from pitch =
  roll = 0) handed to the analysis instead of the truth's — a diagnostic of this bench only;
* ``mesh``: the twin's wall mesh 3× finer (``mesh_cells`` 2400);
* ``margin-1cm``: the LUT's edge margin 1 cm as it was (now ``fe.MARGIN_PER_RADIUS``·Rs,
  3 mm here);
* ``no-ports``: the ports left out of the geometry (the pipeline before it excluded them);
* ``no-guard``: the pipeline's reference-level test off (``fe._MIN_REFERENCE_LEVEL`` = 0);
* ``before``: the three above (the pipeline as it was before decision 0017's small-sphere
  section);
* ``noise``: the frames as the sequencer captures them (``protocols.fisheye.capture``): the
  sensor's shot and read noise, dark and black level, Mono16, the exposure putting the
  brightest pixel (reference) or the 99.9th percentile (DUT) at 0.7 of full scale, 16 frames
  averaged less a 4-frame dark; ``noise-ref`` / ``noise-dut`` only that frame as captured,
  ``noise-64`` 64 frames.

    .venv/bin/python bench/fisheye_small_ks.py [size_px] [case ...]
"""

from __future__ import annotations

import math
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from fisheye_render_ks import only_indirect_light  # bench/, beside this script

from spherelab.photometry import fisheye as fe
from spherelab.photometry.sphere import spatial_correction_absolute
from spherelab.protocols import compute
from spherelab.simulators import truth
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.records import station_records

SCENARIO = Path(__file__).resolve().parents[1] / "simulators" / "scenarios" / "small.toml"
SWITCHES = ("lab", "ind-ref", "pose-fit", "mesh", "margin-1cm", "no-ports", "no-guard",
            "before", "noise", "noise-ref", "noise-dut", "noise-64")


def _set(lab, clock, channel: str, current_a: float, voltage_v: float) -> None:
    # in steps below every lamp's max_step_a (float sums of 0.1 overshoot a 0.1 A limit)
    for a in np.linspace(0.0, current_a, math.ceil(current_a / 0.05) + 1)[1:]:
        lab.set_supply(channel, output_on=True, voltage_set_v=voltage_v, current_set_a=a)
        clock.advance(5.0)


def _off(lab, channel: str) -> None:
    lab.set_supply(channel, output_on=False, voltage_set_v=0.0, current_set_a=0.0)


def _scenario(mesh_cells: int | None) -> Path:
    if mesh_cells is None:
        return SCENARIO
    text = re.sub(r"^mesh_cells = \d+", f"mesh_cells = {mesh_cells}",
                  SCENARIO.read_text(encoding="utf-8"), flags=re.M)
    path = Path(tempfile.mkdtemp()) / "small.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _aux_on(lab, clock) -> None:
    aux = lab.lamp("aux")
    _set(lab, clock, "supply_aux", aux.certified_current_a, 2 * aux.certified_voltage_v)
    clock.advance(300.0)


def _captured_now(sim, lab, clock, channel: str, lamp, percentile: float, n_frames: int = 16,
                  n_dark: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The lamp on ``channel`` lit and warm, then (frame average, dark average) as
    ``protocols.fisheye.capture`` takes them (the exposure computed from the noise-free
    luminance instead of iterated), and the lamp off again."""
    if lamp.kind == "auxiliary":
        _aux_on(lab, clock)
    else:
        _set(lab, clock, channel, lamp.rated_current_a, 2 * lamp.rated_voltage_v + 5)
        clock.advance(3600.0)
    s = sim.sensor
    signal = (sim.sphere_luminance() * sim.response * s.responsivity_e_per_cd_m2_s
              * sim.adu_per_electron())
    t_us = 0.7 * sim.full_scale_adu() / float(np.percentile(signal, percentile)) * 1e6
    sim.set("ExposureTime", min(t_us, 10e6))
    frames = np.mean([sim.render()[0] for _ in range(n_frames)], axis=0, dtype=np.float64)
    sim.set("Scene", "dark")
    dark = np.mean([sim.render()[0] for _ in range(n_dark)], axis=0, dtype=np.float64)
    sim.set("Scene", "sphere")
    _off(lab, channel)
    clock.advance(600.0)
    return frames.astype(np.float32), dark.astype(np.float32)


def run(case: str, size: int) -> tuple[list[tuple], str]:
    on = set() if case == "base" else set(case.split("+"))
    if "before" in on:
        on |= {"margin-1cm", "no-ports", "no-guard"}
    if on & {"noise-ref", "noise-dut", "noise-64"}:
        on.add("noise")
    guard = fe._MIN_REFERENCE_LEVEL
    if "no-guard" in on:
        fe._MIN_REFERENCE_LEVEL = 0.0
    try:
        return _run(on, size)
    finally:
        fe._MIN_REFERENCE_LEVEL = guard


def _run(on: set[str], size: int) -> tuple[list[tuple], str]:
    clock = ManualClock()
    lab = VirtualLab.from_scenario(_scenario(2400 if "mesh" in on else None), clock=clock,
                                   seed=1)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=size, height=size), seed=7,
                           render="lab" if "lab" in on else "radiosity")
    lab.camera_sims = {"fisheye": sim}
    rec = station_records(lab, "all")
    theta = np.array(rec["srdf"]["theta_deg"])
    phi = np.array(rec["srdf"]["phi_deg"])
    srdf = np.array(rec["srdf"]["srdf"])
    ext = lab.lamp("reference")
    k_ext = compute.srdf_at(theta, phi, srdf, ext.first_hit_theta_deg, ext.first_hit_phi_deg)
    geometry = rec["sphere_geometry"]
    if "ind-ref" in on:
        geometry = {k: v for k, v in geometry.items()
                    if k not in ("auxiliary_lamp", "wall_reflectance")}
    if "no-ports" in on:  # the pipeline before it knew the wall's openings
        geometry = {k: v for k, v in geometry.items() if k != "ports"}
    camera_rec = rec["camera_intrinsics"]
    extra = ""
    if "pose-fit" in on:
        _aux_on(lab, clock)
        frame = sim.sphere_luminance() * sim.response
        _off(lab, "supply_aux")
        clock.advance(600.0)
        start = fe.camera_from_record({**camera_rec, "pitch_deg": 0.0, "roll_deg": 0.0})
        est = fe.estimate_pose(start, fe.geometry_from_record(geometry), frame)
        extra = (f"pitch {est.pitch_deg - camera_rec['pitch_deg']:+.3f}° "
                 f"roll {est.roll_deg - camera_rec['roll_deg']:+.3f}° off the truth")
        camera_rec = {**camera_rec, "pitch_deg": est.pitch_deg, "roll_deg": est.roll_deg}
    options = {}
    if "margin-1cm" in on:
        options["margin_m"] = 0.01
    lut = fe.build_lut(fe.camera_from_record(camera_rec), fe.geometry_from_record(geometry),
                       (size, size), theta, phi, **options)
    flat = np.array(rec["flat_field"]["flat"], np.float32)
    zero = np.zeros((size, size), np.float32)
    rows = []
    for dut in lab.lamps_of_kind("dut"):
        lamp = lab.lamp(dut)
        lab.mount(dut)
        _aux_on(lab, clock)
        ref = sim.sphere_luminance()
        if "ind-ref" in on:
            only_indirect_light(sim, lab, clock, ref)
        _off(lab, "supply_aux")
        _set(lab, clock, "supply_dut", lamp.rated_current_a, 2 * lamp.rated_voltage_v + 5)
        clock.advance(3600.0)
        img = sim.sphere_luminance()
        _off(lab, "supply_dut")
        clock.advance(600.0)
        if "noise" in on:
            # the sphere scene of the camera renders the lab as it is now: light it again
            n = 64 if "noise-64" in on else 16
            ref_f, ref_d = _captured_now(sim, lab, clock, "supply_aux", lab.lamp("aux"), 100.0,
                                         n)
            img_f, img_d = _captured_now(sim, lab, clock, "supply_dut", lamp, 99.9, n)
            if "noise-ref" in on:  # the DUT frame noise-free, on the reference's scale
                img_f, img_d = (img * sim.response).astype(np.float32), zero
            if "noise-dut" in on:
                ref_f, ref_d = (ref * sim.response).astype(np.float32), zero
            pipe = fe.FisheyePipeline(lut, dark=img_d, flat=flat, reference=ref_f,
                                      reference_dark=ref_d)
            dist = pipe.distribution(img_f)
        else:
            pipe = fe.FisheyePipeline(lut, dark=zero, flat=flat,
                                      reference=(ref * sim.response).astype(np.float32),
                                      reference_dark=zero)
            dist = pipe.distribution((img * sim.response).astype(np.float32))
        ks = spatial_correction_absolute(theta, phi, srdf, k_ext, dist.intensity_per_lm)
        i_true = lamp.intensity_per_lm
        if i_true.shape[1] == theta.size * 0 + phi.size - 1:
            i_true = np.concatenate([i_true, i_true[:, :1]], axis=1)
        ideal = spatial_correction_absolute(theta, phi, srdf, k_ext, i_true)
        kt = truth.absolute_truth(lab, dut, "reference")["ks"]
        rows.append((dut, ks, kt, ideal, dist.indirect_ratio, dist.aux_direct_ratio,
                     dist.aux_direct_source, fe.closeness_score(theta, phi,
                                                                dist.intensity_per_lm, i_true)))
    lab.mount(None)
    return rows, extra


def main(argv: list[str]) -> int:
    size = int(argv[1]) if len(argv) > 1 else 256
    cases = argv[2:] or ["base"]
    for case in cases:
        bad = [w for w in case.split("+") if w not in SWITCHES] if case != "base" else []
        if bad:
            print(f"unknown switch {bad[0]!r}; use base or switches joined by +: "
                  f"{', '.join(SWITCHES)}")
            return 2
        t0 = time.perf_counter()
        rows, extra = run(case, size)
        kind = "as captured" if "noise" in case else "noise-free"
        print(f"{case} ({size}² px, {kind}) {extra}  [{time.perf_counter() - t0:.0f} s]")
        print("  DUT          ks(fisheye)  ks(twin)   vs twin    ideal vs twin  fisheye vs ideal"
              "  c         β       closeness")
        for dut, ks, kt, ideal, c, beta, how, close in rows:
            print(f"  {dut:12s} {ks:.6f}    {kt:.6f}   {100 * (ks / kt - 1):+.4f} %"
                  f"  {100 * (ideal / kt - 1):+.4f} %      {100 * (ks / ideal - 1):+.4f} %"
                  f"        {c:.5f}  {beta:.4f} {how:4s} {close:6.2f}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
