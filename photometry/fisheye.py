"""The fisheye camera method for ks (docs/method.md; Publications I, II, IV).

A camera in a sphere port images the inner wall while the DUT burns at the centre. This module is
the pure math of the pipeline; the capture sequence is ``spherelab.protocols.fisheye``. Decision
record: docs/decisions/0007-fisheye-pipeline.md.

Pipeline
--------
1. Geometry: the lens and pose (:class:`~spherelab.photometry.camera.FisheyeCamera`) from a
   calibration file (:func:`camera_from_file`) or from checkerboard images
   (:func:`calibrate_checkerboard`, ``cv2.fisheye.calibrate`` — the reference implementation of
   the Kannala–Brandt model (4.17); OpenCV is used in this one photometry module only), plus the
   sphere's occluders (:class:`Disc`, :class:`Rod`: baffles and the lamp holder).
2. Flat field by the Publication IV method (:func:`synthesise_flat_field`): frames of an
   integrating-sphere opening scanned across the field of view give, per pixel, the response to
   one uniform radiance; G′ = (G − D)/F (4.29).
3. Look-up table (:func:`build_lut`), once per geometry: every (θ, φ) cell of the analysis grid
   is split into ``supersample²`` sub-directions; each is taken to its wall point (the inverse of
   (4.26)–(4.28): ``direction_to_world`` then ``FisheyeCamera.project``), so a frame is resampled
   onto the grid by one ``cv2.remap`` and a block mean. Sub-directions the camera cannot see
   (outside the image circle, behind a baffle, the holder or its rod, or in a port: no wall
   there) and those whose direct light an occluder blocks are flagged; the indirect-light
   estimate uses the second set.
4. Direct/indirect separation (:meth:`FisheyePipeline.distribution`): the DUT image is divided by a
   reference image of the auxiliary lamp alone (its direct light is baffled, so it lights the
   wall with inter-reflected light only, ∝ ρ(P)·camera response); the ratio is then
   a·I_DUT(θ,φ) + c with c uniform. c is the mean ratio over the wall that the DUT's direct light
   cannot reach (the holder's shadow), and q − c ∝ I_DUT.
5. Hidden cells (no usable sub-direction in at least half the cell) are filled by the harmonic
   (Laplace) interpolation of the seen cells on the (θ, φ) grid — the smoothest surface through
   the boundary (:func:`harmonic_fill`).
6. ks from (3.5) with the sphere's SRDF (:func:`spatial_correction_from_distribution`) and the
   closeness of the recovered distribution to another (:func:`closeness_score`).

Closeness score (defined here; the reference's Publication II equation 2 is not reproduced in
the text): with both distributions normalised to 1 lm by (2.3),
``closeness = 100 · (1 − ½ ∫ |I_a − I_b| dΩ)`` — 100 minus the total-variation distance between
the two as distributions of flux over directions, in percent. 100 means identical shapes; 0
means the two put their light into disjoint directions. It is symmetric, scale-free and reads as
"the share of the flux both distributions agree on".
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from ._validate import BoolArray, FloatArray, as_float_array
from .camera import MAPPINGS, FisheyeCamera, direction_to_world
from .errors import (
    GridCoverageError,
    NegativeValueError,
    PhotometryError,
    ShapeMismatchError,
    ZeroDenominatorError,
)
from .sphere import flux_from_intensity, spatial_correction

__all__ = [
    "AuxiliaryDirectError",
    "AuxiliaryLamp",
    "CalibrationFileError",
    "CellNoise",
    "CheckerboardCalibration",
    "Disc",
    "FillCheck",
    "FisheyeDistribution",
    "FisheyeLut",
    "FisheyePipeline",
    "IndirectLevelU",
    "NoIndirectRegionError",
    "PoseEstimate",
    "Rod",
    "ShadowCone",
    "SphereGeometry",
    "aux_direct_shape",
    "build_lut",
    "cached_lut",
    "calibrate_checkerboard",
    "camera_from_file",
    "camera_from_record",
    "camera_to_record",
    "cell_noise_from_halves",
    "closeness_score",
    "estimate_pose",
    "fill_leave_out",
    "geometry_from_record",
    "geometry_to_record",
    "harmonic_fill",
    "hdr_merge",
    "rays_blocked",
    "spatial_correction_from_distribution",
    "synthesise_flat_field",
]


class CalibrationFileError(PhotometryError):
    """A camera calibration file is missing, unreadable or has a bad/missing key."""


class NoIndirectRegionError(PhotometryError):
    """The look-up table has no visible wall that the DUT's direct light cannot reach."""


# ---------------------------------------------------------------------------------------------
# occluders: what blocks a line of sight or the DUT's direct light


@dataclass(frozen=True)
class Disc:
    """A flat disc (baffle, holder plate) in world coordinates (m): centre, unit normal, radius."""

    name: str
    centre_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius_m: float


@dataclass(frozen=True)
class Rod:
    """A cylinder of radius ``radius_m`` along the segment start → end (world, m)."""

    name: str
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    radius_m: float


@dataclass(frozen=True)
class ShadowCone:
    """Wall directions within ``radius_deg`` of (θ, φ) get no direct light from the centre (a
    port behind its baffle); the camera's view is not blocked by it."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float


@dataclass(frozen=True)
class Port:
    """An opening in the wall: the directions within ``radius_deg`` of (θ, φ) seen from the
    centre. There is no wall there — the camera sees into the port (dark, or whatever lies
    beyond it) — so no sub-direction in it is used for the DUT's light or the indirect level."""

    name: str
    theta_deg: float
    phi_deg: float
    radius_deg: float


@dataclass(frozen=True)
class AuxiliaryLamp:
    """The auxiliary lamp as the sphere's drawing declares it: a point source at
    ``position_m`` (world, m) radiating alike in every direction, behind the occluder named
    ``baffle``. Its direct light reaches every wall point that no occluder hides from it; the
    pipeline takes that light out of the reference image (decision 0016)."""

    name: str
    position_m: tuple[float, float, float]
    baffle: str


@dataclass(frozen=True)
class SphereGeometry:
    """The sphere radius, the objects inside it that cast shadows or hide the wall, wall
    regions known to lie in shadow, the auxiliary lamp (None: not declared, its light taken as
    inter-reflected only), the wall's mean reflectance (None: not declared) and the ports (the
    wall's openings, never used as wall)."""

    radius_m: float
    occluders: tuple[Disc | Rod, ...] = ()
    shadows: tuple[ShadowCone, ...] = ()
    auxiliary: AuxiliaryLamp | None = None
    wall_reflectance: float | None = None
    ports: tuple[Port, ...] = ()


def _cone_shadow(wall: FloatArray, cones: Sequence[ShadowCone | Port],
                 margin_deg: float) -> BoolArray:
    out = np.zeros(wall.shape[:-1], bool)
    if not cones:
        return out
    unit = wall / np.linalg.norm(wall, axis=-1, keepdims=True)
    for c in cones:
        axis = direction_to_world(c.theta_deg, c.phi_deg)
        ang = np.degrees(np.arccos(np.clip(unit @ axis, -1.0, 1.0)))
        out |= ang < c.radius_deg + margin_deg
    return out


def geometry_to_record(geometry: SphereGeometry) -> dict[str, Any]:
    """A plain dict (JSON-ready) of the geometry; :func:`geometry_from_record` reads it back."""
    out = []
    for o in geometry.occluders:
        if isinstance(o, Disc):
            out.append({"kind": "disc", "name": o.name, "centre_m": list(o.centre_m),
                        "normal": list(o.normal), "radius_m": o.radius_m})
        else:
            out.append({"kind": "rod", "name": o.name, "start_m": list(o.start_m),
                        "end_m": list(o.end_m), "radius_m": o.radius_m})
    shadows = [{"name": c.name, "theta_deg": c.theta_deg, "phi_deg": c.phi_deg,
                "radius_deg": c.radius_deg} for c in geometry.shadows]
    record: dict[str, Any] = {"radius_m": geometry.radius_m, "occluders": out,
                              "shadows": shadows}
    aux = geometry.auxiliary
    if aux is not None:
        record["auxiliary_lamp"] = {"name": aux.name, "position_m": list(aux.position_m),
                                    "baffle": aux.baffle}
    if geometry.wall_reflectance is not None:
        record["wall_reflectance"] = geometry.wall_reflectance
    if geometry.ports:
        record["ports"] = [{"name": p.name, "theta_deg": p.theta_deg, "phi_deg": p.phi_deg,
                            "radius_deg": p.radius_deg} for p in geometry.ports]
    return record


def _vec3(value: Any) -> tuple[float, float, float]:
    # Not length-checked here (as before): a vector of the wrong length fails where it is used.
    return cast("tuple[float, float, float]", tuple(map(float, value)))


def geometry_from_record(
    record: dict[str, Any], *, source: str = "geometry record"
) -> SphereGeometry:
    """The sphere geometry from :func:`geometry_to_record`'s dict (a calibration record)."""
    try:
        occ: list[Disc | Rod] = []
        for n, o in enumerate(record.get("occluders", [])):
            kind = o["kind"]
            if kind == "disc":
                occ.append(Disc(str(o["name"]), _vec3(o["centre_m"]), _vec3(o["normal"]),
                                float(o["radius_m"])))
            elif kind == "rod":
                occ.append(Rod(str(o["name"]), _vec3(o["start_m"]), _vec3(o["end_m"]),
                               float(o["radius_m"])))
            else:
                raise CalibrationFileError(f"{source}: occluders[{n}] kind {kind!r} is neither "
                                           "'disc' nor 'rod'")
        cones = tuple(ShadowCone(str(c["name"]), float(c["theta_deg"]), float(c["phi_deg"]),
                                 float(c["radius_deg"])) for c in record.get("shadows", []))
        aux = None
        a = record.get("auxiliary_lamp")
        if a is not None:
            aux = AuxiliaryLamp(str(a["name"]), _vec3(a["position_m"]), str(a["baffle"]))
            if aux.baffle not in {o.name for o in occ}:
                raise CalibrationFileError(
                    f"{source}: auxiliary_lamp.baffle {aux.baffle!r} names no occluder; declare "
                    "the auxiliary lamp's baffle among the occluders")
        rho = record.get("wall_reflectance")
        rs = float(record["radius_m"])
        ports = []
        for p in record.get("ports", []):
            if "radius_deg" in p:
                radius_deg = float(p["radius_deg"])
            else:  # the opening's radius in metres: the half-angle it subtends at the centre
                radius_deg = math.degrees(math.asin(min(float(p["radius_m"]) / rs, 1.0)))
            ports.append(Port(str(p["name"]), float(p["theta_deg"]), float(p["phi_deg"]),
                              radius_deg))
        return SphereGeometry(rs, tuple(occ), cones, aux, None if rho is None else float(rho),
                              tuple(ports))
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationFileError(f"{source}: bad or missing key {exc}; see "
                                   "geometry_to_record for the layout") from None


