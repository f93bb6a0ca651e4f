#!/usr/bin/env python3
"""The quick start: the virtual lab, the daemon against it (SQLite), an operator token.

    .venv/bin/python scripts/quickstart.py [--port 8470] [--state-dir var/quickstart]

Starts ``spherelab sim --scenario default`` and ``spherelab serve`` as their own processes,
creates an operator token, prints the console and API docs URLs and the token, and runs until
Ctrl-C / SIGTERM, then stops both (SIGTERM: the daemon finishes its journal and ramps lamps down).
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPHERELAB = Path(sys.executable).with_name("spherelab")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=8470)
    ap.add_argument("--state-dir", type=Path, default=ROOT / "var" / "quickstart")
    ap.add_argument("--scenario", default="default")
    ap.add_argument(
        "--time-scale",
        type=float,
        default=600.0,
        help="lab seconds per wall second (600: an overnight sequence in minutes)",
    )
    args = ap.parse_args()
    state = args.state_dir.resolve()
    state.mkdir(parents=True, exist_ok=True)
    station = state / "station.toml"
    station.unlink(missing_ok=True)

    procs: list[subprocess.Popen[str]] = []

    def stop(*_: object) -> None:
        # the daemon first (it ramps lamps down through the simulated supplies), then the lab
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()

    def on_signal(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    try:
        sim = subprocess.Popen(
            [
                str(SPHERELAB),
                "sim",
                "--scenario",
                args.scenario,
                "--time-scale",
                f"{args.time_scale:g}",
                "--station-out",
                str(station),
            ],
            stdout=subprocess.PIPE,
            text=True,
            # its own session: a Ctrl-C at the terminal reaches this script only, which stops
            # the daemon first and the lab after it (the daemon makes sure every lamp is dark
            # through the lab's supplies; a lab gone first leaves it retrying them)
            start_new_session=True,
        )
        procs.append(sim)
        assert sim.stdout is not None
        for line in sim.stdout:
            print(line, end="")
            if line.startswith("station"):
                break
        if not station.exists():
            print("quickstart: the virtual lab did not start", file=sys.stderr)
            return 1
        token = subprocess.run(
            [
                str(SPHERELAB),
                "token",
                "create",
                "--role",
                "operator",
                "--name",
                "quickstart",
                "--state-dir",
                str(state),
            ],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        serve = subprocess.Popen(
            [
                str(SPHERELAB),
                "serve",
                "--station",
                str(station),
                "--port",
                str(args.port),
                "--state-dir",
                str(state),
            ],
            start_new_session=True,  # stopped by this script, in order (above)
        )
        procs.append(serve)
        url = f"http://127.0.0.1:{args.port}"
        for _ in range(300):
            if serve.poll() is not None:
                print("quickstart: spherelab serve exited", file=sys.stderr)
                stop()
                return 1
            try:
                with urllib.request.urlopen(f"{url}/api/v1/health", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.2)
        print()
        print(f"  console:         {url}/   (sign in with the token below)")
        print(f"  API docs:        {url}/docs   (Authorize -> paste the token)")
        print(f"  operator token:  {token}")
        print(
            '  try:            POST /api/v1/runs with {"protocol": "substitution", "parameters": '
            '{"standard_lamp": "std_1", "duts": ["led_omni", "led_panel", "led_spot", '
            '"led_filament"], "unattended": true}}'
        )
        print("                  (unattended: the virtual lab mounts each lamp itself; without it "
              "the run waits in awaiting_operator for POST /runs/{id}/confirm)")
        print("  Ctrl-C stops the daemon and the virtual lab.")
        threading.Thread(target=lambda: [print(x, end="") for x in sim.stdout], daemon=True).start()
        serve.wait()
    except KeyboardInterrupt:
        pass
    finally:
        stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
