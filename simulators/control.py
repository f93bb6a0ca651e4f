"""The simulator's control endpoint: HTTP/JSON on 127.0.0.1 (docs/architecture.md).

    GET    /truth       the truth JSON (same as ``spherelab sim truth``), with ``cameras``
                        (each camera's lens, pose, intrinsics record and flat field as built)
                        and ``srdf_grid`` (the SRDF on the record grid)
    GET    /truth/srdf  the true K(θ,φ) and the named features it was built from
    GET    /truth/distribution?lamp=NAME   a lamp's true relative intensity distribution
    GET    /truth/t_rel the sphere's true relative spectral throughput T_rel(λ): empty, for an
                     isotropic lamp at the centre (``t_rel``), and with each standard lamp
                     mounted and lit (``t_rel_with_lamp``: what a measurement with it sees)
    GET    /truth/camera?name=NAME  a camera's true lens (focal lengths, principal point, KB)
    GET    /truth/flat_field?name=NAME  a camera's true pixel response (vignetting × PRNU)
    PUT    /camera_view {"scene": …, "board_rvec", "board_tvec"} | null  the operator's target
    POST   /mount       {"object": NAME | null}  → {"mounted": NAME | null}
    GET    /mounted     {"mounted": NAME | null}
    GET    /faults      pending faults
    POST   /faults      one fault object or a list of them (lab_api.Fault fields)
    DELETE /faults      clear all (``?instrument=NAME`` clears one instrument's)
    GET    /faults/hits {"hits": {INSTRUMENT: {KIND: n}}} exchanges each fault kind affected
    GET    /setpoints   every supply setpoint with its lab time
    GET    /clock       {"now_s", "time_scale", "epoch_unix"}
    GET    /lamps       live lamp states (current, flux, warmth, burn hours, open filament)
    POST   /repair      {"lamp": NAME}  fit a new filament (an operator action)
    GET    /stage       {"holds": "beam"|"camera"|"none", "angles_deg": [...] | null}
    PUT    /stage       {"holds": ...}  what the operator put on the rotation stage
    GET    /reference_head  {"placed": bool}
    PUT    /reference_head  {"placed": bool}  the operator puts the reference photometer's head
                        in the precision aperture's plane (blocking the beam) or takes it away

Errors are JSON ``{"error": message}`` with 400 (bad request), 404 (unknown path) or 405.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from .faults import FaultError, fault_from_dict
from .truth import true_distribution, true_srdf, truth

if TYPE_CHECKING:  # pragma: no cover
    from .lab import VirtualLab


class _Handler(BaseHTTPRequestHandler):
    server: _ControlServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        pass  # the simulator's stdout carries endpoints, not an access log

    # --- helpers -----------------------------------------------------------------------------
    def _send(self, status: int, body: Any) -> None:
        data = json.dumps(body).encode("utf-8")
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _body(self) -> Any:
        length = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(length) if length else b""
        if not raw:
            raise _BadRequest("request body is empty; send JSON")
        try:
            return json.loads(raw)
        except json.JSONDecodeError as exc:
            raise _BadRequest(f"request body is not JSON ({exc})") from exc

    def _route(self, method: str) -> None:
        url = urlsplit(self.path)
        lab = self.server.lab
        routes = {
            ("GET", "/truth"): lambda: full_truth(lab),
            ("GET", "/truth/srdf"): lambda: true_srdf(lab),
            ("GET", "/truth/distribution"): lambda: true_distribution(
                lab, self._query_arg(url.query, "lamp")),
            ("GET", "/truth/t_rel"): lambda: true_t_rel(lab),
            ("GET", "/truth/camera"): lambda: self._true_camera(lab, url.query),
            ("PUT", "/camera_view"): lambda: self._set_camera_view(lab),
            ("GET", "/truth/flat_field"): lambda: self._true_flat(lab, url.query),
            ("GET", "/mounted"): lambda: {"mounted": lab.mounted()},
            ("POST", "/mount"): lambda: self._mount(lab),
            ("GET", "/faults"): lambda: {"faults": lab.faults()},
            ("POST", "/faults"): lambda: self._add_faults(lab),
            ("DELETE", "/faults"): lambda: self._clear_faults(lab, url.query),
            ("GET", "/faults/hits"): lambda: {"hits": lab.fault_hits()},
            ("GET", "/setpoints"): lambda: {"setpoints": lab.setpoints()},
            ("GET", "/clock"): lambda: {
                "now_s": lab.clock.now(), "time_scale": lab.clock.time_scale,
                "epoch_unix": getattr(lab.clock, "epoch_unix", None)},
            ("GET", "/lamps"): lambda: {"lamps": lab.lamp_states()},
            ("POST", "/repair"): lambda: self._repair(lab),
            ("GET", "/stage"): lambda: self._stage_state(lab),
            ("PUT", "/stage"): lambda: self._set_stage(lab),
            ("GET", "/reference_head"): lambda: {"placed": lab.reference_head_placed()},
            ("PUT", "/reference_head"): lambda: self._place_reference_head(lab),
        }
        handler = routes.get((method, url.path))
        if handler is None:
            if any(path == url.path for _, path in routes):
                allowed = sorted(m for m, path in routes if path == url.path)
                self._send(405, {"error": f"{method} not allowed on {url.path}; use "
                                          f"{', '.join(allowed)}"})
            else:
                paths = sorted({path for _, path in routes})
                self._send(404, {"error": f"no endpoint {url.path}; try {', '.join(paths)}"})
            return
        try:
            self._send(200, handler())
        except (_BadRequest, ValueError) as exc:
            self._send(400, {"error": str(exc)})

    # --- actions -----------------------------------------------------------------------------
    def _mount(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        if not isinstance(body, dict) or "object" not in body:
            raise _BadRequest('body must be {"object": NAME} or {"object": null}')
        name = body["object"]
        if name is not None and not isinstance(name, str):
            raise _BadRequest(f"object must be a lamp name or null, got {name!r}")
        lab.mount(name)
        return {"mounted": lab.mounted()}

    def _add_faults(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        items = body if isinstance(body, list) else [body]
        faults = [fault_from_dict(item) for item in items]
        for fault in faults:
            lab.add_fault(fault)
        return {"faults": lab.faults()}

    @staticmethod
    def _query_arg(query: str, name: str) -> str:
        values = parse_qs(query).get(name)
        if not values:
            raise _BadRequest(f"query parameter {name!r} is required, e.g. ?{name}=NAME")
        return values[0]

    def _clear_faults(self, lab: VirtualLab, query: str) -> dict[str, Any]:
        instrument = parse_qs(query).get("instrument", [None])[0]
        return {"cleared": lab.clear_faults(instrument)}

    def _repair(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        if not isinstance(body, dict) or not isinstance(body.get("lamp"), str):
            raise _BadRequest('body must be {"lamp": NAME}')
        lab.repair_lamp(body["lamp"])
        return {"lamps": lab.lamp_states()}

    def _true_camera(self, lab: VirtualLab, query: str) -> dict[str, Any]:
        cams = lab.cameras()
        name = parse_qs(query).get("name", [next(iter(cams), "")])[0]
        if name not in cams:
            raise _BadRequest(f"no camera {name!r}; the lab serves {', '.join(cams) or 'none'}")
        sim = cams[name]
        lens, mount = sim.lens, sim.mount
        return {"name": name, "mapping": lens.base, "focal_x_px": float(lens.focal_x_px),
                "focal_y_px": float(lens.focal_y_px), "cx_px": float(lens.cx_px),
                "cy_px": float(lens.cy_px), "kb": list(lens.kb),
                "pitch_deg": mount.pitch_deg, "roll_deg": mount.roll_deg}

    def _true_flat(self, lab: VirtualLab, query: str) -> dict[str, Any]:
        cams = lab.cameras()
        name = parse_qs(query).get("name", [next(iter(cams), "")])[0]
        if name not in cams:
            raise _BadRequest(f"no camera {name!r}; the lab serves {', '.join(cams) or 'none'}")
        response = cams[name].response
        return {"name": name, "response": [[round(float(v), 7) for v in row]
                                           for row in response]}

    def _set_camera_view(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        if body is not None and not isinstance(body, dict):
            raise _BadRequest('body must be {"scene": …} or null')
        lab.set_camera_view(body)
        return {"camera_view": lab.camera_view()}

    @staticmethod
    def _stage_state(lab: VirtualLab) -> dict[str, Any]:
        angles = lab.stage_angles_deg()
        return {"holds": lab.stage_load(), "angles_deg": None if angles is None else
                list(angles)}

    def _set_stage(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        if not isinstance(body, dict) or not isinstance(body.get("holds"), str):
            raise _BadRequest('body must be {"holds": "beam" | "camera" | "none"}')
        lab.set_stage_load(body["holds"])
        return self._stage_state(lab)

    def _place_reference_head(self, lab: VirtualLab) -> dict[str, Any]:
        body = self._body()
        placed = body.get("placed") if isinstance(body, dict) else None
        if not isinstance(placed, bool):
            raise _BadRequest('send {"placed": true} or {"placed": false}')
        return {"placed": lab.place_reference_head(placed)}  # LabError: a 400

    def do_GET(self) -> None:
        self._route("GET")

    def do_POST(self) -> None:
        self._route("POST")

    def do_DELETE(self) -> None:
        self._route("DELETE")

    def do_PUT(self) -> None:
        self._route("PUT")


class _BadRequest(ValueError):
    pass


def full_truth(lab: VirtualLab) -> dict[str, Any]:
    """The truth JSON, the twin's cameras as built and the SRDF on the record grid: what tests
    judge the product's calibrations by (never an instrument interface)."""
    from .fisheye_camera import camera_truth, cameras

    out = truth(lab)
    out["cameras"] = {name: camera_truth(sim) for name, sim in cameras(lab).items()}
    srdf = true_srdf(lab)
    out["srdf_grid"] = {k: srdf[k] for k in ("theta_deg", "phi_deg", "srdf")}
    return out