def rays_blocked(origin_m: ArrayLike, directions: ArrayLike, occluders: Sequence[Disc | Rod], *,
                 inflate_m: float = 0.0) -> BoolArray:
    """Whether the segment origin → origin + direction (t in (0, 1)) hits any occluder.

    ``directions`` (..., 3): from the origin to the wall point, so t = 1 is the wall.
    ``inflate_m`` grows (> 0) or shrinks (< 0) every occluder's radius: a margin for the pixels
    an edge blurs, or a core region safely inside a shadow.
    """
    o = np.asarray(origin_m, float).reshape(3)
    d = np.asarray(directions, float)
    (blocked,) = _blocked_by(o, d.reshape(-1, 3), occluders, (float(inflate_m),))
    return blocked.reshape(d.shape[:-1])


#: the rays in a long rod's bounding ball are sifted again through the balls of its pieces (no
#: longer than this many rod radii, at most this many pieces) before the exact test: one ball
#: round a long thin rod takes in several times the rays that can meet it, and more pieces
#: cost more passes than the exact test they save
_ROD_PIECE_RADII = 4.0
_ROD_PIECES_MAX = 4


def _ball_candidates(o: FloatArray, flat: FloatArray, length: FloatArray, centre: FloatArray,
                     bound: float) -> BoolArray | None:
    """The rays of ``flat`` (from ``o``, ``length`` their lengths) that can meet the ball of
    radius ``bound`` round ``centre`` — inside its tangent cone from ``o`` and long enough to
    reach it; None when ``o`` lies in the ball (every ray can)."""
    v = centre - o
    dist = float(np.linalg.norm(v))
    if dist <= bound * (1 + 1e-6):
        return None
    cos_lim = math.sqrt(max(0.0, 1.0 - (bound / dist) ** 2)) * (1 - 1e-9)
    near: BoolArray = (flat @ (v / dist) >= cos_lim * length) & (length >= dist - bound)
    return near


def _blocked_by(o: FloatArray, flat: FloatArray, occluders: Sequence[Disc | Rod],
                inflates: Sequence[float], length: FloatArray | None = None) -> list[BoolArray]:
    """:func:`rays_blocked` of the rays ``flat`` (n, 3) from ``o`` for each margin of
    ``inflates`` at once: the rays that can meet an occluder are found once, for the largest
    margin, and the exact test runs on those alone for every margin. ``length`` the rays'
    lengths if the caller has them."""
    eps = 1e-9
    n = flat.shape[0]
    outs = [np.zeros(n, bool) for _ in inflates]
    grow = max(inflates)
    for occ in occluders:
        radii = [occ.radius_m + m for m in inflates]
        big = occ.radius_m + grow
        if big <= 0:
            continue
        if length is None:
            length = np.sqrt(np.einsum("ij,ij->i", flat, flat))
        if isinstance(occ, Disc):
            c = np.asarray(occ.centre_m, float)
            near = _ball_candidates(o, flat, length, c, big)
            idx = np.arange(n) if near is None else np.flatnonzero(near)
        else:
            a = np.asarray(occ.start_m, float)
            b = np.asarray(occ.end_m, float)
            u = b - a
            rod_len = float(np.linalg.norm(u))
            near = _ball_candidates(o, flat, length, 0.5 * (a + b), 0.5 * rod_len + big)
            idx = np.arange(n) if near is None else np.flatnonzero(near)
            pieces = min(_ROD_PIECES_MAX, max(1, math.ceil(rod_len / (_ROD_PIECE_RADII * big))))
            if pieces > 1 and idx.size:
                sub, sub_len = flat[idx], length[idx]
                keep = np.zeros(idx.size, bool)
                for j in range(pieces):
                    mid = a + u * ((j + 0.5) / pieces)
                    piece = _ball_candidates(o, sub, sub_len, mid, 0.5 * rod_len / pieces + big)
                    if piece is None:
                        keep[:] = True
                        break
                    keep |= piece
                idx = idx[keep]
        if idx.size == 0:
            continue
        sub = flat[idx]
        if isinstance(occ, Disc):
            nrm = np.asarray(occ.normal, float)
            nrm = nrm / np.linalg.norm(nrm)
            denom = sub @ nrm
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((c - o) @ nrm) / denom
                p = o + t[:, None] * sub
            r2 = np.sum((p - c) ** 2, axis=-1)
            meets = (np.abs(denom) > 1e-15) & (t > eps) & (t < 1 - eps)
            for out, radius in zip(outs, radii, strict=True):
                if radius > 0:
                    out[idx[meets & (r2 <= radius**2)]] = True
        else:
            dist2, t = _segment_distance2(o, sub, a, b)
            meets = (t > eps) & (t < 1 - eps)
            for out, radius in zip(outs, radii, strict=True):
                if radius > 0:
                    out[idx[meets & (dist2 <= radius**2)]] = True
    return outs


