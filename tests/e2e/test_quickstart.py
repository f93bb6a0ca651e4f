"""The quick start as a user meets it: ``scripts/quickstart.py`` (what ``make run`` runs) on a
real pseudo-terminal prints the console URL and a token that the daemon accepts, and a Ctrl-C
typed at that terminal (SIGINT to the whole foreground process group) stops the daemon first
and the virtual lab after it — not the lab first, which left the daemon retrying the lab's
vanished supplies for half a minute with a screen of connection errors."""

from __future__ import annotations

import os
import pty
import re
import select
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _read_until(fd: int, done: Callable[[bytes], bool], timeout_s: float) -> bytes:
    """What the terminal shows until ``done(what it showed)`` or the timeout."""
    buf = b""
    end = time.monotonic() + timeout_s
    while not done(buf) and time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            try:
                buf += os.read(fd, 65536)
            except OSError:  # nobody holds the terminal open (yet/any more)
                time.sleep(0.2)
    return buf


def test_ctrl_c_at_the_terminal_stops_the_daemon_before_the_lab(tmp_path: Path) -> None:
    port = _free_port()
    pid, fd = pty.fork()
    if pid == 0:  # the child: a shell user's foreground job on this terminal
        os.execv(sys.executable, [sys.executable, str(ROOT / "scripts" / "quickstart.py"),
                                  "--port", str(port), "--state-dir", str(tmp_path / "qs")])
    try:
        out = _read_until(fd, lambda b: b"Ctrl-C stops" in b, 120)
        assert b"Ctrl-C stops" in out, out.decode(errors="replace")[-3000:]
        text = out.decode(errors="replace")
        console = re.search(r"console:\s+(\S+)", text)
        token = re.search(r"operator token:\s+(\S+)", text)
        assert console and token, text[-2000:]
        with urllib.request.urlopen(console.group(1), timeout=10) as r:
            assert r.status == 200  # the console page
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/v1/runs",
                                     headers={"Authorization": f"Bearer {token.group(1)}"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 200  # the printed token is one the daemon takes
        os.write(fd, b"\x03")  # Ctrl-C, through the terminal's line discipline
        exited: list[int] = []

        def quickstart_exited(_: bytes) -> bool:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                exited.append(status)
            return bool(exited)

        rest = _read_until(fd, quickstart_exited, 120)
        assert exited, "quickstart still running 120 s after Ctrl-C"
        status = exited[0]
        tail = rest.decode(errors="replace")
        assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, tail[-3000:]
        assert "spherelab sim: stopped" in tail, tail[-3000:]
        # the lab went last: the daemon never lost its supplies while it made sure of them
        assert "Connection refused" not in tail and "could not open port" not in tail, \
            tail[-3000:]
        assert "failed" not in tail.split("spherelab sim: stopped")[0], tail[-3000:]
    finally:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        os.close(fd)
        # its children run in sessions of their own: nothing outlives a failed test
        subprocess.run(["pkill", "-KILL", "-f", str(tmp_path / "qs")], check=False)
