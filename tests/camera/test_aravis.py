"""Aravis driver against the real fake GigE Vision camera ``arv-fake-gv-camera-0.8`` on
127.0.0.1, started here as a subprocess (scripts/install-aravis installs it). Skipped only when
Aravis is not installed, with the reason."""

from __future__ import annotations

import shutil
import subprocess
import time

import numpy as np
import pytest

from spherelab.drivers.camera import CameraNotFound, UnsupportedControl
from spherelab.drivers.cameras import open_camera

FAKE = shutil.which("arv-fake-gv-camera-0.8")


def _aravis_reason() -> str | None:
    if FAKE is None:
        return "arv-fake-gv-camera-0.8 not installed (run scripts/install-aravis as root)"
    try:
        from spherelab.drivers.aravis_camera import load_aravis

        load_aravis()
    except Exception as exc:  # CameraError with the fix in its text
        return str(exc)
    return None


pytestmark = pytest.mark.requires(_aravis_reason())

DEVICE = "Aravis-Fake-GV01"


def _start_fake() -> subprocess.Popen:
    proc = subprocess.Popen([FAKE, "-i", "127.0.0.1"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    from spherelab.drivers.aravis_camera import discover

    for _ in range(50):  # until it answers discovery
        if any(d["id"] == DEVICE for d in discover()):
            return proc
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the fake camera did not appear")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def shared_fake():
    """One fake camera for the tests that leave it running."""
    proc = _start_fake()
    yield proc
    _stop(proc)


@pytest.fixture()
def fake(shared_fake):
    """For the recovery test (last in the file): it kills the shared camera and starts its own."""
    holder = {"proc": shared_fake}
    yield holder
    if holder["proc"] is not shared_fake:
        _stop(holder["proc"])


def test_discovery_lists_the_fake_camera(shared_fake):
    from spherelab.drivers.aravis_camera import discover

    found = {d["id"]: d for d in discover()}
    assert found[DEVICE]["address"] == "127.0.0.1"
    assert found[DEVICE]["protocol"] == "GigEVision"
    assert found[DEVICE]["serial"] == "GV01"


def test_frames_have_the_advertised_size_and_format(shared_fake):
    cam = open_camera(f"aravis://{DEVICE}")
    try:
        _, _, w, h = cam.get_region()
        assert (w, h) == (int(cam.get_feature("Width")), int(cam.get_feature("Height")))
        assert "Mono8" in cam.pixel_formats and "Mono16" in cam.pixel_formats
        # what GenICam reports of the device: identity, sensor, formats — no calibration
        info = cam.info
        assert info["serial"] == "GV01" and info["sensor_width"] >= w
        assert set(info) == {"vendor", "model", "serial", "device_id", "sensor_width",
                             "sensor_height", "pixel_formats"}
        cam.set_pixel_format("Mono8")
        f8 = cam.acquire()
        assert f8.data.shape == (h, w) and f8.data.dtype == np.uint8
        # the GigE stream waits for late packets as a busy lab PC needs, not Aravis' 100 ms
        stream = cam._stream  # the driver's Aravis stream, read back through Aravis itself
        assert stream.get_property("frame-retention") == type(cam).FRAME_RETENTION_US
        assert stream.get_property("packet-timeout") == type(cam).PACKET_TIMEOUT_US
        assert f8.meta.pixel_format == "Mono8"
        cam.set_pixel_format("Mono16")
        f16 = cam.acquire()
        assert f16.data.shape == (h, w) and f16.data.dtype == np.uint16
        assert cam.get_feature("PixelFormat") == "Mono16"
        assert f16.data.max() > 255  # really 16-bit samples, not 8-bit ones widened
        cam.set_pixel_format("Mono8")
        cam.set_region(0, 0, 256, 128)
        small = cam.acquire()
        assert small.data.shape == (128, 256)
        cam.set_region(0, 0, w, h)
        with pytest.raises(UnsupportedControl, match="Mono12"):
            cam.set_pixel_format("Mono12")  # the fake camera does not offer it
    finally:
        cam.close()


def test_exposure_change_shows_in_metadata_and_signal(shared_fake):
    cam = open_camera(f"aravis://{DEVICE}")
    try:
        cam.set_pixel_format("Mono16")
        cam.set_exposure_us(2000.0)
        a = cam.acquire_average(2)
        cam.set_exposure_us(4000.0)
        b = cam.acquire()
        assert [m.exposure_us for m in a.metas] == [2000.0, 2000.0]
        assert b.meta.exposure_us == 4000.0
        assert float(cam.get_feature("ExposureTimeAbs")) == 4000.0
        # the fake sensor's pattern scales with exposure: twice the time, twice the signal
        assert b.data.mean() / a.data.mean() == pytest.approx(2.0, rel=0.02)
        with pytest.raises(UnsupportedControl, match="outside"):
            cam.set_exposure_us(1e9)
        # a frame is never one that waited in the queue before the call
        cam.acquire()
        time.sleep(0.5)
        t_call = time.time()
        fresh = cam.acquire()
        assert fresh.meta.timestamp_s > t_call - 0.1  # 20 fps: one frame period + exposure
        bracket = cam.exposure_bracket([1000.0, 3000.0], n=1)
        assert [fr.exposure_us for fr, _ in bracket] == [1000.0, 3000.0]
        assert cam.get_exposure_us() == 4000.0  # restored
    finally:
        cam.close()


def _rmem_max() -> int:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 0


@pytest.mark.requires(None if _rmem_max() >= 2 << 20 else
                      f"net.core.rmem_max is {_rmem_max()} bytes: the UDP receiver needs more "
                      "socket buffer than that (sysctl -w net.core.rmem_max=8388608)")
def test_the_udp_receiver_the_shipped_unit_allows_delivers_whole_frames(shared_fake):
    """The tests run as root, where Aravis receives through an AF_PACKET ring; the shipped unit
    allows no AF_PACKET, so a lab's daemon receives through a UDP socket. Full-size Mono16
    frames through it: with Aravis' own socket-buffer sizing every one came torn."""
    cam = open_camera(f"aravis://{DEVICE}", packet_socket=False)
    try:
        cam.set_pixel_format("Mono16")
        _, _, w, h = cam.get_region()
        frames = [cam.acquire() for _ in range(10)]
        assert all(f.data.shape == (h, w) and f.data.dtype == np.uint16 for f in frames)
        assert cam._stream.get_property("socket-buffer-size") == type(cam).SOCKET_BUFFER_BYTES
        # a stream's first frame may tear before Aravis sizes the socket; the retries absorb it
        assert cam.lost_frames <= cam.retries
    finally:
        cam.close()


class _StreamHandingBackUnfilled:
    """The driver's real Aravis stream, except that its next pop hands back a buffer the
    receiving thread never filled (status CLEARED), as a stream does when it cannot place the
    camera's packets; CI met a restarted camera whose stream gave nothing else."""

    def __init__(self, stream, size):
        from spherelab.drivers.aravis_camera import load_aravis

        self._real = stream
        self._unfilled = load_aravis().Buffer.new_allocate(size)

    def timeout_pop_buffer(self, timeout_us):
        buf, self._unfilled = self._unfilled, None
        return buf if buf is not None else self._real.timeout_pop_buffer(timeout_us)

    def __getattr__(self, name):
        return getattr(self._real, name)


def test_a_stream_that_hands_back_unfilled_buffers_is_replaced(shared_fake):
    from spherelab.drivers.aravis_camera import load_aravis

    cam = open_camera(f"aravis://{DEVICE}", retries=3)
    broken = None
    try:
        cam.set_pixel_format("Mono16")
        cam.acquire()
        broken = _StreamHandingBackUnfilled(cam._stream, cam._cam.get_payload())
        real = broken._real
        cam._stream = broken
        assert broken._unfilled.get_status() == load_aravis().BufferStatus.CLEARED
        lost, resyncs = cam.lost_frames, cam.recovery.health.resyncs
        frame = cam.acquire()
        # the frame came from a new stream of the camera's, after at least the injected loss
        # (CI's busy loopback made a new stream's first buffer come back unfilled as well:
        # Aravis' packet-socket receiver parses what arrives before its port filter is on)
        assert cam._stream is not broken and cam._stream is not real
        assert cam.lost_frames >= lost + 1 and cam.recovery.health.resyncs >= resyncs + 1
        assert frame.data.dtype == np.uint16 and frame.meta.pixel_format == "Mono16"
    finally:
        if broken is not None:
            # a failed assertion's traceback keeps this frame's locals: the old stream would
            # keep the device, and its control privilege, from the next test's camera
            broken._real = real = None
        cam.close()


def test_unknown_device_id_names_what_was_found(shared_fake):
    with pytest.raises(CameraNotFound, match="no GenICam camera with id 'nope'"):
        open_camera("aravis://nope")


def test_recovers_when_the_camera_is_killed_and_restarted(fake):
    cam = open_camera(f"aravis://{DEVICE}", retries=0, reconnect_attempts=1,
                      reconnect_wait_s=0.05)
    try:
        cam.set_pixel_format("Mono16")
        cam.set_exposure_us(3000.0)
        cam.set_region(0, 0, 256, 192)
        # a freshly started fake camera may drop its first frame (CI saw it on a loaded
        # machine): retries absorb that, as a station file's would; the gone check below
        # wants none
        cam.retries = 3
        before = cam.acquire()
        assert before.data.shape == (192, 256)
        cam.retries = 0
        _stop(fake["proc"])
        # gone and not back: a typed error, not a hang. Frames the camera sent before it died
        # may still be in the socket's buffer when the receiving thread is late (a loaded
        # machine: a CI-like run lost 1 of 15 to it); at most one per stream buffer, then the
        # error
        with pytest.raises(CameraNotFound, match="did not come back"):
            for _ in range(cam.n_buffers + 1):
                assert cam.acquire(timeout_s=0.5).data.shape == (192, 256)
        fake["proc"] = _start_fake()
        cam.reconnect_attempts = 40
        # the first frame of a restarted camera: generous, the suite shares the cores (a
        # freshly started fake camera may drop its first frames while it boots: the driver's
        # own retries absorb that, as a station file's retries would)
        cam.retries = 3
        after = cam.acquire(timeout_s=5.0)
        assert cam.reconnects >= 1 and cam.lost_frames >= 1
        # the settings were re-applied to the restarted camera
        assert after.data.dtype == np.uint16 and after.meta.exposure_us == 3000.0
        assert cam.get_feature("PixelFormat") == "Mono16"
        assert after.data.shape == (192, 256)  # the region too
        # and it streams on normally
        assert cam.acquire().meta.frame_id != after.meta.frame_id
    finally:
        cam.close()