def _segment_distance2(o: FloatArray, d: FloatArray, a: FloatArray,
                       b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Closest approach between the segments o + t·d (t∈(0,1)) and a + s·(b−a) (s∈[0,1]):
    the squared distance and the t where it is reached."""
    u = b - a
    w0 = o - a
    aa: FloatArray = np.sum(d * d, axis=-1)
    bb = d @ u
    cc = float(u @ u)
    dd = d @ w0
    ee = float(u @ w0)
    den = aa * cc - bb**2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(den > 1e-18, (bb * ee - cc * dd) / den, 0.0)
    t = np.clip(t, 0.0, 1.0)
    s = np.clip((bb * t + ee) / cc, 0.0, 1.0)
    # re-project t for the clipped s so the distance is the true minimum
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip((s * bb - dd) / aa, 0.0, 1.0)
    p = o + t[..., None] * d
    q = a + s[..., None] * u
    dist2: FloatArray = np.sum((p - q) ** 2, axis=-1)
    return dist2, t


# ---------------------------------------------------------------------------------------------
# calibration records


_RECORD_KEYS = ("mapping", "focal_x_px", "focal_y_px", "cx_px", "cy_px", "sphere_radius_m")


def camera_to_record(camera: FisheyeCamera) -> dict[str, Any]:
    """A plain dict (JSON/TOML-ready) that :func:`camera_from_record` turns back into ``camera``."""
    k = camera.intrinsic
    return {
        "mapping": camera.mapping,
        "focal_x_px": float(k[0, 0]),
        "focal_y_px": float(-k[1, 1]),
        "cx_px": float(k[0, 2]),
        "cy_px": float(k[1, 2]),
        "skew_px": float(k[0, 1]),
        "kb": list(camera.kb),
        "pitch_deg": camera.pitch_deg,
        "roll_deg": camera.roll_deg,
        "sphere_radius_m": camera.sphere_radius_m,
        "max_theta_oa_deg": camera.max_theta_oa_deg,
    }


def camera_from_record(record: dict[str, Any], *, source: str = "record") -> FisheyeCamera:
    """Build the camera from a calibration record (keys of :func:`camera_to_record`)."""
    if not isinstance(record, dict):
        raise CalibrationFileError(f"{source}: the calibration must be a table of keys, got "
                                   f"{type(record).__name__}")
    missing = [k for k in _RECORD_KEYS if k not in record]
    if missing:
        raise CalibrationFileError(
            f"{source}: missing key(s) {', '.join(missing)}; a camera calibration needs "
            f"{', '.join(_RECORD_KEYS)} (optional: skew_px, kb, pitch_deg, roll_deg, "
            "max_theta_oa_deg)")
    if record["mapping"] not in MAPPINGS:
        raise CalibrationFileError(
            f"{source}: mapping {record['mapping']!r} is not a lens mapping; use one of "
            f"{', '.join(MAPPINGS)}")
    try:
        return FisheyeCamera.from_focal_length_px(
            record["mapping"], record["focal_x_px"], record["focal_y_px"], record["cx_px"],
            record["cy_px"], record["sphere_radius_m"],
            skew=record.get("skew_px", 0.0), kb=tuple(record.get("kb", (0.0,) * 4)),
            pitch_deg=record.get("pitch_deg", 0.0), roll_deg=record.get("roll_deg", 0.0),
            max_theta_oa_deg=record.get("max_theta_oa_deg", 90.0))
    except PhotometryError as exc:
        raise CalibrationFileError(f"{source}: {exc}") from exc


def camera_from_file(path: str | Path) -> FisheyeCamera:
    """Read a camera calibration from a ``.json`` or ``.toml`` file (keys of
    :func:`camera_to_record`, at the top level or under a ``[camera]`` table)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationFileError(f"{p}: cannot read the camera calibration ({exc.strerror}); "
                                   "check the path in the station file") from None
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise CalibrationFileError(f"{p}: unknown calibration file type {p.suffix!r}; use "
                                       ".json or .toml")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationFileError(f"{p}: not valid {p.suffix[1:].upper()}: {exc}") from None
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    return camera_from_record(data, source=str(p))


@dataclass(frozen=True)
class CheckerboardCalibration:
    camera: FisheyeCamera
    rms_px: float
    images_used: int
    camera_matrix: FloatArray = field(repr=False, compare=False)
    distortion: FloatArray = field(repr=False, compare=False)
    #: standard uncertainties of fx, fy, cx, cy (px) and k1…k4, from the Jacobian at the
    #: solution and the residuals (see :func:`intrinsics_uncertainty`)
    std: dict[str, float] = field(default_factory=dict, compare=False)


def calibrate_checkerboard(images: Sequence[ArrayLike], pattern_size: tuple[int, int],
                           square_size_m: float, sphere_radius_m: float, *,
                           pitch_deg: float = 0.0, roll_deg: float = 0.0,
                           max_theta_oa_deg: float = 90.0) -> CheckerboardCalibration:
    """Intrinsics and Kannala–Brandt distortion (4.17) from checkerboard images.

    ``pattern_size`` (columns, rows) of inner corners; images 8- or 16-bit mono. The pose in the
    port (pitch, roll (4.4)) is not in a checkerboard calibration; pass it. The OpenCV result
    maps onto the model as photometry/camera.py documents (skew = −alpha·fx).
    """
    cols, rows = pattern_size
    if cols < 2 or rows < 2:
        raise ShapeMismatchError(f"pattern_size {pattern_size} must count ≥ 2 inner corners "
                                 "each way, e.g. (9, 6)")
    if not square_size_m > 0:
        raise NegativeValueError(f"square_size_m is {square_size_m}; pass the square's edge in "
                                 "metres (> 0)")
    objp = np.zeros((1, cols * rows, 3), np.float64)
    objp[0, :, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_size_m
    obj_points, img_points = [], []
    size = (0, 0)  # (width, height), set by every image; used only once ≥ 3 boards were found
    for img in images:
        a = np.asarray(img)
        if a.ndim != 2:
            raise ShapeMismatchError(f"checkerboard image has shape {a.shape}; pass mono frames")
        if a.dtype != np.uint8:
            a = cv2.normalize(a.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(
                np.uint8)
        size = (a.shape[1], a.shape[0])
        ok, corners = cv2.findChessboardCorners(
            a, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            continue
        corners = cv2.cornerSubPix(a, corners, (5, 5), (-1, -1), (
            cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
        obj_points.append(objp)
        img_points.append(corners.reshape(1, -1, 2).astype(np.float64))
    if len(obj_points) < 3:
        raise GridCoverageError(
            f"the checkerboard was found in {len(obj_points)} of {len(images)} images; "
            "cv2.fisheye.calibrate needs ≥ 3 — show the whole board, closer to the image centre")
    k = np.zeros((3, 3))
    d = np.zeros((4, 1))
    flags = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW)
    rms, k_out, d_out, rvecs, tvecs = cv2.fisheye.calibrate(
        obj_points, img_points, size, k, d, flags=flags,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-10))
    # float64 in, float64 out (asarray copies nothing); cv2's stubs only promise a MatLike
    k = np.asarray(k_out, dtype=np.float64)
    d = np.asarray(d_out, dtype=np.float64)
    std = intrinsics_uncertainty(obj_points, img_points, rvecs, tvecs, k, d)
    camera = FisheyeCamera.from_focal_length_px(
        "kannala_brandt", k[0, 0], k[1, 1], k[0, 2], k[1, 2], sphere_radius_m,
        kb=tuple(float(x) for x in d.ravel()), skew=-k[0, 1],
        pitch_deg=pitch_deg, roll_deg=roll_deg, max_theta_oa_deg=max_theta_oa_deg)
    return CheckerboardCalibration(camera, float(rms), len(obj_points), k, d, std)


INTRINSIC_NAMES = ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3", "k4")


def intrinsics_uncertainty(obj_points: Sequence[Any], img_points: Sequence[Any],
                           rvecs: Sequence[Any], tvecs: Sequence[Any], k: FloatArray,
                           d: FloatArray) -> dict[str, float]:
    """Standard uncertainties of the fisheye intrinsics at a ``cv2.fisheye.calibrate``
    solution (which reports none): the Gauss–Newton covariance s²·(JᵀJ)⁻¹ of the whole
    problem — the 8 intrinsics (skew fixed) and 6 pose parameters per view — with J from
    ``cv2.fisheye.projectPoints``' analytic Jacobian (columns f, c, k, rvec, tvec, skew) and
    s² the residual sum of squares over the degrees of freedom (2·corners − parameters).  The
    intrinsic block's diagonal, square-rooted; the poses' uncertainty enters through the
    correlations."""
    n_views = len(obj_points)
    n_par = 8 + 6 * n_views
    rows: list[FloatArray] = []
    residuals: list[FloatArray] = []
    for v, (obj, img, rv, tv) in enumerate(zip(obj_points, img_points, rvecs, tvecs,
                                               strict=True)):
        proj, jac = cv2.fisheye.projectPoints(np.asarray(obj, np.float64), np.asarray(rv),
                                              np.asarray(tv), k, d)
        jac = np.asarray(jac, np.float64)
        block = np.zeros((jac.shape[0], n_par))
        block[:, :8] = jac[:, :8]
        block[:, 8 + 6 * v:14 + 6 * v] = jac[:, 8:14]
        rows.append(block)
        residuals.append((np.asarray(proj, np.float64).reshape(-1, 2)
                          - np.asarray(img, np.float64).reshape(-1, 2)).ravel())
    j = np.vstack(rows)
    r = np.concatenate(residuals)
    dof = r.size - n_par
    if dof <= 0:
        return {}
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        return {}
    diag = np.sqrt(np.clip(np.diag(cov)[:8], 0.0, None))
    return {name: float(v) for name, v in zip(INTRINSIC_NAMES, diag, strict=True)}


# ---------------------------------------------------------------------------------------------
# flat field (Publication IV) and HDR


def synthesise_flat_field(frames: Sequence[ArrayLike], dark: ArrayLike, *, threshold: float = 0.5,
                          erode_px: int = 3) -> FloatArray:
    """The flat-field matrix F of (4.29) from a scan of a uniform opening (Publication IV).

    Each frame shows the opening (uniform radiance) somewhere in the field of view. A pixel
    counts as inside it when its dark-corrected value exceeds ``threshold`` × the frame's 99.9th
    percentile, eroded by ``erode_px`` so the opening's blurred rim is left out. F is the mean
    response over the frames a pixel was inside, normalised to a mean of 1 over covered pixels;
    pixels never inside are 0 (apply (4.29) with ``nonpositive_flat="nan"``).
    """
    if len(frames) == 0:
        raise GridCoverageError("no flat-field scan frames; scan the opening across the field")
    d = as_float_array("dark", dark)
    total = np.zeros(d.shape)
    count = np.zeros(d.shape)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8) if erode_px > 0 else None
    for n, frame in enumerate(frames):
        g = np.asarray(frame, float)
        if g.shape != d.shape:
            raise ShapeMismatchError(f"scan frame {n} has shape {g.shape}, dark {d.shape}; take "
                                     "them with one region of interest")
        s = g - d
        level = np.percentile(s, 99.9)
        if level <= 0:
            continue  # the opening was outside the field of view
        inside: cv2.typing.MatLike = (s > threshold * level).astype(np.uint8)
        if kernel is not None:
            inside = cv2.erode(inside, kernel)
        m = inside.astype(bool)
        total[m] += s[m]
        count[m] += 1
    covered = count > 0
    if not covered.any():
        raise GridCoverageError("the opening was found in no scan frame; check the exposure")
    flat = np.zeros(d.shape)
    flat[covered] = total[covered] / count[covered]
    return flat / float(flat[covered].mean())


def hdr_merge(frames: Sequence[ArrayLike], exposure_s: Sequence[float],
              dark_frames: ArrayLike | list[ArrayLike] | tuple[ArrayLike, ...],
              saturation_adu: float) -> FloatArray:
    """Radiance-proportional image (ADU/s) from an exposure bracket.

    Per pixel the mean of (G − D)/t over the frames below 95 % of ``saturation_adu``, weighted
    by t (longer exposures carry less relative noise); a pixel saturated in every frame takes
    its shortest exposure's value. ``dark_frames`` one dark per exposure (or one for all).
    """
    if len(frames) != len(exposure_s) or not frames:
        raise ShapeMismatchError(f"{len(frames)} frames but {len(exposure_s)} exposures; pass "
                                 "one exposure time per frame")
    darks = dark_frames if isinstance(dark_frames, (list, tuple)) else [dark_frames] * len(frames)
    num = np.zeros(np.shape(frames[0]))
    den = np.zeros_like(num)
    shortest = int(np.argmin(exposure_s))
    fallback = None
    for g, t, d in zip(frames, exposure_s, darks, strict=True):
        if not t > 0:
            raise NegativeValueError(f"exposure {t} s; exposures must be > 0")
        g = np.asarray(g, float)
        ok = g < 0.95 * saturation_adu
        num += np.where(ok, (g - d), 0.0)
        den += np.where(ok, t, 0.0)
    g0 = np.asarray(frames[shortest], float)
    fallback = (g0 - np.asarray(darks[shortest], float)) / exposure_s[shortest]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), fallback)


# ---------------------------------------------------------------------------------------------
# harmonic fill on the (θ, φ) grid


def _neighbours(n_theta: int, n_phi: int) -> list[tuple[NDArray[np.int_], NDArray[np.int_]]]:
    """Four neighbours of every cell of a periodic-φ grid; across a pole, the row on the far side
    (φ + 180°)."""
    i, j = np.mgrid[0:n_theta, 0:n_phi]
    half = n_phi // 2
    left = (i, (j - 1) % n_phi)
    right = (i, (j + 1) % n_phi)
    up_i = np.where(i > 0, i - 1, 1)
    up_j = np.where(i > 0, j, (j + half) % n_phi)
    down_i = np.where(i < n_theta - 1, i + 1, n_theta - 2)
    down_j = np.where(i < n_theta - 1, j, (j + half) % n_phi)
    return [left, right, (up_i, up_j), (down_i, down_j)]


@dataclass(frozen=True)
class _HarmonicSolver:
    hidden: NDArray[np.intp]  # flat indices of hidden cells
    seen_cols: sp.csr_matrix  # B: hidden × all cells (only seen columns non-zero)
    lu: spla.SuperLU


def _harmonic_solver(seen: BoolArray) -> _HarmonicSolver | None:
    n_theta, n_phi = seen.shape
    hidden = np.flatnonzero(~seen.ravel())
    if hidden.size == 0:
        return None
    if hidden.size == seen.size:
        raise GridCoverageError("no grid cell is seen by the camera; check the geometry")
    index = -np.ones(seen.size, np.int64)
    index[hidden] = np.arange(hidden.size)
    rows_a, cols_a, vals_a = [np.arange(hidden.size)], [np.arange(hidden.size)], [
        np.full(hidden.size, 4.0)]
    rows_b, cols_b = [], []
    for ni, nj in _neighbours(n_theta, n_phi):
        nb = (ni * n_phi + nj).ravel()[hidden]
        inner = index[nb] >= 0
        rows_a.append(np.flatnonzero(inner))
        cols_a.append(index[nb[inner]])
        vals_a.append(np.full(int(inner.sum()), -1.0))
        rows_b.append(np.flatnonzero(~inner))
        cols_b.append(nb[~inner])
    a = sp.csc_matrix((np.concatenate(vals_a), (np.concatenate(rows_a), np.concatenate(cols_a))),
                      shape=(hidden.size, hidden.size))
    rb = np.concatenate(rows_b)
    b = sp.csr_matrix((np.ones(rb.size), (rb, np.concatenate(cols_b))),
                      shape=(hidden.size, seen.size))
    return _HarmonicSolver(hidden, b, spla.splu(a))


def harmonic_fill(values: ArrayLike, seen: ArrayLike) -> FloatArray:
    """Fill the cells where ``seen`` is False with the discrete harmonic interpolation of the
    seen ones: each hidden cell is the mean of its four neighbours (periodic in φ, across the
    poles to φ + 180°). ``values`` (n_theta, n_phi) on a periodic φ grid (no 360° column)."""
    solver = _harmonic_solver(np.asarray(seen, bool))
    return _apply_fill(np.asarray(values, float), solver)


def _apply_fill(values: FloatArray, solver: _HarmonicSolver | None) -> FloatArray:
    out = values.copy()
    if solver is None:
        return out
    flat = out.ravel()
    flat[solver.hidden] = 0.0
    rhs = solver.seen_cols @ flat
    flat[solver.hidden] = solver.lu.solve(rhs)
    return flat.reshape(values.shape)


# ---------------------------------------------------------------------------------------------
# the look-up table


@dataclass(frozen=True, eq=False)
class FisheyeLut:
    """Grid sub-directions → pixels, and what each sub-direction is good for. Built once per
    (camera, geometry, image size, grid) by :func:`build_lut`."""

    camera: FisheyeCamera
    geometry: SphereGeometry
    shape: tuple[int, int]  # image (height, width)
    theta_deg: FloatArray  # analysis grid (n_theta,), 0…180
    phi_deg: FloatArray  # analysis grid (n_phi + 1,), closed 0…360
    supersample: int
    map_x: NDArray[np.float32]  # (n_theta·S, n_phi·S) pixel x of each sub-direction (−1: none)
    map_y: NDArray[np.float32]
    usable: BoolArray  # sub-direction seen by the camera and lit directly by the DUT
    indirect: BoolArray  # sub-direction seen, and certainly in an occluder's shadow
    cell_weight: FloatArray  # (n_theta, n_phi) usable share of each cell's sub-directions
    seen: BoolArray  # (n_theta, n_phi) cells that carry data (weight ≥ 0.5)
    solver: _HarmonicSolver | None = field(repr=False)

    def remap(self, image: ArrayLike) -> NDArray[np.float32]:
        """The image at every sub-direction (bilinear), float32; 0 where there is no pixel."""
        img = np.asarray(image)
        if img.shape != self.shape:
            raise ShapeMismatchError(f"image has shape {img.shape}, the look-up table was built "
                                     f"for {self.shape}; rebuild it for this region of interest")
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        out = cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.astype(np.float32, copy=False)


def _grid_check(
    theta_deg: ArrayLike, phi_deg: ArrayLike
) -> tuple[FloatArray, FloatArray, float]:
    th = as_float_array("theta_deg", theta_deg, ndim=1)
    ph = as_float_array("phi_deg", phi_deg, ndim=1)
    if th.size < 3 or ph.size < 5:
        raise GridCoverageError("the analysis grid is too small; use e.g. 1° steps")
    step = th[1] - th[0]
    if not (np.allclose(np.diff(th), step) and np.allclose(np.diff(ph), step)
            and th[0] == 0 and abs(th[-1] - 180) < 1e-9 and ph[0] == 0
            and abs(ph[-1] - 360) < 1e-9 and round(360 / step) % 2 == 0):
        raise GridCoverageError(
            "the analysis grid must be uniform with one step in θ and φ, θ = 0…180°, φ = 0…360° "
            "closed (as the SRDF record's grid), and 360°/step even")
    return th, ph, float(step)


# build_lut's default edge margin over the sphere's radius: 1 cm on a 0.825 m sphere
MARGIN_PER_RADIUS = 0.0121


def build_lut(camera: FisheyeCamera, geometry: SphereGeometry, shape: tuple[int, int],
              theta_deg: ArrayLike, phi_deg: ArrayLike, *, supersample: int = 4,
              margin_m: float | None = None, edge_px: int = 2,
              max_theta_oa_deg: float = 86.0) -> FisheyeLut:
    """Precompute the pixel of every grid sub-direction and its role (see the module docstring).

    ``shape`` (height, width) of the frames; ``theta_deg``/``phi_deg`` the analysis grid (the
    SRDF's, closed in φ); ``margin_m`` grows the occluders for visibility and shrinks them for
    the shadow core, and grows the ports, so no sub-direction near an edge is used (default
    :data:`MARGIN_PER_RADIUS` of the sphere's radius: the occluders and ports of a drawing scale
    with its sphere, and a fixed 1 cm would take half of a 0.5 m sphere's 2 cm baffle from its
    shadow core and swallow the shadow beside a port); ``edge_px`` does the same in the
    image — a sub-direction within that many pixels of an occluder, the image-circle rim or a
    shadow edge is not used, because bilinear resampling there mixes both sides (a metric
    margin alone is too thin at low resolution); ``max_theta_oa_deg`` drops the image rim, where
    the wall is seen at grazing angles next to the camera's own port.
    """
    if abs(camera.sphere_radius_m - geometry.radius_m) > 1e-9 * geometry.radius_m:
        raise ShapeMismatchError(
            f"camera sphere_radius_m {camera.sphere_radius_m} differs from the geometry's "
            f"radius_m {geometry.radius_m}; calibrate the camera for this sphere")
    if not (isinstance(supersample, int) and supersample >= 1):
        raise ShapeMismatchError(f"supersample is {supersample!r}; pass an integer ≥ 1")
    h, w = (int(shape[0]), int(shape[1]))
    th, ph, step = _grid_check(theta_deg, phi_deg)
    if margin_m is None:
        margin_m = MARGIN_PER_RADIUS * geometry.radius_m
    n_t, n_p = th.size, ph.size - 1
    s = supersample
    offsets = ((np.arange(s) + 0.5) / s - 0.5) * step
    th_sub = np.clip((th[:, None] + offsets[None, :]).ravel(), 0.0, 180.0)
    ph_sub = ((ph[:-1, None] + offsets[None, :]).ravel()) % 360.0
    rs = geometry.radius_m
    wall = _grid_walls(th_sub, ph_sub, rs)  # (n_t·S, n_p·S, 3)
    pix = camera.project(wall)
    x, y = pix[..., 0], pix[..., 1]
    los = wall - camera.position_m
    flat_los = los.reshape(-1, 3)
    # θoa of each wall point ≤ the limit, to drop the rim of the image circle: cos θoa is the
    # optical-axis component of the line of sight over its length; the few points within
    # rounding of the limit are decided by the angle itself, as a single point would be
    los_len = np.sqrt(np.einsum("ij,ij->i", flat_los, flat_los))
    with np.errstate(divide="ignore", invalid="ignore"):  # the camera's own point: not seen
        cos_oa = (flat_los @ camera.rotation[2]) / los_len
    cos_lim = math.cos(math.radians(max_theta_oa_deg))
    in_cone = cos_oa >= cos_lim
    close = np.flatnonzero(np.abs(cos_oa - cos_lim) <= 1e-9)
    if close.size:
        cp = flat_los[close] @ camera.rotation.T
        in_cone[close] = np.degrees(np.arctan2(np.hypot(cp[:, 0], cp[:, 1]),
                                               cp[:, 2])) <= max_theta_oa_deg
    inside = (np.isfinite(x) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
              & in_cone.reshape(x.shape))
    occ = geometry.occluders
    (hidden_by,) = _blocked_by(camera.position_m, flat_los, occ, (margin_m,), los_len)
    hidden_by = hidden_by.reshape(x.shape)
    visible = inside & ~hidden_by
    margin_deg = math.degrees(margin_m / rs)
    wide, core = _blocked_by(np.zeros(3), wall.reshape(-1, 3), occ, (margin_m, -margin_m))
    shadow_wide = wide.reshape(x.shape) | _cone_shadow(wall, geometry.shadows, margin_deg)
    shadow_core = core.reshape(x.shape) | _cone_shadow(wall, geometry.shadows, -margin_deg)
    # a port is no wall: its sub-directions (the opening grown by the margin) serve neither the
    # DUT's light nor the indirect level
    port = _cone_shadow(wall, geometry.ports, margin_deg)
    usable = visible & ~shadow_wide & ~port
    indirect = visible & shadow_core & ~port
    if edge_px > 0:
        # the same roles per pixel, from the pixels' own rays (4.26)–(4.28), then grown/shrunk
        xi = np.clip(np.rint(np.nan_to_num(x, nan=0.0)), 0, w - 1).astype(np.intp)
        yi = np.clip(np.rint(np.nan_to_num(y, nan=0.0)), 0, h - 1).astype(np.intp)
        kernel = np.ones((2 * edge_px + 1, 2 * edge_px + 1), np.uint8)
        # a pixel's roles count only within edge_px of a sub-direction the edge test can
        # still change (usable or indirect so far): the others need no ray
        marks = np.zeros((h, w), np.uint8)
        open_ = usable | indirect
        marks[yi[open_], xi[open_]] = 1
        wanted: NDArray[np.bool_] = cv2.dilate(marks, kernel).astype(bool)
        blocked, shaded = _pixel_roles(camera, geometry, (h, w), x, y, inside,
                                       hidden_by | shadow_wide | port, edge_px, wanted)
        near_blocked = cv2.dilate(blocked.astype(np.uint8), kernel).astype(bool)
        near_shaded = cv2.dilate(shaded.astype(np.uint8), kernel).astype(bool)
        deep_shaded = cv2.erode(shaded.astype(np.uint8), kernel).astype(bool)
        clear = ~near_blocked[yi, xi]
        usable &= clear & ~near_shaded[yi, xi]
        indirect &= clear & deep_shaded[yi, xi]
    map_x = np.where(inside, x, -1.0).astype(np.float32)
    map_y = np.where(inside, y, -1.0).astype(np.float32)
    cell_weight = usable.reshape(n_t, s, n_p, s).mean(axis=(1, 3))
    seen = cell_weight >= 0.5
    return FisheyeLut(camera, geometry, (h, w), th, ph, s, map_x, map_y, usable, indirect,
                      cell_weight, seen, _harmonic_solver(seen))


def _grid_walls(theta_deg: FloatArray, phi_deg: FloatArray, radius_m: float) -> FloatArray:
    """``direction_to_world(theta_deg[:, None], phi_deg[None, :], radius_m)`` from one sine and
    cosine per row and per column (the same numbers, without a trigonometric call per point)."""
    t = np.deg2rad(theta_deg)
    p = np.deg2rad(phi_deg)
    st, ct = np.sin(t)[:, None], np.cos(t)[:, None]
    sp, cp = np.sin(p)[None, :], np.cos(p)[None, :]
    out = np.empty((t.size, p.size, 3))
    np.multiply(-st, sp, out=out[..., 0])
    np.multiply(st, cp, out=out[..., 1])
    out[..., 2] = ct
    out *= radius_m
    return out


_TILE_PX = 16


def _pixel_roles(camera: FisheyeCamera, geometry: SphereGeometry, shape: tuple[int, int],
                 x: FloatArray, y: FloatArray, inside: BoolArray, near_occluder: BoolArray,
                 edge_px: int, wanted: BoolArray | None = None) -> tuple[BoolArray, BoolArray]:
    """Per pixel: ``blocked`` (outside the image circle, its ray from the camera hits an
    occluder, or its wall point lies in a port) and ``shaded`` (its wall point in an
    occluder's shadow from the centre, or a shadow cone), as the edge test of
    :func:`build_lut` needs them.

    Only the image tiles where they can be true near a used sub-direction are computed: those
    holding a sub-direction flagged with the grown occluders (``near_occluder``) or on the rim
    of the usable image, and the tiles around them (a halo wider than ``edge_px`` plus the
    sub-directions' spacing) — everywhere else no ray meets an
    occluder, a shadow or the rim, so both roles are false there.  Same result as computing
    every pixel, at a fraction of the rays.  ``wanted`` (if given) narrows that further to the
    pixels whose roles the caller reads; the others are returned False."""
    h, w = shape
    rs = geometry.radius_m
    occ = geometry.occluders
    n_ty, n_tx = -(-h // _TILE_PX), -(-w // _TILE_PX)
    # the rim of the usable region in the sub-direction grid (φ periodic, θ not)
    edge = np.zeros_like(inside)
    edge[:, :] |= inside != np.roll(inside, 1, axis=1)
    edge[:, :] |= inside != np.roll(inside, -1, axis=1)
    edge[1:] |= inside[1:] != inside[:-1]
    edge[:-1] |= inside[:-1] != inside[1:]
    cand = (near_occluder | edge) & np.isfinite(x) & np.isfinite(y)
    tx = np.clip((x[cand] // _TILE_PX).astype(np.intp), 0, n_tx - 1)
    ty = np.clip((y[cand] // _TILE_PX).astype(np.intp), 0, n_ty - 1)
    mark = np.zeros((n_ty, n_tx), np.uint8)
    mark[ty, tx] = 1
    halo = 2 * (-(-(int(edge_px) + 8) // _TILE_PX)) + 1
    mark = cv2.dilate(mark, np.ones((halo, halo), np.uint8)).astype(bool)
    px_mark = np.repeat(np.repeat(mark, _TILE_PX, axis=0), _TILE_PX, axis=1)[:h, :w]
    if wanted is not None:
        px_mark &= wanted
    yi, xi = np.nonzero(px_mark)
    blocked = np.zeros((h, w), bool)
    shaded = np.zeros((h, w), bool)
    if yi.size == 0:
        return blocked, shaded
    pix = np.stack((xi.astype(np.float64), yi.astype(np.float64)), axis=-1)
    wall_px = camera.back_project(pix)
    circle = np.isfinite(wall_px[:, 0])
    wall_px = np.where(circle[:, None], wall_px, direction_to_world(90.0, 0.0, rs))
    (b,) = _blocked_by(camera.position_m, wall_px - camera.position_m, occ, (0.0,))
    b |= ~circle | _cone_shadow(wall_px, geometry.ports, 0.0)  # a port: no wall to see
    (sh,) = _blocked_by(np.zeros(3), wall_px, occ, (0.0,))
    sh = (sh | _cone_shadow(wall_px, geometry.shadows, 0.0)) & ~b
    blocked[yi, xi] = b
    shaded[yi, xi] = sh
    # outside the computed tiles: no used sub-direction lies within a tile of a pixel beyond
    # the image circle (the rim's sub-directions mark theirs), so their roles never matter
    return blocked, shaded


_LUT_CACHE: dict[tuple[object, ...], FisheyeLut] = {}
_LUT_CACHE_SIZE = 4


def cached_lut(camera: FisheyeCamera, geometry: SphereGeometry, shape: tuple[int, int],
               theta_deg: ArrayLike, phi_deg: ArrayLike, **options: Any) -> FisheyeLut:
    """:func:`build_lut`, built once per (camera, geometry, image shape, grid, options) and
    reused: the camera and geometry are frozen dataclasses that hash by value, so an equal
    calibration read again from its file finds the same table. Keeps the last few tables."""
    th = np.asarray(theta_deg, float)
    ph = np.asarray(phi_deg, float)
    key = (camera, geometry, tuple(int(v) for v in shape), th.tobytes(), ph.tobytes(),
           tuple(sorted(options.items())))
    lut = _LUT_CACHE.get(key)
    if lut is None:
        lut = build_lut(camera, geometry, shape, th, ph, **options)
        if len(_LUT_CACHE) >= _LUT_CACHE_SIZE:
            _LUT_CACHE.pop(next(iter(_LUT_CACHE)))
        _LUT_CACHE[key] = lut
    return lut


# ---------------------------------------------------------------------------------------------
# the pipeline


@dataclass(frozen=True)
class FisheyeDistribution:
    """The DUT's relative intensity distribution recovered by the fisheye method."""

    theta_deg: FloatArray
    phi_deg: FloatArray  # closed 0…360
    intensity_per_lm: FloatArray  # (n_theta, n_phi + 1), normalised to 1 lm by (2.3)
    seen: BoolArray  # (n_theta, n_phi + 1): False where filled by the harmonic rule
    indirect_ratio: float  # c: the indirect level in units of the reference image
    direct_share: float  # mean direct / mean total over the usable wall
    # β: the auxiliary lamp's mean direct light over its inter-reflected light in the reference
    # (0 when the geometry declares no auxiliary lamp); how it was found: "fit" or "reflectance"
    aux_direct_ratio: float = 0.0
    aux_direct_source: str = "none"


class AuxiliaryDirectError(PhotometryError):
    """The auxiliary lamp's direct light in the reference image can be neither fitted from the
    shadows in view nor estimated from a declared wall reflectance."""


# the shadows in view must differ this much in h (the auxiliary lamp's direct-light shape, mean
# 1 over the wall) for β to be fitted from them; below it β comes from the wall reflectance
_MIN_H_SPREAD = 0.2


def _subdirection_walls(lut: FisheyeLut) -> FloatArray:
    """The wall point of every sub-direction of the LUT (n_theta·S, n_phi·S, 3), as build_lut
    places them."""
    s = lut.supersample
    step = float(lut.theta_deg[1] - lut.theta_deg[0])
    offsets = ((np.arange(s) + 0.5) / s - 0.5) * step
    th_sub = np.clip((lut.theta_deg[:, None] + offsets[None, :]).ravel(), 0.0, 180.0)
    ph_sub = ((lut.phi_deg[:-1, None] + offsets[None, :]).ravel()) % 360.0
    return direction_to_world(th_sub[:, None], ph_sub[None, :], lut.geometry.radius_m)


def aux_direct_shape(lut: FisheyeLut) -> NDArray[np.float32] | None:
    """h(P) of every sub-direction: the auxiliary lamp's direct irradiance on the wall from
    its declared position, Rs²·cos ψ/d² (ψ the incidence angle, d the distance; an isotropic
    point source), 0 where an occluder (its baffle, the holder, other baffles) lies between.
    Normalised so its mean over an unobstructed wall is 1 (∮cos ψ/d² dA = 4π for any point
    inside). None when the geometry declares no auxiliary lamp."""
    aux = lut.geometry.auxiliary
    if aux is None:
        return None
    rs = lut.geometry.radius_m
    wall = _subdirection_walls(lut)
    pos = np.asarray(aux.position_m, float)
    if not np.linalg.norm(pos) < rs:
        raise CalibrationFileError(f"auxiliary lamp {aux.name!r} at {aux.position_m} lies "
                                   f"outside the {rs} m sphere; give its position inside it")
    v = wall - pos
    d2 = np.einsum("...i,...i", v, v)
    cos = np.einsum("...i,...i", wall, v) / (rs * np.sqrt(d2))
    lit = ~rays_blocked(pos, v, lut.geometry.occluders)
    return np.where(lit & (cos > 0), rs * rs * cos / d2, 0.0).astype(np.float32)


# a sub-direction whose reference (flat-corrected) is below this share of the wall's median
# is taken as no lit wall (FisheyePipeline)
_MIN_REFERENCE_LEVEL = 0.2


class FisheyePipeline:
    """Dark, flat field (4.29) and reference image prepared once; then frame → distribution.

    ``reference`` an image of the auxiliary lamp alone (same camera, any exposure): dividing by
    it cancels ρ(P) and the camera response. Its light on the wall is ρ(P)/π·E_ind·(1 + β·h(P)):
    inter-reflected, plus the lamp's own direct light of shape h (:func:`aux_direct_shape`) when
    the geometry declares the lamp. β is fitted with c from the shadows (they differ in h), or
    from the declared wall reflectance when they do not (decision 0016).
    ``dark``/``reference_dark`` the dark frames of the DUT and reference exposures, ``flat`` F
    (0 outside the image circle). Images may be raw frames or N-frame float averages.
    """

    def __init__(self, lut: FisheyeLut, *, dark: ArrayLike, flat: ArrayLike, reference: ArrayLike,
                 reference_dark: ArrayLike) -> None:
        self.lut = lut
        f_s = lut.remap(np.asarray(flat, np.float32))
        d_s = lut.remap(np.asarray(dark, np.float32))
        r_s = lut.remap(np.asarray(reference, np.float32)) - lut.remap(
            np.asarray(reference_dark, np.float32))
        good = (f_s > 0.05) & (r_s > 0)
        # the auxiliary lamp lights every wall point at least by inter-reflection: a
        # sub-direction the reference shows far below the wall's median (flat-corrected) is no
        # lit wall — a hole the geometry does not list — and its ratio would be noise over noise
        with np.errstate(divide="ignore", invalid="ignore"):
            level = np.where(good, r_s / np.where(good, f_s, 1.0), 0.0)
        seen_level = level[lut.usable & good]
        if seen_level.size:
            good &= level > _MIN_REFERENCE_LEVEL * float(np.median(seen_level))
        self._valid = good
        usable = lut.usable & good
        indirect = lut.indirect & good
        if not indirect.any():
            raise NoIndirectRegionError(
                "no visible wall lies in an occluder's shadow, so the indirect level cannot be "
                "measured; add the lamp holder/baffles to the geometry or widen the field of view")
        with np.errstate(divide="ignore", invalid="ignore"):
            # remap is linear, so (G − D)/F / ((R − D_R)/F) per sub-direction is one multiply
            self._w = np.where(good, 1.0 / np.where(good, r_s, 1.0), 0.0).astype(np.float32)
        self._dark_s = d_s
        self._usable = usable
        self._indirect = indirect
        n_t = lut.theta_deg.size
        n_p = lut.phi_deg.size - 1
        s = lut.supersample
        self._blocks = (n_t, s, n_p, s)
        self._count = usable.reshape(self._blocks).sum(axis=(1, 3))
        self._usable_f = usable.astype(np.float32)
        self._indirect_idx = np.flatnonzero(indirect)
        self._n_usable = int(usable.sum())
        self._cells_wh = (n_p, n_t)
        seen: BoolArray = lut.seen & (self._count > 0)
        self._seen = seen
        self._solver = lut.solver if np.array_equal(seen, lut.seen) else _harmonic_solver(seen)
        # the flat field cancels in the ratio; it is kept as the check that F covers the data
        self._flat_s = f_s
        self._h = aux_direct_shape(lut)
        self._h_ind = None if self._h is None else self._h.ravel()[self._indirect_idx]

    def _indirect_level(self, q_ind: NDArray[np.float32]) -> tuple[float, float, str]:
        """(c, β, how β was found) from the ratio in the shadows: q·(1 + β·h) = c there."""
        mean = float(q_ind.mean())
        if self._h_ind is None or mean <= 0:
            return mean, 0.0, "none"
        h = self._h_ind.astype(np.float64)
        if float(h.max() - h.min()) >= _MIN_H_SPREAD:
            # 1/q = 1/c + (β/c)·h: a straight line in h through the shadows
            pos = q_ind > 0
            a = np.stack((np.ones(int(pos.sum())), h[pos]), axis=1)
            (inv_c, slope), *_ = np.linalg.lstsq(a, 1.0 / q_ind[pos].astype(np.float64),
                                                 rcond=None)
            # light adds, and a wall of reflectance ρ loses at least its own share, so the
            # mean direct light is at least (1 − ρ)/ρ of the inter-reflected (less a fifth for
            # the declared ρ's uncertainty); below that the shadows do not follow the model
            # (the camera's pose off, so their h is not where the LUT puts it)
            rho_bound = self.lut.geometry.wall_reflectance
            least = 0.0 if rho_bound is None else 0.8 * (1.0 - rho_bound) / rho_bound
            if inv_c > 0 and slope / inv_c > least:
                return 1.0 / float(inv_c), float(slope / inv_c), "fit"
        rho = self.lut.geometry.wall_reflectance
        if rho is None:
            raise AuxiliaryDirectError(
                "the auxiliary lamp's direct light cannot be fitted from the shadows in view "
                "(they hardly differ in it, or do not follow it: check the camera's pose); "
                "declare the sphere's wall_reflectance in sphere_geometry")
        beta = (1.0 - rho) / rho
        return float(np.mean(q_ind * (1.0 + beta * h))), beta, "reflectance"

    def ratio(self, image: ArrayLike) -> NDArray[np.float32]:
        """q = ((G − D)/F) / ((R − D_R)/F) at every sub-direction (0 where invalid)."""
        g_s = self.lut.remap(image)
        return (g_s - self._dark_s) * self._w

    def _cells(self, image: ArrayLike) -> tuple[FloatArray, float, float, str, float,
                                                NDArray[np.float32]]:
        """(direct light per seen cell before the fill (0 elsewhere), c, β, how, the mean
        total ratio over the usable wall, q at every sub-direction with β applied)."""
        q = self.ratio(image)
        c, beta, how = self._indirect_level(q.ravel()[self._indirect_idx])
        if beta != 0.0 and self._h is not None:
            q = q * (1.0 + np.float32(beta) * self._h)
        # block sums of the usable sub-directions: INTER_AREA averages each S×S block exactly
        s2 = self.lut.supersample ** 2
        sums = cv2.resize(q * self._usable_f, self._cells_wh, interpolation=cv2.INTER_AREA)
        sums = sums.astype(np.float64) * s2
        mean_total = float(sums.sum() / self._n_usable)
        if c <= 0:
            raise ZeroDenominatorError(
                "the indirect level in the holder's shadow is ≤ 0; the DUT image is dark — check "
                "that the DUT is lit and the exposure is long enough")
        with np.errstate(invalid="ignore", divide="ignore"):
            cells = np.where(self._seen, sums / np.maximum(self._count, 1) - c, 0.0)
        return cells, c, beta, how, mean_total, q

    @property
    def seen(self) -> BoolArray:
        """(n_theta, n_phi) the cells that carry data (the others are filled)."""
        return self._seen

    def direct_cells(self, image: ArrayLike) -> FloatArray:
        """The direct light q − c of every seen cell before the fill ((n_theta, n_phi), 0 on
        the hidden cells), in units of the reference image."""
        return self._cells(image)[0]

    def indirect_level_u(self, image: ArrayLike, *,
                         halves: Sequence[tuple[FisheyePipeline, ArrayLike]] = (),
                         region_px: int = 16) -> IndirectLevelU:
        """u of the subtracted indirect level, relative to it, from its spread between
        independent regions of the shadowed wall: ``region_px`` × ``region_px`` tiles of the
        image (disjoint pixels, so their noise is independent; halved while fewer than eight
        are in view). A tile's level scatters by its noise and by how the level truly varies
        over the wall (where the DUT's inter-reflected light is not the reference's in shape);
        ``halves`` (two (pipeline, image) pairs of independent half captures, each pipeline
        with its own half of the reference) give each tile's noise, ((a − b)/2)², and the
        variance between the tiles beyond it is that of the level, τ² (without halves all of
        the scatter is taken as τ²). The level is the count-weighted mean the pipeline takes,
        so u² = Σ n_t²·(τ² + σ_t²)/(Σ n_t)²: a few large tiles do not average τ away.

        With β fitted (the auxiliary lamp's direct light), the line 1/q = 1/c + (β/c)·h is
        taken through the tiles' means the same way (τ² from the scatter about the unweighted
        line), and u is the error it leaves in the direct light, averaged over the usable wall
        (δ(q·(1 + β·h) − c) = q·h·δβ − δc), relative to c. None when the shadows fall in too
        few tiles (one; two for a fit)."""
        q_raw = self.ratio(image)
        _, c, beta, how, _, _ = self._cells(image)
        idx = self._indirect_idx
        x = self.lut.map_x.ravel()[idx].astype(np.float64)
        y = self.lut.map_y.ravel()[idx].astype(np.float64)
        size = max(1, int(region_px))
        while True:
            tile = (y // size).astype(np.int64) * (self.lut.shape[1] // size + 1) + (
                x // size).astype(np.int64)
            labels, inverse, _ = np.unique(tile, return_inverse=True, return_counts=True)
            if labels.size >= 8 or size <= 2:
                break
            size = max(2, size // 2)
        k = labels.size
        fit = how == "fit" and self._h_ind is not None
        h_ind = (np.zeros(idx.size) if self._h_ind is None
                 else self._h_ind.astype(np.float64))

        def sub_values(q_all: NDArray[np.float32]) -> tuple[FloatArray, BoolArray]:
            q_i = q_all.ravel()[idx].astype(np.float64)
            pos = q_i > 0
            if fit:
                return np.where(pos, 1.0 / np.where(pos, q_i, 1.0), 0.0), pos
            return np.where(pos, q_i * (1.0 + beta * h_ind), 0.0), pos

        vals, pos = sub_values(q_raw)
        diff = np.zeros(idx.size)
        if len(halves) == 2:
            (pa, ia), (pb, ib) = halves
            va, ok_a = sub_values(pa.ratio(ia))
            vb, ok_b = sub_values(pb.ratio(ib))
            pos &= ok_a & ok_b
            diff = np.where(pos, (va - vb) / 2.0, 0.0)  # the full capture's noise
        px = np.rint(x).astype(np.int64) + self.lut.shape[1] * np.rint(y).astype(np.int64)

        def pixels_of(group: NDArray[np.int64], m: int) -> FloatArray:
            pairs = np.unique(np.stack((group[pos], px[pos])), axis=1)
            return np.bincount(pairs[0], minlength=m).astype(np.float64)

        # the noise of a region's mean falls as 1/(pixels it reads) (its sub-directions on
        # one pixel move together); σ² per pixel pooled over blocks of half a tile, from the
        # half captures' difference: many more blocks than tiles, so it is known well
        sigma2 = 0.0
        if len(halves) == 2 and pos.any():
            half = max(1, size // 2)
            block = (y // half).astype(np.int64) * (self.lut.shape[1] // half + 1) + (
                x // half).astype(np.int64)
            _, b_inv = np.unique(block, return_inverse=True)
            m_b = int(b_inv.max()) + 1
            n_b = np.bincount(b_inv, weights=pos.astype(np.float64), minlength=m_b)
            d_b = np.bincount(b_inv, weights=diff, minlength=m_b)
            ok = n_b > 0
            sigma2 = float(np.mean((d_b[ok] / n_b[ok]) ** 2 * pixels_of(b_inv, m_b)[ok]))
        n_all = np.bincount(inverse, weights=pos.astype(np.float64), minlength=k)
        use = n_all > 0
        level = np.bincount(inverse, weights=np.where(pos, vals, 0.0), minlength=k)[use] / (
            n_all[use])
        n = n_all[use]
        var_t = sigma2 / pixels_of(inverse, k)[use]
        k = int(level.size)
        if k < (3 if fit else 2):
            return IndirectLevelU(None, k, size, c)
        # τ²: the variance between the tiles beyond their noise (DerSimonian–Laird with
        # those weights); without halves all of the scatter is taken as τ²
        if not fit:
            if sigma2 > 0:
                wt = 1.0 / var_t
                mean_w = float(np.sum(wt * level) / wt.sum())
                q_stat = float(np.sum(wt * (level - mean_w) ** 2))
                tau2 = max((q_stat - (k - 1)) / float(wt.sum() - np.sum(wt**2) / wt.sum()),
                           0.0)
            else:
                tau2 = float(np.var(level, ddof=1))
            var = float(np.sum(n**2 * (tau2 + var_t)) / n.sum() ** 2)
            noise = float(np.sum(n**2 * var_t) / n.sum() ** 2)
            return IndirectLevelU(math.sqrt(var) / c, k, size, c, math.sqrt(noise) / c)
        h_t = np.bincount(inverse, weights=np.where(pos, h_ind, 0.0),
                          minlength=labels.size)[use] / n
        a = np.stack((np.ones(k), h_t), axis=1)
        if sigma2 > 0:
            wt = 1.0 / var_t
            bw = np.linalg.solve(a.T @ (a * wt[:, None]), (a * wt[:, None]).T)
            resid = level - a @ (bw @ level)
            q_stat = float(np.sum(wt * resid**2))
            # E[Q] = (k − 2) + τ²·tr(W − W A (AᵀWA)⁻¹ AᵀW)
            hat = a @ bw
            trace = float(wt.sum() - np.sum(wt * np.diag(hat)))
            tau2 = max((q_stat - (k - 2)) / trace, 0.0) if trace > 0 else 0.0
        else:
            (a0, s0), *_ = np.linalg.lstsq(a, level, rcond=None)
            tau2 = float(np.sum((level - a @ np.array([a0, s0])) ** 2) / (k - 2))
        # the count-weighted line and its covariance under the tiles' variances (sandwich)
        b = np.linalg.solve(a.T @ (a * n[:, None]), (a * n[:, None]).T)
        inv_c, slope = (b @ level).tolist()
        cov = (b * (tau2 + var_t)[None, :]) @ b.T
        cov_noise = (b * var_t[None, :]) @ b.T
        assert self._h is not None
        # the usable wall's mean q·h over c: how far a δβ lifts the direct light
        m = float((q_raw * self._h * self._usable_f).sum() / self._n_usable) / c
        grad = np.array([(1.0 - m * slope / inv_c) / inv_c, m / inv_c])
        return IndirectLevelU(math.sqrt(max(float(grad @ cov @ grad), 0.0)), k, size, c,
                              math.sqrt(max(float(grad @ cov_noise @ grad), 0.0)))

    def distribution(self, image: ArrayLike) -> FisheyeDistribution:
        cells, c, beta, how, mean_total, _ = self._cells(image)
        filled = _apply_fill(cells, self._solver)
        # noise can push a dim cell below 0; light cannot be negative
        filled = np.maximum(filled, 0.0)
        closed = np.concatenate([filled, filled[:, :1]], axis=1)
        flux = flux_from_intensity(self.lut.theta_deg, self.lut.phi_deg, closed)
        if not flux > 0:
            raise ZeroDenominatorError("the recovered direct light integrates to 0; the DUT image "
                                       "shows no direct light above the indirect level")
        seen_closed = np.concatenate([self._seen, self._seen[:, :1]], axis=1)
        return FisheyeDistribution(self.lut.theta_deg, self.lut.phi_deg, closed / flux,
                                   seen_closed, c, (mean_total - c) / mean_total, beta, how)


def spatial_correction_from_distribution(dist: FisheyeDistribution, srdf: ArrayLike,
                                         intensity_std: ArrayLike) -> float:
    """ks (3.5) of the recovered DUT distribution against the standard lamp's, with the SRDF
    (both maps on the distribution's grid)."""
    return spatial_correction(dist.theta_deg, dist.phi_deg, srdf, intensity_std,
                              dist.intensity_per_lm)  # (3.5)


@dataclass(frozen=True)
class IndirectLevelU:
    """u of the indirect level c from the shadowed wall (see
    :meth:`FisheyePipeline.indirect_level_u`)."""

    u_rel: float | None  # u(c)/c; None when the shadows fall in one region
    regions: int  # independent image regions the level was taken in
    region_px: int  # their size (square tiles of the image, pixels)
    level: float  # c
    noise_rel: float | None = None  # the part from the tiles' noise alone (τ² = 0)


@dataclass(frozen=True)
class CellNoise:
    """Per-cell noise of the recovered direct light from two independent half captures."""

    u_rel: float  # the relative rms (see :func:`cell_noise_from_halves`)
    cells: int  # seen cells compared


@dataclass(frozen=True)
class FillCheck:
    """The hidden-cell fill tested by leaving seen cells out (:func:`fill_leave_out`)."""

    u_rel: float  # rms relative error of the left-out cells
    flux_error_rel: float  # the signed error of their summed (solid-angle weighted) light
    cells: int  # cells left out
    ring_cells: int  # the ring's width, in grid cells from the hidden region


def _cell_weights(theta_deg: ArrayLike, shape: tuple[int, int]) -> FloatArray:
    """The solid angle of every cell of a (n_theta, n_phi) grid up to a constant (sin θ; the
    pole rows a quarter step's cap)."""
    th = np.radians(np.asarray(theta_deg, float))
    step = float(th[1] - th[0]) if th.size > 1 else 1.0
    wt = np.maximum(np.sin(th), step / 4.0)
    return np.broadcast_to(wt[:, None], shape).astype(float)


def cell_noise_from_halves(cells_a: ArrayLike, cells_b: ArrayLike, seen: ArrayLike,
                           theta_deg: ArrayLike) -> CellNoise:
    """The per-cell noise of the full capture's direct light, relative, from the direct light
    of two independent half captures a and b (each from its own half of the frames, of the
    reference's frames and of the darks): the full capture is their mean, so its noise in a
    cell is (a − b)/2 (independent halves of equal size) and its signal (a + b)/2. The
    relative rms is taken as u(ks)'s propagation uses it, one relative u for every cell of a
    solid-angle weighted sum: u² = Σ w²·((a − b)/2)² / Σ w²·((a + b)/2)² over the seen cells
    (w the cells' solid angles)."""
    a = np.asarray(cells_a, float)
    b = np.asarray(cells_b, float)
    if a.shape != b.shape:
        raise ShapeMismatchError(f"half captures' cells have shapes {a.shape} and {b.shape}")
    ok = np.asarray(seen, bool) & np.isfinite(a) & np.isfinite(b)
    w2 = _cell_weights(theta_deg, a.shape) ** 2
    signal = float(np.sum(w2[ok] * ((a[ok] + b[ok]) / 2.0) ** 2))
    if not signal > 0:
        raise ZeroDenominatorError("the half captures show no direct light on the seen cells")
    noise = float(np.sum(w2[ok] * ((a[ok] - b[ok]) / 2.0) ** 2))
    return CellNoise(math.sqrt(noise / signal), int(ok.sum()))


def _grow(mask: BoolArray) -> Iterator[BoolArray]:
    """``mask`` grown by one four-neighbour step at a time (φ periodic, across the poles as
    :func:`harmonic_fill` joins cells): the masks after 1, 2, … steps."""
    nbrs = _neighbours(*mask.shape)
    cur = mask.copy()
    while True:
        nxt = cur.copy()
        for ni, nj in nbrs:
            nxt |= cur[ni, nj]
        yield nxt
        cur = nxt


def fill_leave_out(cells: ArrayLike, seen: ArrayLike, theta_deg: ArrayLike, *,
                   max_share: float = 0.5) -> FillCheck | None:
    """The harmonic fill's error measured on the image itself: the seen cells in a ring around
    the hidden ones, half as wide as the hidden region is deep (its deepest cell's steps to a
    seen one; narrower if the ring would take more than ``max_share`` of the seen cells), are
    left out and filled from the ring's outer edge the same way (:func:`harmonic_fill`, the
    hidden cells hidden still), and compared with what was seen there. The cells left unseen
    (ring and hidden together) are then 1.5× as deep as the hidden ones, which makes up for
    the ring's cells lying nearer the seen ones: on smooth lobes hidden in a cap and a patch
    the estimate was 1.2–3× the fill's true error (more where that error is ~0), as deep a
    ring ~2.5–7×. ``u_rel`` is the rms relative error sqrt(Σ w·(fill − seen)² / Σ w·seen²)
    over the ring (w the cells' solid angles; the seen cells' own noise adds to it);
    ``flux_error_rel`` the error of the ring's summed light. ``cells`` (n_theta, n_phi), the
    direct light; None when no cell is hidden."""
    v = np.asarray(cells, float)
    ok = np.asarray(seen, bool)
    if v.shape != ok.shape:
        raise ShapeMismatchError(f"cells {v.shape} and seen {ok.shape} differ in shape")
    hidden = ~ok
    if not hidden.any():
        return None
    if not ok.any():
        raise GridCoverageError("no grid cell is seen by the camera; check the geometry")
    # the hidden region's depth: steps from the seen cells until it is covered
    depth = 0
    for depth, grown in enumerate(_grow(ok), start=1):
        if grown.all() or depth >= v.size:
            break
    growing = _grow(hidden)
    width = -(-depth // 2)
    rings = [next(growing) for _ in range(width)]
    while width > 1 and (rings[width - 1] & ok).sum() > max_share * ok.sum():
        width -= 1
    ring = rings[width - 1] & ok
    if not ring.any():
        return None
    filled = harmonic_fill(np.where(ok & ~ring, v, 0.0), ok & ~ring)
    w = _cell_weights(theta_deg, v.shape)
    err = filled[ring] - v[ring]
    den = float(np.sum(w[ring] * v[ring] ** 2))
    total = float(np.sum(w[ring] * v[ring]))
    if not (den > 0 and total > 0):
        raise ZeroDenominatorError("the cells around the hidden region show no direct light; "
                                   "the fill cannot be tested")
    return FillCheck(math.sqrt(float(np.sum(w[ring] * err ** 2)) / den),
                     float(np.sum(w[ring] * err)) / total, int(ring.sum()), width)


def closeness_score(theta_deg: ArrayLike, phi_deg: ArrayLike, intensity_a: ArrayLike,
                    intensity_b: ArrayLike) -> float:
    """100 · (1 − ½ ∫|I_a − I_b| dΩ) with both normalised to 1 lm by (2.3) (module docstring)."""
    fa = flux_from_intensity(theta_deg, phi_deg, intensity_a)
    fb = flux_from_intensity(theta_deg, phi_deg, intensity_b)
    if fa == 0 or fb == 0:
        which = "intensity_a" if fa == 0 else "intensity_b"
        raise ZeroDenominatorError(f"{which} integrates to 0; a closeness needs two distributions "
                                   "that emit light")
    diff = np.abs(np.asarray(intensity_a, float) / fa - np.asarray(intensity_b, float) / fb)
    return 100.0 * (1.0 - 0.5 * flux_from_intensity(theta_deg, phi_deg, diff))



# ---------------------------------------------------------------------------------------------
# the camera's pose in its port from the sphere's features seen in place


@dataclass(frozen=True)
class PoseEstimate:
    """Pitch and roll (4.4) of the camera in its port fitted to the occluders' edges in an
    in-place frame, with standard uncertainties (delete-one-feature jackknife)."""

    pitch_deg: float
    roll_deg: float
    u_pitch_deg: float
    u_roll_deg: float
    edge_points: int  # outline points seen at the solution
    contrast: float  # mean edge strength on the outlines over its median in the image


def _outline_points(camera_position: FloatArray, geometry: SphereGeometry,
                    n: int = 720) -> list[tuple[FloatArray, FloatArray]]:
    """World points on each occluder's silhouette as the camera sees it — a disc's rim, a rod's
    two side lines (the axis offset by ± radius across the line of sight) — each with the unit
    vector that leads away from the occluder across its silhouette (in the disc's plane, across
    the rod's line of sight)."""
    out = []
    for occ in geometry.occluders:
        if isinstance(occ, Disc):
            c = np.asarray(occ.centre_m, float)
            nrm = np.asarray(occ.normal, float)
            nrm = nrm / np.linalg.norm(nrm)
            e1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(nrm, e1)
            t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)[:, None]
            radial = np.cos(t) * e1 + np.sin(t) * e2
            out.append((c + occ.radius_m * radial, radial))
        else:
            a = np.asarray(occ.start_m, float)
            b = np.asarray(occ.end_m, float)
            s = np.linspace(0.0, 1.0, n // 2)[:, None]
            q = a + s * (b - a)
            side = np.cross(b - a, q - camera_position)
            side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
            out.append((np.concatenate([q + occ.radius_m * side, q - occ.radius_m * side]),
                        np.concatenate([side, -side])))
    return out


#: how far beyond a silhouette point (pixels) the line of sight must reach the wall for the point
#: to count: the edge's width in the sharpest edge map
_BEYOND_PX = (1.0, 2.0, 3.0)


def _wall_beyond(camera_position: FloatArray, points: FloatArray, outward: FloatArray,
                 radius_m: float, step_m: FloatArray) -> FloatArray:
    """Where the line of sight ``step_m`` beyond each silhouette point (along ``outward``)
    meets the wall (the far root of |o + t·d| = Rs)."""
    d = points + step_m[:, None] * outward - camera_position
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    od = d @ camera_position
    c = float(camera_position @ camera_position) - radius_m ** 2
    t = -od + np.sqrt(np.maximum(od * od - c, 0.0))
    return camera_position + t[:, None] * d


def _against_the_wall(camera_position: FloatArray, points: FloatArray, outward: FloatArray,
                      geometry: SphereGeometry, step_m: FloatArray) -> BoolArray:
    """Whether the line of sight just outside each silhouette point (``step_m`` beyond it,
    along ``outward``) reaches the wall: only there is the silhouette an edge between the
    occluder and the wall. Where another occluder lies behind it (a baffle seen against the
    baffle behind it) the outline is no edge of its own, and the edge next to it in the frame
    is the other occluder's."""
    wall = _wall_beyond(camera_position, points, outward, geometry.radius_m, step_m)
    return ~rays_blocked(camera_position, wall - camera_position, geometry.occluders)


def estimate_pose(camera: FisheyeCamera, geometry: SphereGeometry, image: ArrayLike, *,
                  dark: ArrayLike | None = None, search_deg: float = 10.0,
                  blocks: int = 4) -> PoseEstimate:
    """Pitch and roll (4.4) of the camera in its port from an in-place frame of the lit sphere.

    The occluders of the declared geometry (baffles, the lamp holder) stand out against the wall
    at their silhouettes; the pose is the one that puts the projected silhouettes of the
    geometry (:func:`_outline_points`, with ``camera``'s intrinsics) on the strongest edges of
    the frame: the mean gradient magnitude along them is maximised, first on a coarse grid of
    ±``search_deg`` with a wide blur, then refined (Nelder–Mead) on the sharp image. Only the
    outline points where the wall lies just beyond the silhouette count (not where another
    occluder is behind it), seen from where the pose puts the camera, and each piece of
    outline counts by its length, not by its contrast (:func:`_against_the_wall`). The
    uncertainty is the jackknife spread of the fit with one of the outline pieces left out
    (each occluder's outline in ``blocks`` parts), so it says how well the features agree,
    with the shift of the fit between the sharp and the wider edge map in quadrature (edges
    that are no clean steps move with the blur)."""
    from scipy.optimize import minimize

    img = np.asarray(image, np.float32)
    if img.ndim != 2:
        raise ShapeMismatchError(f"image has shape {img.shape}; pass one mono frame")
    if dark is not None:
        img = img - np.asarray(dark, np.float32)
    if not geometry.occluders:
        raise GridCoverageError("the sphere geometry declares no occluder; the pose needs the "
                                "baffles or the lamp holder in view")
    h, w = img.shape
    rec = camera_to_record(camera)

    def edges(sigma: float) -> NDArray[np.float32]:
        g = cv2.GaussianBlur(img, (0, 0), sigma)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        mag = cv2.magnitude(gx, gy)
        scale = max(float(np.median(mag[mag > 0])) if (mag > 0).any() else 1.0, 1e-12)
        return np.asarray(mag / scale, np.float32)

    # a pixel's angle (at the image centre), for "just outside" a silhouette
    rad_per_px = 1.0 / max(abs(rec["focal_x_px"]), abs(rec["focal_y_px"]))

    def cam_at(p: FloatArray) -> FisheyeCamera:
        return camera_from_record({**rec, "pitch_deg": float(p[0]), "roll_deg": float(p[1])})

    def outline(p: FloatArray) -> list[FloatArray]:
        # the silhouettes as seen from where pose p puts the camera (pitch and roll move it
        # along the wall): an outline point counts where no occluder (its own, shrunk a
        # little) hides it and the wall, not another occluder, lies just beyond it
        pos = np.asarray(cam_at(p).position_m, float)
        pieces = []
        for pts, outward in _outline_points(pos, geometry):
            px_m = rad_per_px * np.linalg.norm(pts - pos, axis=1)
            seen = ~rays_blocked(pos, pts - pos, geometry.occluders, inflate_m=-1e-4)
            for k in _BEYOND_PX:
                seen &= _against_the_wall(pos, pts, outward, geometry, k * px_m)
            for part in np.array_split(pts[seen], blocks):
                if len(part):
                    pieces.append(part)
        if not pieces:
            raise GridCoverageError("no occluder outline is in the camera's view")
        return pieces

    def score(p: FloatArray, mag: NDArray[np.float32], pts: FloatArray,
              wts: FloatArray | None = None) -> float:
        pix = cam_at(p).project(pts)
        ok = (np.isfinite(pix[:, 0]) & (pix[:, 0] >= 0) & (pix[:, 0] <= w - 1)
              & (pix[:, 1] >= 0) & (pix[:, 1] <= h - 1))
        if ok.sum() < 10:
            return 0.0
        m = pix[ok].astype(np.float32)
        vals = cv2.remap(mag, m[:, 0:1], m[:, 1:2], cv2.INTER_LINEAR).ravel()
        if wts is None:
            return float(vals.mean()) * float(ok.mean())
        return float(vals @ wts[ok] / wts[ok].sum()) * float(ok.mean())

    def weighted(pieces: list[FloatArray], p: FloatArray, mag: NDArray[np.float32]
                 ) -> tuple[FloatArray, FloatArray, list[FloatArray]]:
        # every piece of outline counts by its length, not by its contrast: a piece's points
        # are weighted by 1 / its mean edge strength at pose p. The contrast of an outline is
        # the lighting's (a baffle seen against the wall beside the auxiliary lamp's port
        # stands out twenty times more than one against the far wall), and a short piece of
        # high contrast would otherwise set the pose alone
        ws = [np.full(len(q), 1.0 / max(score(p, mag, q), 1.0)) for q in pieces]
        return np.concatenate(pieces), np.concatenate(ws), ws

    all_pts = np.concatenate(outline(np.array([camera.pitch_deg, camera.roll_deg], float)))
    coarse = edges(max(2.0, 0.006 * min(h, w)))
    grid = np.arange(-search_deg, search_deg + 1e-9, 1.0)
    best = max(((float(a), float(b)) for a in grid for b in grid),
               key=lambda p: score(np.array(p), coarse, all_pts[::4]))
    sharp = edges(1.2)
    mid = edges(max(1.2, 0.002 * min(h, w)))

    def refine(mag: NDArray[np.float32], pts: FloatArray, wts: FloatArray, start: FloatArray,
               step: float, xatol: float, fatol: float) -> FloatArray:
        r = minimize(lambda p: -score(p, mag, pts, wts), start, method="Nelder-Mead",  # type: ignore[call-overload]
                     options={"xatol": xatol, "fatol": fatol, "initial_simplex": [
                         start, start + np.array([step, 0.0]), start + np.array([0.0, step])]})
        return np.asarray(r.x, float)

    def fit(pts: FloatArray, wts: FloatArray, start: FloatArray) -> FloatArray:
        x = refine(mid, pts, wts, start, 0.5, 0.01, 1e-6)
        return refine(sharp, pts, wts, x, 0.1, 0.002, 1e-7)

    # the outlines from the coarse pose, fitted, then once more from the fitted pose (how
    # much of each silhouette shows, and a rod's sides, depend on where the camera is)
    p = np.array(best, float)
    all_pts, all_w, _ = weighted(outline(p), p, mid)
    sol = fit(all_pts, all_w, p)
    pieces = outline(sol)
    all_pts, all_w, ws = weighted(pieces, sol, mid)
    sol = fit(all_pts, all_w, sol)
    k = len(pieces)
    jack = np.array([fit(np.concatenate(pieces[:i] + pieces[i + 1:]),
                         np.concatenate(ws[:i] + ws[i + 1:]), sol) for i in range(k)])
    u_jack = np.sqrt((k - 1) / k * np.sum((jack - jack.mean(axis=0)) ** 2, axis=0))
    # the jackknife sees how the features disagree, not a shift they share: an edge that is no
    # clean step (a steep light gradient on one side of it, a neighbouring edge, the steps of a
    # meshed wall's light) has its gradient peak moved by the blur, so the pose fitted on the
    # wider edge map, as precisely, differs by about that shift; it is added in quadrature
    u_blur = np.abs(refine(mid, all_pts, all_w, sol, 0.1, 0.002, 1e-7) - sol)
    u = np.hypot(u_jack, u_blur)
    pix = cam_at(sol).project(all_pts)
    n_seen = int(np.isfinite(pix[:, 0]).sum())
    return PoseEstimate(float(sol[0]), float(sol[1]), float(u[0]), float(u[1]), n_seen,
                        score(sol, sharp, all_pts))
