"""Fisheye capture sequence as step functions the sequencer calls.

Each step talks to a :class:`spherelab.drivers.camera.Camera` (the interface only) and calls
``spherelab.photometry.fisheye`` for the math. Lamps and mounting are the sequencer's other
steps; where a step needs something moved (the flat-field opening, the checkerboard), it takes a
callable that does it — an operator prompt, a motorised rig, or, in the virtual lab, the
simulated camera's scene controls.

Order (decision 0007): geometric calibration (once per lens) → flat-field scan (once per camera)
→ per DUT: reference image (auxiliary lamp alone, DUT mounted unlit) → DUT image (DUT lit and
stable, auxiliary off) → distribution → ks (3.5).
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from spherelab.drivers.camera import AveragedFrame, Camera, FrameMeta
from spherelab.photometry import fisheye as fe
from spherelab.photometry.camera import FisheyeCamera
from spherelab.photometry.sphere import spatial_correction_absolute

from . import compute
from .context import CalibrationMissing, DefinitionError, StepContext
from .steps import slot


class FisheyeStepError(RuntimeError):
    """A capture step could not reach a usable image (what to do is in the message)."""


@dataclass(frozen=True)
class Capture:
    """A dark-corrected-ready capture: the N-frame average and its dark at the same exposure.
    ``halves`` (when N ≥ 2 and the dark's N ≥ 2): the image and dark averaged over each half of
    their frames apart, ((image_a, dark_a), (image_b, dark_b)) — two independent captures whose
    difference shows the noise of the whole (the image is their frame-weighted mean)."""

    image: AveragedFrame
    dark: AveragedFrame
    halves: tuple[tuple[AveragedFrame, AveragedFrame],
                  tuple[AveragedFrame, AveragedFrame]] | None = None

    @property
    def exposure_us(self) -> float:
        return self.image.exposure_us


def _halves(acquire: Callable[[int], AveragedFrame], n: int
            ) -> tuple[AveragedFrame, tuple[AveragedFrame, AveragedFrame] | None]:
    """``n`` frames as two half averages and their frame-weighted mean (the same N-frame
    average the camera gives); one average and None when n < 2."""
    if n < 2:
        return acquire(n), None
    a = acquire(n // 2)
    b = acquire(n - n // 2)
    na, nb = len(a.metas), len(b.metas)
    return AveragedFrame((a.data * na + b.data * nb) / (na + nb), a.metas + b.metas), (a, b)


def _dark_halves(camera: Camera, n: int
                 ) -> tuple[AveragedFrame, tuple[AveragedFrame, AveragedFrame] | None]:
    camera.set_shutter(True)
    try:
        return _halves(camera.acquire_average, n)
    finally:
        camera.set_shutter(False)


def auto_exposure(camera: Camera, *, target_fill: float = 0.7, start_us: float | None = None,
                  max_iterations: int = 8, percentile: float = 99.9) -> float:
    """Set the exposure so the ``percentile`` pixel sits at ``target_fill`` of full scale (the
    response stays linear well below saturation). Returns the exposure in µs."""
    full = camera.full_scale_adu()
    t = float(start_us or camera.get_exposure_us())
    for _ in range(max_iterations):
        camera.set_exposure_us(t)
        level = float(np.percentile(camera.acquire().data, percentile))
        if level <= 0:
            t *= 10.0
            continue
        ratio = target_fill * full / level
        if 0.95 < ratio < 1.05 and level < 0.98 * full:
            return t
        # a saturated frame hides how far over it is: step down hard
        t *= 0.3 if level >= 0.98 * full else ratio
    camera.set_exposure_us(t)
    return t


def capture(camera: Camera, *, n_frames: int = 16, n_dark: int = 8,
            exposure_us: float | None = None, target_fill: float = 0.7,
            percentile: float = 99.9) -> Capture:
    """Auto-expose (unless ``exposure_us``; the ``percentile`` pixel at ``target_fill``),
    average ``n_frames``, then the dark at the same exposure with the shutter closed (each
    as two half averages, kept in :attr:`Capture.halves`)."""
    if exposure_us is None:
        auto_exposure(camera, target_fill=target_fill, percentile=percentile)
    else:
        camera.set_exposure_us(exposure_us)
    # in two halves (the same frames): their difference is the capture's own noise
    image, image_halves = _halves(camera.acquire_average, n_frames)
    if float(np.max(image.data)) >= 0.98 * camera.full_scale_adu():
        raise FisheyeStepError("the image saturates; lower the exposure or use an HDR bracket")
    dark, dark_halves = _dark_halves(camera, n_dark)
    halves = None
    if image_halves is not None and dark_halves is not None:
        halves = ((image_halves[0], dark_halves[0]), (image_halves[1], dark_halves[1]))
    return Capture(image, dark, halves)


def reference_image(camera: Camera, **kw: Any) -> Capture:
    """The auxiliary lamp alone (the DUT mounted but unlit): its inter-reflected light, plus
    its direct light where the baffle does not stop it (the pipeline takes that out when the
    sphere_geometry record places the lamp). The wall next to the lamp's port is a few times
    brighter than the rest, so the exposure is set by the brightest pixel."""
    kw.setdefault("percentile", 100.0)
    return capture(camera, **kw)


def dut_image(camera: Camera, **kw: Any) -> Capture:
    """The DUT lit and stable, the auxiliary lamp off."""
    return capture(camera, **kw)


def flat_field_scan(camera: Camera, positions_deg: Sequence[tuple[float, float]],
                    move_opening: Callable[[float, float], None], *, n_frames: int = 2,
                    n_dark: int = 4, exposure_us: float | None = None) -> np.ndarray:
    """Publication IV: move the sphere opening to each (x, y) camera-frame angle, capture, and
    synthesise F (4.29)."""
    if exposure_us is not None:
        camera.set_exposure_us(exposure_us)
    dark = camera.dark_frame(n_dark).data
    frames = []
    for x_deg, y_deg in positions_deg:
        move_opening(x_deg, y_deg)
        frames.append(camera.acquire_average(n_frames).data)
    return fe.synthesise_flat_field(frames, dark)


def scan_positions(max_angle_deg: float = 88.0, step_deg: float = 14.0) -> list[tuple[float,
                                                                                        float]]:
    """A square grid of opening directions whose disc covers the field of view."""
    k = np.arange(-max_angle_deg, max_angle_deg + 1e-9, step_deg)
    reach = max_angle_deg + step_deg
    return [(float(x), float(y)) for x in k for y in k if np.hypot(x, y) <= reach]


def geometric_calibration(camera: Camera, poses: Sequence[Any], show_board: Callable[[Any], None],
                          *, pattern_size: tuple[int, int], square_size_m: float,
                          sphere_radius_m: float, pitch_deg: float = 0.0,
                          roll_deg: float = 0.0, n_frames: int = 2) -> fe.CheckerboardCalibration:
    """Show the checkerboard in each pose, capture, and calibrate with cv2.fisheye."""
    images = []
    for pose in poses:
        show_board(pose)
        images.append(camera.acquire_average(n_frames).data)
    return fe.calibrate_checkerboard(images, pattern_size, square_size_m, sphere_radius_m,
                                     pitch_deg=pitch_deg, roll_deg=roll_deg)


@dataclass(frozen=True)
class FisheyeResult:
    ks: float
    distribution: fe.FisheyeDistribution
    exposure_dut_us: float
    exposure_reference_us: float


def distribution_and_ks(lut: fe.FisheyeLut, flat: np.ndarray, reference: Capture, dut: Capture,
                        srdf: np.ndarray, intensity_std: np.ndarray) -> FisheyeResult:
    """DUT capture → distribution → ks (3.5), with the SRDF and the standard lamp's
    distribution on the LUT's grid."""
    pipe = fe.FisheyePipeline(lut, dark=dut.dark.data, flat=flat,
                              reference=reference.image.data,
                              reference_dark=reference.dark.data)
    dist = pipe.distribution(dut.image.data)
    ks = fe.spatial_correction_from_distribution(dist, srdf, intensity_std)
    return FisheyeResult(ks, dist, dut.exposure_us, reference.exposure_us)


def evaluated_u_inputs(lut: fe.FisheyeLut, flat: np.ndarray, reference: Capture, dut: Capture
                       ) -> dict[str, Any]:
    """The fisheye inputs of u(ks), evaluated from this capture's own data: ``indirect_u_rel``
    (u of the subtracted indirect level relative to it, from its spread between independent
    regions of the shadowed wall), ``cell_noise_rel`` (the recovered direct light's per-cell
    noise, relative rms, from the two half captures of the DUT and the reference image) and
    ``fill_u_rel`` (the hidden-cell fill's rms relative error on a ring of seen cells left out
    and filled the same way), each with its ``method`` under ``u_methods``. An input the data
    cannot give (shadows in one region only, no halves kept, no hidden cell) is left out, so
    the budget falls back to its documented default and says so."""
    pipe = fe.FisheyePipeline(lut, dark=dut.dark.data, flat=flat,
                              reference=reference.image.data,
                              reference_dark=reference.dark.data)
    out: dict[str, Any] = {}
    methods: dict[str, str] = {}
    halves: list[tuple[fe.FisheyePipeline, np.ndarray]] = []
    if dut.halves is not None and reference.halves is not None:
        for (img, dark), (ref, ref_dark) in zip(dut.halves, reference.halves, strict=True):
            halves.append((fe.FisheyePipeline(lut, dark=dark.data, flat=flat,
                                              reference=ref.data,
                                              reference_dark=ref_dark.data), img.data))
    level = pipe.indirect_level_u(dut.image.data, halves=halves)
    if level.u_rel is not None:
        out["indirect_u_rel"] = float(level.u_rel)
        noise_from = ("each tile's noise from the half captures, the rest of the scatter as "
                      "the level's own variation over the wall" if halves else
                      "no half captures kept: all of the scatter taken as the level's own")
        methods["indirect_u_rel"] = (
            f"the indirect level's spread between {level.regions} independent "
            f"{level.region_px}-px image tiles of the shadowed wall ({noise_from}), "
            "propagated to the count-weighted level (and β's fit) the pipeline subtracts, "
            "relative to it")
    if halves:
        cells = [(p.direct_cells(img), p.seen) for p, img in halves]
        seen = pipe.seen & cells[0][1] & cells[1][1]
        noise = fe.cell_noise_from_halves(cells[0][0], cells[1][0], seen, lut.theta_deg)
        out["cell_noise_rel"] = float(noise.u_rel)
        methods["cell_noise_rel"] = (
            f"half-capture difference: the DUT and reference images (and darks) averaged over "
            f"each half of their frames apart, (a − b)/2 per cell over {noise.cells} seen cells, "
            "solid-angle weighted relative rms")
    check = fe.fill_leave_out(pipe.direct_cells(dut.image.data), pipe.seen, lut.theta_deg)
    if check is not None:
        out["fill_u_rel"] = float(check.u_rel)
        out["fill_leave_out_flux_rel"] = float(check.flux_error_rel)
        methods["fill_u_rel"] = (
            f"leave-out: {check.cells} seen cells in a {check.ring_cells}-cell ring around the "
            "hidden ones filled harmonically as they are, rms relative error against what was "
            "seen (solid-angle weighted)")
    out["u_methods"] = methods
    return out


def lut_for(camera_model: FisheyeCamera, geometry: fe.SphereGeometry, camera: Camera,
            theta_deg: ArrayLike, phi_deg: ArrayLike, **kw: Any) -> fe.FisheyeLut:
    """The look-up table for the camera's present region (built once per geometry, then
    reused from the cache)."""
    _, _, w, h = camera.get_region()
    return fe.cached_lut(camera_model, geometry, (h, w), theta_deg, phi_deg, **kw)


# --- the sequencer's step --------------------------------------------------------------------

def fisheye_capture(ctx: StepContext, dut: str | None, kind: str, n_frames: int,
                    n_dark: int) -> None:
    """The ``fisheye_capture`` step (registered in ``protocols.steps.STEPS``, whose entry
    documents it): a ``reference`` capture, or the ``distribution`` capture and ks."""
    camera = ctx.instruments.camera
    if camera is None:
        ctx.record("fisheye_skipped", None, kind="note", extra={"reason": "no camera"})
        return
    if kind not in ("reference", "distribution", "geometric", "flat_field"):
        raise DefinitionError(f"fisheye_capture kind={kind!r}; use reference, distribution, "
                            "geometric or flat_field")
    if kind in ("geometric", "flat_field"):
        ctx.record("fisheye_skipped", None, kind="note",
                   extra={"reason": f"{kind} captures need the pipeline's target/scan "
                          "controls; run them with protocols.fisheye"})
        return
    # the lens model and the sphere's geometry come from records only: a camera reports what
    # a GenICam/V4L2 device reports (identity, sensor, formats), never its calibration
    cam_rec = ctx.calibrations.get("camera_intrinsics")
    geo_rec = ctx.calibrations.get("sphere_geometry")
    missing = [k for k, r in (("camera_intrinsics", cam_rec), ("sphere_geometry", geo_rec))
               if r is None]
    if cam_rec is None or geo_rec is None:
        raise CalibrationMissing(
            f"the fisheye method needs the {' and '.join(missing)} record"
            f"{'s' if len(missing) > 1 else ''}: calibrate the camera (protocol "
            "fisheye_calibration → camera_intrinsics) and give the sphere's drawing "
            "(sphere_geometry) in [calibrations] or upload them with POST /calibrations/{kind}")
    if "Mono16" in camera.pixel_formats:
        camera.set_pixel_format("Mono16")  # the direct share is a few % of the wall signal
    if kind == "reference":
        cap = reference_image(camera, n_frames=int(n_frames), n_dark=int(n_dark))
        ctx.scratch[("fisheye_reference", dut)] = cap
        extra: dict[str, Any] = {"dut": dut, "exposure_us": cap.exposure_us}
        if ctx.put_file is not None:
            # durable: a run resumed after a crash in the DUT part still has its reference
            sha: str | None = ctx.put_file(_capture_bytes(cap),
                                           f"fisheye-reference-{dut}.npz", "application/x-npz")
            slot(ctx.state, "fisheye_reference")[str(dut)] = sha
            extra["sha256"] = sha
        ctx.record("fisheye.reference", float(np.mean(cap.image.data)), "ADU",
                   instrument="camera", extra=extra)
        return
    ref = ctx.scratch.get(("fisheye_reference", dut))
    sha = (ctx.state.get("fisheye_reference") or {}).get(str(dut))
    if ref is None and sha is not None and ctx.get_file is not None:
        ref = _capture_from_bytes(ctx.get_file(sha))
        ctx.record("fisheye.reference_reloaded", None, kind="note", instrument="camera",
                   extra={"dut": dut, "sha256": sha})
    if ref is None:
        ctx.record("fisheye_skipped", None, kind="note",
                   extra={"reason": "no reference image in this run's memory (resumed?); ks "
                          "from the stored distribution", "dut": dut})
        return
    img = dut_image(camera, n_frames=int(n_frames), n_dark=int(n_dark))
    srdf = compute.record(ctx.calibrations, "srdf", "the fisheye ks needs the SRDF")
    standard = (ctx.state.get("standard") or {}).get("lamp")
    absolute = "first_hit_theta_deg" in ctx.parameters  # the absolute method: no standard lamp
    if absolute:
        cert = None
    else:
        cert = compute.record(ctx.calibrations, f"standard_lamp.{standard}", "ks needs I_std")
    theta, phi = np.asarray(srdf["theta_deg"]), np.asarray(srdf["phi_deg"])
    key = ("fisheye_lut", json.dumps(cam_rec, sort_keys=True), json.dumps(geo_rec,
                                                                          sort_keys=True))
    lut = ctx.scratch.get(key)
    if lut is None:
        lut = lut_for(fe.camera_from_record(cam_rec), fe.geometry_from_record(geo_rec),
                              camera, theta, phi)
        ctx.scratch[key] = lut
    flat_rec = ctx.calibrations.get("flat_field")
    # the flat field cancels in the reference ratio (decision 0007); ones when none is on file
    flat = np.asarray(flat_rec["flat"], np.float32) if flat_rec else np.ones(lut.shape,
                                                                             np.float32)
    k_map = np.asarray(srdf["srdf"])
    # (3.5) needs the standard lamp's distribution; the absolute method's (3.12) does not, so
    # there the isotropic stand-in only fills the unused ks (3.5) slot
    i_std = (compute.intensity_on_grid(cert, srdf["theta_deg"], srdf["phi_deg"])
             if cert is not None else np.ones_like(k_map))
    result = distribution_and_ks(lut, flat, ref, img, k_map, i_std)
    entry: dict[str, Any] = {"direct_share": float(result.distribution.direct_share),
                             "indirect_ratio": float(result.distribution.indirect_ratio),
                             # β: the auxiliary lamp's direct light taken out of the reference
                             "aux_direct_ratio": float(result.distribution.aux_direct_ratio),
                             "aux_direct_source": result.distribution.aux_direct_source,
                             "exposure_dut_us": float(result.exposure_dut_us),
                             # for u(ks): the recovered distribution and which cells were filled
                             "distribution": compute.coarse_distribution(result.distribution)}
    # u(ks)'s fisheye inputs, from this capture's own images
    entry.update(evaluated_u_inputs(lut, flat, ref, img))
    if absolute:
        k_ext = compute.srdf_at(theta, phi, k_map, float(ctx.parameters["first_hit_theta_deg"]),
                                float(ctx.parameters["first_hit_phi_deg"]))
        ks = float(spatial_correction_absolute(
            theta, phi, k_map, k_ext, result.distribution.intensity_per_lm))  # (3.12)
        entry["ks_absolute"] = ks
    else:
        ks = float(result.ks)
        entry["ks"] = ks
    if ctx.put_file is not None:
        # the recovered distribution itself, for the run's exports (IES/LDT) and report
        entry["distribution_sha256"] = ctx.put_file(
            _distribution_bytes(result.distribution), f"fisheye-distribution-{dut}.npz",
            "application/x-npz")
    slot(ctx.state, f"duts.{dut}")["fisheye"] = entry
    ctx.record("fisheye.ks", ks, kind="computed", instrument="camera",
               extra={"dut": dut, "direct_share": entry["direct_share"],
                      "equation": "3.12" if absolute else "3.5"})


def _capture_bytes(cap: Any) -> bytes:
    """A fisheye capture (averaged image + dark + their metadata, and its half averages when
    it kept them) as one .npz blob."""
    frames = {"image": cap.image, "dark": cap.dark}
    if cap.halves is not None:
        for tag, (img, dark) in zip("ab", cap.halves, strict=True):
            frames[f"image_{tag}"] = img
            frames[f"dark_{tag}"] = dark
    arrays: dict[str, Any] = {}
    for key, frame in frames.items():
        arrays[key] = frame.data
        arrays[f"{key}_metas"] = json.dumps([dataclasses.asdict(m) for m in frame.metas])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _distribution_bytes(dist: fe.FisheyeDistribution) -> bytes:
    """The fisheye-recovered distribution (normalised to 1 lm by (2.3)) as one .npz blob:
    ``theta_deg``, ``phi_deg`` (closed 0…360), ``intensity_per_lm`` (cd/lm) and ``seen``."""
    buf = io.BytesIO()
    np.savez_compressed(buf, theta_deg=dist.theta_deg, phi_deg=dist.phi_deg,
                        intensity_per_lm=dist.intensity_per_lm, seen=dist.seen)
    return buf.getvalue()


def _capture_from_bytes(data: bytes) -> Any:
    with np.load(io.BytesIO(data)) as z:
        def frame(key: str) -> AveragedFrame:
            metas = tuple(FrameMeta(**m) for m in json.loads(str(z[f"{key}_metas"])))
            return AveragedFrame(np.array(z[key]), metas)

        halves = None
        if "image_a" in z.files:
            halves = ((frame("image_a"), frame("dark_a")), (frame("image_b"), frame("dark_b")))
        return Capture(frame("image"), frame("dark"), halves)
