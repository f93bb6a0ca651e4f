"""Fisheye ks (3.12) of the small sphere's DUTs against the twin's truth, one thing switched at a
time: where the radiosity render's error on the 0.5 m sphere comes from.

The small scenario (``simulators/scenarios/small.toml``), noise-free frames of the simulated
camera (luminance × the sensor's response, no dark), the records ``spherelab sim
--calibrations all`` derives from the truth, the product's pipeline (``photometry.fisheye``) and
the absolute method's ks (3.12) with K_ext the SRDF at the beam's first hit, as
``protocols.fisheye`` computes it. Per DUT: the fisheye ks against the twin's
(``truth.absolute_truth``), and against (3.12) of the lamp's own distribution with the same
record (``ideal``: what a perfect distribution gives; its gap to the twin is the record's).

Switches (cases, each against the ``base`` case: radiosity render, truth records):

* ``lab``: the camera renders the analysis' own image model;
* ``ind-ref``: the reference frame made of the auxiliary lamp's inter-reflected light only and
  the lamp left out of the geometry (decision 0007's premise: no β to fit);
* ``pose-fit``: the pose fitted from the auxiliary lamp's frame (``estimate_pose`` from pitch =
  roll = 0) handed to the analysis instead of the truth's — a diagnostic of this bench only;
* ``mesh``: the twin's wall mesh 3× finer (``mesh_cells`` 2400);
* ``margin-1cm``: the LUT's edge margin 1 cm as before (now ``fe.MARGIN_PER_RADIUS``·Rs,
  3 mm here);
* ``no-ports``: the ports left out of the geometry (the pipeline before it excluded them);
* ``before``: both (the pipeline as it was);
* ``noise``: the frames as the sequencer captures them (``protocols.fisheye.capture``): the
  sensor's shot and read noise, dark and black level, Mono16, the exposure putting the
  brightest pixel (reference) or the 99.9th percentile (DUT) at 0.7 of full scale, 16 frames
  averaged less a 4-frame dark; ``noise-margin-1cm``, ``noise-no-ports``, ``noise-before``
  with the switches above;
  ``noise-ref`` / ``noise-dut`` only that frame as captured; ``noise-64`` 64 frames;
  ``noise-lab`` on the lab render.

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

from spherelab.photometry import fisheye as fe
from spherelab.photometry.sphere import spatial_correction_absolute
from spherelab.protocols import compute
from spherelab.simulators import truth
from spherelab.simulators.clock import ManualClock
from spherelab.simulators.fisheye_camera import FisheyeCameraSim, SensorModel
from spherelab.simulators.lab import VirtualLab
from spherelab.simulators.records import station_records

SCENARIO = Path(__file__).resolve().parents[1] / "simulators" / "scenarios" / "small.toml"
CASES = ("base", "lab", "ind-ref", "pose-fit", "mesh", "margin-1cm", "no-ports", "before",
         "noise", "noise-ref", "noise-dut", "noise-64", "noise-lab", "noise-margin-1cm",
         "noise-no-ports", "noise-before")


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


def run(case: str, size: int) -> list[tuple]:
    clock = ManualClock()
    lab = VirtualLab.from_scenario(_scenario(2400 if case == "mesh" else None), clock=clock,
                                   seed=1)
    sim = FisheyeCameraSim(lab, sensor=SensorModel(width=size, height=size), seed=7,
                           render="lab" if case in ("lab", "noise-lab") else "radiosity")
    lab.camera_sims = {"fisheye": sim}
    rec = station_records(lab, "all")
    theta = np.array(rec["srdf"]["theta_deg"])
    phi = np.array(rec["srdf"]["phi_deg"])
    srdf = np.array(rec["srdf"]["srdf"])
    ext = lab.lamp("reference")
    k_ext = compute.srdf_at(theta, phi, srdf, ext.first_hit_theta_deg, ext.first_hit_phi_deg)
    geometry = rec["sphere_geometry"]
    if case == "ind-ref":
        geometry = {k: v for k, v in geometry.items()
                    if k not in ("auxiliary_lamp", "wall_reflectance")}
    if case.endswith(("no-ports", "before")):  # the pipeline before it knew the wall's openings
        geometry = {k: v for k, v in geometry.items() if k != "ports"}
    camera_rec = rec["camera_intrinsics"]
    extra = ""
    if case == "pose-fit":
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
    if case.endswith(("margin-1cm", "before")):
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
        if case == "ind-ref":
            sc = sim._scene
            x = sc.state()[1]
            term = sc._source("aux")[2]
            ind = (sc.arriving("aux", x) - term.irradiance / term.flux)[sc.cell]
            flux = lab.lamp("aux").flux_lm(clock.now())
            inside = ref[sim._in_circle]
            ref[sim._in_circle] = np.where(sc.pix_wall, flux * sc.rho_px / math.pi * ind,
                                           inside)
        _off(lab, "supply_aux")
        _set(lab, clock, "supply_dut", lamp.rated_current_a, 2 * lamp.rated_voltage_v + 5)
        clock.advance(3600.0)
        img = sim.sphere_luminance()
        _off(lab, "supply_dut")
        clock.advance(600.0)
        if case.startswith("noise"):
            # the sphere scene of the camera renders the lab as it is now: light it again
            n = 64 if case == "noise-64" else 16
            ref_f, ref_d = _captured_now(sim, lab, clock, "supply_aux", lab.lamp("aux"), 100.0,
                                         n)
            img_f, img_d = _captured_now(sim, lab, clock, "supply_dut", lamp, 99.9, n)
            if case == "noise-ref":  # the DUT frame noise-free, on the reference's scale
                img_f, img_d = (img * sim.response).astype(np.float32), zero
            if case == "noise-dut":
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
        if case not in CASES:
            print(f"unknown case {case!r}; use {', '.join(CASES)}")
            return 2
        t0 = time.perf_counter()
        rows, extra = run(case, size)
        kind = "as captured" if case.startswith("noise") else "noise-free"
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