class _ControlServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, lab: VirtualLab, host: str, port: int) -> None:
        self.lab = lab
        super().__init__((host, port), _Handler)


class ControlServer:
    """The control endpoint served from a background thread; ``close()`` stops it."""

    def __init__(self, lab: VirtualLab, host: str = "127.0.0.1", port: int = 0) -> None:
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"host must be 127.0.0.1 (loopback only), got {host!r}")
        self._server = _ControlServer(lab, host, port)
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        name="sim-control", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)


__all__ = ["ControlServer", "FaultError"]


def true_t_rel(lab: Any) -> dict[str, Any]:
    """T_rel(λ) of the twin, relative to λ_ref: of the empty sphere for an isotropic lamp at
    the centre, and as a spectroradiometer sees it with each standard lamp mounted and lit
    (the lamp's own distribution and its absorption change the sphere's spectral response,
    by up to a few 0.1 % in the blue)."""
    wl = lab.wavelength_nm
    ref = lab.sphere.reference_wavelength_nm
    by_lamp = {}
    for name in lab.lamps_of_kind("standard"):
        per_w = lab.signal_per_watt(name, name)
        by_lamp[name] = (per_w / float(np.interp(ref, wl, per_w))).tolist()
    return {"wavelength_nm": wl.tolist(), "t_rel": lab.sphere.t_rel.tolist(),
            "t_rel_with_lamp": by_lamp, "reference_wavelength_nm": ref}
