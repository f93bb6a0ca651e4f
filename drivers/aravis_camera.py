"""GenICam cameras through Aravis 0.8 (PyGObject): ``aravis://<device-id>``.

Facts used (docs/instruments.md; Aravis 0.8 API): ``Aravis.update_device_list()`` then
``get_n_devices()/get_device_id(i)`` discover cameras on every interface (GigE Vision on the
network, USB3 Vision; ``Aravis.enable_interface("Fake")`` adds the in-process fake);
``Aravis.Camera.new(id)`` opens one; exposure (µs), gain and pixel format are GenICam features
behind ``set_exposure_time``/``set_gain``/``set_pixel_format_from_string``; frames flow through
a stream whose buffers we allocate (``Buffer.new_allocate(payload)``), push, and pop with
``timeout_pop_buffer(µs)``; a popped buffer's status says whether the frame is complete.

Freshness: frames already queued when ``acquire`` is called are handed back unused, so a frame
is never older than the call (plus the exposure in progress). Recovery: an incomplete or
missing frame is retried (``lost_frames`` counts them); when the
camera stops answering (killed, cable pulled, power cycled) the driver re-discovers it by id,
re-opens it, re-applies exposure, gain, pixel format and region, and restarts the stream,
for ``reconnect_s`` (the reconnect window), before raising :class:`~.camera.CameraNotFound`.

Aravis is imported lazily, so the module imports on a machine without it; opening then raises a
:class:`~.camera.CameraError` that says how to install it (``scripts/install-aravis``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any
from urllib.parse import unquote, urlparse

import numpy as np

from .camera import (
    PIXEL_FORMATS,
    Camera,
    CameraError,
    CameraNotFound,
    Frame,
    FrameMeta,
    FrameTimeout,
    UnsupportedControl,
    _check_format,
)
from .errors import NotConnected
from .recovery import ReconnectAttemptKnobs, Recovery, RecoveryPolicy


def load_aravis() -> Any:
    """The ``gi.repository.Aravis`` module, or a CameraError naming the fix."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise CameraError(
            f"Aravis 0.8 is not usable from Python ({exc}); run scripts/install-aravis "
            "(Debian aravis-tools gir1.2-aravis-0.8, pip pygobject<3.51)") from None
    return Aravis


def discover(enable_fake: bool = False) -> list[dict[str, str]]:
    """Every camera Aravis can see: id, vendor, model, serial, address, protocol."""
    arv = load_aravis()
    if enable_fake:
        arv.enable_interface("Fake")
    arv.update_device_list()
    out = []
    for i in range(arv.get_n_devices()):
        out.append({"id": arv.get_device_id(i), "vendor": arv.get_device_vendor(i) or "",
                    "model": arv.get_device_model(i) or "",
                    "serial": arv.get_device_serial_nbr(i) or "",
                    "address": arv.get_device_address(i) or "",
                    "protocol": arv.get_device_protocol(i) or ""})
    return out


class AravisCamera(ReconnectAttemptKnobs, Camera):
    """One GenICam camera. ``url`` is ``aravis://<device-id>`` (percent-encoded as needed) or
    ``aravis://`` for the first camera found."""

    def __init__(self, url: str, *, n_buffers: int = 4, frame_rate_hz: float | None = 20.0,
                 retries: int = 3, reconnect_attempts: int = 20,
                 reconnect_wait_s: float = 0.25, reconnect_s: float | None = None,
                 enable_fake: bool = False, frame_timeout_s: float = 5.0,
                 packet_socket: bool = True) -> None:
        super().__init__(url)
        # GigE Vision: let Aravis receive through its AF_PACKET ring when the process may open
        # one (root); False keeps to the UDP socket, the only receiver the shipped systemd
        # unit allows
        self.packet_socket = bool(packet_socket)
        self.frame_timeout_s = float(frame_timeout_s)
        u = urlparse(url)
        if u.scheme != "aravis":
            raise CameraNotFound(f"{url!r} is not an aravis:// URL", device=url)
        ident = unquote((u.netloc + u.path).strip("/"))
        self.camera_id = ident or None
        self.n_buffers = n_buffers
        self.frame_rate_hz = frame_rate_hz
        # ``retries``: additional frames tried after the first; a lost camera is looked for
        # during ``reconnect_s`` (default ``reconnect_attempts`` × ``reconnect_wait_s``),
        # ``reconnect_wait_s`` apart
        window = reconnect_attempts * reconnect_wait_s if reconnect_s is None else reconnect_s
        self.recovery = RecoveryPolicy(url, retries=retries, reconnect_s=float(window),
                                       backoff_s=reconnect_wait_s, backoff_max_s=reconnect_wait_s)
        self.reconnect_wait_s = reconnect_wait_s
        self.enable_fake = enable_fake
        self.lost_frames = 0
        self._arv: Any = None
        self._cam: Any = None
        self._stream: Any = None
        self._running = False
        self._lost = False
        self._stream_meta: tuple[str, float, float] = ("Mono8", 0.0, 0.0)
        self._settings: dict[str | tuple[str, str], Any] = {}
        self._lock = threading.RLock()
        self._frame_id = 0

    @property
    def reconnects(self) -> int:
        return self.recovery.health.reopens

    # -- lifecycle

    def connect(self) -> None:
        if self._cam is not None:
            return  # already open
        self._arv = load_aravis()
        if self.enable_fake:
            self._arv.enable_interface("Fake")
        self._open_device()

    def _open_device(self) -> None:
        arv = self._arv
        arv.update_device_list()
        ids = [arv.get_device_id(i) for i in range(arv.get_n_devices())]
        if self.camera_id is not None and self.camera_id not in ids:
            raise CameraNotFound(
                f"no GenICam camera with id {self.camera_id!r}; found {ids or 'none'} — check "
                "the cable/network and the id in the station file (arv-tool-0.8 lists them)",
                device=self.device_id)
        if not ids:
            raise CameraNotFound("no GenICam camera found; check the cable/network "
                                 "(arv-tool-0.8 lists cameras)", device=self.device_id)
        try:
            self._cam = arv.Camera.new(self.camera_id)
        except Exception as exc:  # GLib.Error
            raise CameraNotFound(f"opening failed: {exc}", device=self.device_id) from None
        if self.camera_id is None:
            self.camera_id = self._cam.get_device_id()
        self._stream = None
        self._running = False

    def close(self) -> None:
        with self._lock:
            self._lost = False
            self._stop()
            self._stream = None
            self._cam = None

    def _camera(self) -> Any:
        if self._cam is None:
            raise NotConnected("connect() the camera first", device=self.device_id)
        return self._cam

    @property
    def info(self) -> dict[str, Any]:
        """What the camera reports of itself over GenICam: vendor, model, serial, sensor size,
        pixel formats (no lens model or calibration: a camera does not know them)."""
        cam = self._camera()

        def ask(name: str) -> Any:
            try:
                return getattr(cam, name)()
            except Exception:  # an optional GenICam node the device lacks
                return None

        size = ask("get_sensor_size")
        return {"vendor": ask("get_vendor_name"), "model": ask("get_model_name"),
                "serial": ask("get_device_serial_number"), "device_id": self.camera_id,
                "sensor_width": int(size[0]) if size else None,
                "sensor_height": int(size[1]) if size else None,
                "pixel_formats": list(self.pixel_formats)}

    # -- GenICam features
    def get_feature(self, name: str) -> Any:
        node = self._camera().get_device().get_feature(name)
        if node is None:
            raise UnsupportedControl(f"the camera has no GenICam feature {name!r}",
                                     device=self.device_id)
        return node.get_value_as_string()

    def set_feature(self, name: str, value: Any) -> None:
        dev = self._camera().get_device()
        if dev.get_feature(name) is None:
            raise UnsupportedControl(f"the camera has no GenICam feature {name!r}",
                                     device=self.device_id)
        self._guard(lambda: dev.set_string_feature_value(name, str(value)), f"set {name}")
        self._settings[("feature", name)] = value
        self._restart_if_running()

    def _guard(self, fn: Callable[[], Any], what: str) -> Any:
        try:
            return fn()
        except Exception as exc:  # GLib.Error from the GenICam layer
            raise UnsupportedControl(f"{what} failed: {exc}", device=self.device_id) from None

    @property
    def pixel_formats(self) -> tuple[str, ...]:
        names = self._camera().dup_available_pixel_formats_as_strings() or []
        return tuple(n for n in names if n in PIXEL_FORMATS)

    def get_pixel_format(self) -> str:
        return str(self._camera().get_pixel_format_as_string())

    def set_pixel_format(self, pixel_format: str) -> None:
        _check_format(pixel_format, self.pixel_formats, self.device_id)
        with self._lock:
            self._stop()
            self._guard(lambda: self._cam.set_pixel_format_from_string(pixel_format),
                        "set pixel format")
            self._settings["pixel_format"] = pixel_format

    def get_exposure_us(self) -> float:
        return float(self._camera().get_exposure_time())

    def set_exposure_us(self, exposure_us: float) -> None:
        lo, hi = self._camera().get_exposure_time_bounds()
        if not lo <= exposure_us <= hi:
            raise UnsupportedControl(f"exposure {exposure_us} µs outside the camera's "
                                     f"[{lo:g}, {hi:g}] µs", device=self.device_id)
        with self._lock:
            self._guard(lambda: self._cam.set_exposure_time(float(exposure_us)), "set exposure")
            self._settings["exposure_us"] = float(exposure_us)
            self._restart_if_running()

    def get_gain_db(self) -> float:
        cam = self._camera()
        return float(cam.get_gain()) if cam.is_gain_available() else 0.0

    def set_gain_db(self, gain_db: float) -> None:
        cam = self._camera()
        if not cam.is_gain_available():
            raise UnsupportedControl("the camera has no gain control", device=self.device_id)
        lo, hi = cam.get_gain_bounds()
        if not lo <= gain_db <= hi:
            raise UnsupportedControl(f"gain {gain_db} outside the camera's [{lo:g}, {hi:g}]",
                                     device=self.device_id)
        with self._lock:
            self._guard(lambda: cam.set_gain(float(gain_db)), "set gain")
            self._settings["gain_db"] = float(gain_db)
            self._restart_if_running()

    def get_region(self) -> tuple[int, int, int, int]:
        r = self._camera().get_region()
        return (int(r.x), int(r.y), int(r.width), int(r.height))

    def set_region(self, x: int, y: int, width: int, height: int) -> None:
        with self._lock:
            self._stop()
            self._guard(lambda: self._cam.set_region(int(x), int(y), int(width), int(height)),
                        "set region")
            got = self.get_region()
            if got != (x, y, width, height):
                raise UnsupportedControl(f"region {(x, y, width, height)} became {got} (the "
                                         "camera's increments); pick a region on its grid",
                                         device=self.device_id)
            self._settings["region"] = (x, y, width, height)

    def sensor_temperature_c(self) -> float | None:
        dev = self._camera().get_device()
        if dev.get_feature("DeviceTemperature") is None:
            return None
        try:
            return float(dev.get_float_feature_value("DeviceTemperature"))
        except Exception:
            return None

    # -- stream
    def _start(self) -> None:
        if self._running:
            return
        cam = self._cam
        arv = self._arv
        cam.set_acquisition_mode(arv.AcquisitionMode.CONTINUOUS)
        if self.frame_rate_hz:
            try:
                cam.set_frame_rate(self.frame_rate_hz)
            except Exception:
                pass  # not every camera exposes a frame-rate control
        if not self.packet_socket and cam.is_gv_device():
            cam.gv_set_stream_options(arv.GvStreamOption.PACKET_SOCKET_DISABLED)
        self._stream = cam.create_stream(None, None)
        self._tune_stream(self._stream)
        size = cam.get_payload()
        for _ in range(self.n_buffers):
            self._stream.push_buffer(arv.Buffer.new_allocate(size))
        cam.start_acquisition()
        self._running = True
        # what every frame of this stream was taken with (settings changes restart the stream),
        # so a frame still queued when the camera vanishes needs no register read
        self._stream_meta = (self.get_pixel_format(), self.get_exposure_us(), self.get_gain_db())

    # GigE Vision stream: how long a frame's missing packets are waited for (resent) before the
    # frame is given up as incomplete.  Aravis' defaults (20 ms, 100 ms) suit an idle PC; on a
    # busy one the receiving thread is late and whole frames were dropped (CI: 5 in 20 s)
    PACKET_TIMEOUT_US = 100_000
    FRAME_RETENTION_US = 1_000_000
    # The UDP receiver's socket buffer. Aravis' "auto" sizes it to one frame's payload, but the
    # kernel charges each datagram its buffer overhead too, so a frame never fit: through the
    # UDP socket every 512x512 Mono16 frame of the fake camera came torn (80 of 80), with a
    # fixed 4 MiB none after a stream's first (0 of 80). The kernel caps it at
    # net.core.rmem_max (docs/instruments.md); the AF_PACKET ring has its own 32 MiB
    SOCKET_BUFFER_BYTES = 8 << 20

    def _tune_stream(self, stream: Any) -> None:
        for prop, value in (("packet-timeout", self.PACKET_TIMEOUT_US),
                            ("frame-retention", self.FRAME_RETENTION_US)):
            if stream.find_property(prop) is not None:  # USB3 Vision streams have neither
                stream.set_property(prop, value)
        if stream.find_property("socket-buffer") is not None:
            stream.set_property("socket-buffer", self._arv.GvStreamSocketBuffer.FIXED)
            stream.set_property("socket-buffer-size", self.SOCKET_BUFFER_BYTES)

    def _stop(self) -> None:
        if self._running and self._cam is not None:
            try:
                self._cam.stop_acquisition()
            except Exception:
                pass  # the camera may be gone; the stream is dropped anyway
        self._running = False
        self._stream = None

    def _restart_if_running(self) -> None:
        # frames in flight were exposed with the old settings; start a fresh stream
        if self._running:
            self._stop()

    def _present(self) -> bool:
        self._arv.update_device_list()
        ids = [self._arv.get_device_id(i) for i in range(self._arv.get_n_devices())]
        return self.camera_id in ids

    def _drop_stream(self) -> None:
        if self._present():
            self._stop()
        else:
            # a vanished camera would make stop_acquisition wait out every GVCP retry
            self._running = False
            self._stream = None

    def _reconnect(self) -> None:
        self._drop_stream()
        self._cam = None

        def reopen() -> None:
            try:
                self._open_device()
                self._reapply()
            except Exception:  # GLib errors while the camera boots
                self._cam = None
                raise

        last = self.recovery.reconnect(reopen, what="reconnect")
        if last is None:
            self._lost = False
            return
        self._lost = True
        raise CameraNotFound(f"the camera did not come back within {self.recovery.reconnect_s:g} s "
                             f"(reconnect_s; {last}); check its power and network",
                             device=self.device_id)

    def _reapply(self) -> None:
        s = self._settings
        cam = self._cam
        if "pixel_format" in s:
            cam.set_pixel_format_from_string(s["pixel_format"])
        if "region" in s:
            cam.set_region(*s["region"])
        if "exposure_us" in s:
            cam.set_exposure_time(s["exposure_us"])
        if "gain_db" in s:
            cam.set_gain(s["gain_db"])
        for key, value in s.items():
            if isinstance(key, tuple) and key[0] == "feature":
                cam.get_device().set_string_feature_value(key[1], str(value))

    def acquire(self, timeout_s: float | None = None) -> Frame:
        timeout_s = self._timeout(timeout_s)
        with self._lock:
            if self._cam is None and self._lost:
                self._reconnect()  # it was gone at the last call; look for it again
            self._camera()
            tries = self.recovery.operation("acquire")
            while True:
                tries.attempt()
                try:
                    self._start()
                except Exception as exc:
                    more = tries.failed(exc, Recovery.REOPEN)
                    self._reconnect()
                    if more:
                        continue
                    break
                # frames queued before this call are stale (the lamp, the exposure or the lab
                # may have changed since): hand them back and wait for a new one
                while (old := self._stream.try_pop_buffer()) is not None:
                    self._stream.push_buffer(old)
                buf = self._stream.timeout_pop_buffer(int(timeout_s * 1e6))
                if buf is None:
                    # nothing within the timeout: the camera may be gone — find it again
                    self.lost_frames += 1
                    more = tries.failed(f"no frame within {timeout_s} s", Recovery.REOPEN)
                    self._reconnect()
                    if more:
                        continue
                    break
                status = buf.get_status()
                if status != self._arv.BufferStatus.SUCCESS:
                    self.lost_frames += 1
                    self._stream.push_buffer(buf)
                    # a buffer handed back unfilled (CLEARED): the receiving thread took
                    # foreign packets for this stream's. Aravis' packet-socket receiver (used
                    # when the process may open AF_PACKET, e.g. as root; the shipped unit may
                    # not) parses what reaches the interface before its port filter is on;
                    # CI's busy loopback gave a restarted camera nothing else. A new stream
                    # starts clean. A torn frame (missing packets) is retried on this stream:
                    # a new one's first frame is the likeliest to tear
                    restart = status == self._arv.BufferStatus.CLEARED
                    more = tries.failed(f"incomplete frame ({status})", Recovery.RESYNC,
                                        note="starting a new stream" if restart else "")
                    if restart:
                        self._drop_stream()
                    if more:
                        continue
                    break
                frame = self._to_frame(buf)
                self._stream.push_buffer(buf)
                return frame
            if not self._present():
                # the last frames were torn because the camera went away mid-stream (no
                # stop_acquisition: it would wait out every GVCP retry)
                self._running = False
                self._stream = None
                self._cam = None
                self._lost = True
                raise CameraNotFound("the camera no longer answers discovery (it did not come "
                                     "back); check its power and network",
                                     device=self.device_id)
            raise FrameTimeout(f"no complete frame in {self.retries + 1} tries of {timeout_s} s "
                               f"({self.lost_frames} lost so far)", device=self.device_id)

    def _to_frame(self, buf: Any) -> Frame:
        w, h = buf.get_image_width(), buf.get_image_height()
        fmt, exposure_us, gain_db = self._stream_meta
        bits = PIXEL_FORMATS.get(fmt)
        if bits is None:
            raise UnsupportedControl(f"the camera streams {fmt}; set a mono format "
                                     f"({', '.join(PIXEL_FORMATS)})", device=self.device_id)
        dtype = np.uint8 if bits == 8 else np.dtype("<u2")
        data = np.frombuffer(buf.get_data(), dtype=dtype)[: w * h].reshape(h, w).copy()
        self._frame_id += 1
        try:
            temperature = self.sensor_temperature_c()
        except Exception:  # the camera may have gone since the frame arrived
            temperature = None
        meta = FrameMeta(exposure_us, gain_db, buf.get_timestamp() * 1e-9, temperature,
                         int(buf.get_frame_id()), fmt)
        return Frame(data.astype(np.uint8 if bits == 8 else np.uint16, copy=False), meta)
