"""End-to-end kit: the virtual lab and the daemon as two processes, started by their CLI
commands exactly as in production (``spherelab sim … --station-out``, ``spherelab serve
--station … --db sqlite:///…``), on free loopback ports in a tmp dir; tokens made with
``spherelab token create``; lab software talks to the daemon over HTTP only.

Helpers: ``Api`` (a bearer-token REST client), ``Operator`` (answers ``awaiting_operator`` the
way a person at the sphere does: ``POST /mount`` on the simulator's control endpoint, then
``POST /runs/{id}/confirm``), ``SseFollower`` (reads ``GET /events`` in a thread, every event in
order) and ``run_to_end``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import httpx
import tomli_w

SPHERELAB = Path(sys.executable).with_name("spherelab")
TERMINAL = ("completed", "failed", "aborted", "interrupted")
TIME_SCALE = 600.0
DEFAULT_DUTS = ["led_omni", "led_panel", "led_spot", "led_filament"]
# a record file's own "kind" -> the daemon's calibration kind (GET|POST /calibrations/{kind})
RECORD_KINDS = {"standard_lamp_certificate": "lamp_certificate"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ----------------------------------------------------------------------------- REST client
class Api:
    """The daemon's REST API with one bearer token (``token=None``: anonymous)."""

    def __init__(self, base: str, token: str | None) -> None:
        self.base = base.rstrip("/")
        self.token = token
        self.client = httpx.Client(timeout=30.0)

    def with_token(self, token: str | None) -> Api:
        return Api(self.base, token)

    def request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        headers = dict(kw.pop("headers", {}) or {})
        if self.token:
            headers.setdefault("Authorization", f"Bearer {self.token}")
        return self.client.request(method, f"{self.base}/api/v1{path}", headers=headers, **kw)

    def get(self, path: str, **kw: Any) -> Any:
        r = self.request("GET", path, **kw)
        assert r.status_code == 200, f"GET {path}: {r.status_code} {r.text[:500]}"
        return r.json()

    def post(self, path: str, body: Any = None, expect: int | tuple[int, ...] = (200, 201),
             **kw: Any) -> Any:
        r = self.request("POST", path, json=body, **kw)
        ok = (expect,) if isinstance(expect, int) else expect
        assert r.status_code in ok, f"POST {path}: {r.status_code} {r.text[:500]}"
        return r.json()

    def readings(self, run_id: str) -> list[dict[str, Any]]:
        """Every journal row of a run, all pages."""
        out: list[dict[str, Any]] = []
        after = 0
        while True:
            page = self.get(f"/runs/{run_id}/readings", params={"after_seq": after,
                                                                 "limit": 1000})
            out += page["items"]
            if page["next_after_seq"] is None:
                return out
            after = page["next_after_seq"]

    def close(self) -> None:
        self.client.close()


class Control:
    """The simulator's control endpoint (``[simulator] control``)."""

    def __init__(self, url: str) -> None:
        self.url = url.rstrip("/")
        self.client = httpx.Client(timeout=30.0)

    def get(self, path: str) -> Any:
        r = self.client.get(self.url + path)
        assert r.status_code == 200, f"control GET {path}: {r.status_code} {r.text}"
        return r.json()

    def post(self, path: str, body: Any) -> Any:
        r = self.client.post(self.url + path, json=body)
        assert r.status_code == 200, f"control POST {path}: {r.status_code} {r.text}"
        return r.json()

    def put(self, path: str, body: Any) -> Any:
        # JSON null is a body too (``PUT /camera_view null``: the camera sees the sphere again)
        r = self.client.put(self.url + path, content=json.dumps(body),
                            headers={"Content-Type": "application/json"})
        assert r.status_code == 200, f"control PUT {path}: {r.status_code} {r.text}"
        return r.json()

    def clear_faults(self) -> None:
        r = self.client.delete(self.url + "/faults")
        assert r.status_code == 200, r.text

    def now_s(self) -> float:
        return float(self.get("/clock")["now_s"])


# ----------------------------------------------------------------------------- processes
def lamp_tables(scenario_file: Path,
                overrides: dict[str, dict[str, Any]] | None = None) -> str:
    """The station's ``[lamps]`` a lab writes by hand for its lamps (limits, compliance, ramp
    rate), from the scenario's rated values.  ``spherelab sim --station-out`` does not write
    one (reported), and without it no lamp but the certified standard can be lit."""
    doc = tomllib.loads(scenario_file.read_text(encoding="utf-8"))
    lines = ["", "# the lab's own lamp table (added by the e2e suite; see conftest.py)"]
    for name, lamp in doc["lamps"].items():
        kind = lamp["kind"]
        if kind == "standard":
            fields = {"kind": "standard",
                      "max_current_a": round(lamp["certified_current_a"] * 1.03, 4),
                      "compliance_voltage_v": round(lamp["certified_voltage_v"] * 1.25, 3),
                      "ramp_rate_a_per_s": 0.1}
        elif kind == "auxiliary":
            fields = {"kind": "auxiliary", "rated_current_a": lamp["certified_current_a"],
                      "max_current_a": round(lamp["certified_current_a"] * 1.05, 4),
                      "compliance_voltage_v": round(lamp["certified_voltage_v"] * 1.25, 3),
                      "ramp_rate_a_per_s": 0.1}
        elif kind == "dut":
            fields = {"kind": "dut", "rated_current_a": lamp["rated_current_a"],
                      "max_current_a": round(lamp["rated_current_a"] * 1.1, 4),
                      "compliance_voltage_v": round(min(lamp["rated_voltage_v"] * 1.3, 59.0), 3),
                      "ramp_rate_a_per_s": 0.05}
        elif kind == "external":
            channel = next(sup["channel"] for sup in doc.get("supplies", [])
                           if sup["feeds"] == name)
            fields = {"kind": "external", "rated_current_a": lamp["certified_current_a"],
                      "max_current_a": round(lamp["certified_current_a"] * 1.03, 4),
                      "compliance_voltage_v": round(lamp["certified_voltage_v"] * 1.25, 3),
                      "ramp_rate_a_per_s": 0.1, "channel": channel}
        else:
            continue
        fields.update((overrides or {}).get(name, {}))
        lines.append(f"\n[lamps.{name}]")
        for k, v in fields.items():
            lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


class LabDaemon:
    """``spherelab sim`` + ``spherelab serve`` in ``tmp``, each in its own session.

    ``db_url``/``state``: another database (a shared PostgreSQL) and state directory;
    ``station_table``: keys set in the station file's ``[station]`` (``id``, ``heartbeat_s``);
    ``calibrations``: ``spherelab sim --calibrations`` (``all``, or ``certificates``: only the
    records a lab receives from outside); ``serve=False``: the lab only — :meth:`spawn_serve`,
    :meth:`wait_serve`, then :meth:`make_tokens` start the daemon (several daemons at once)."""

    def __init__(self, tmp: Path, scenario: str = "default", time_scale: float = TIME_SCALE,
                 add_lamps: bool = True,
                 lamp_overrides: dict[str, dict[str, Any]] | None = None,
                 db_url: str | None = None, state: Path | None = None,
                 station_table: dict[str, Any] | None = None, serve: bool = True,
                 calibrations: str = "all") -> None:
        self.tmp = Path(tmp)
        self.calibrations = calibrations
        self.scenario = scenario
        self.time_scale = time_scale
        self.station = self.tmp / "station.toml"
        self.state = Path(state) if state is not None else self.tmp / "state"
        self.db_path = self.tmp / "spherelab.sqlite"
        self.db_url = db_url or f"sqlite:///{self.db_path}"
        self.port = free_port()
        self.sim: subprocess.Popen[bytes] | None = None
        self.serve: subprocess.Popen[bytes] | None = None
        self.serve_starts = 0
        self.lamp_overrides = dict(lamp_overrides or {})
        self.api = Api(f"http://127.0.0.1:{self.port}", None)
        try:
            self._start_sim()
            self.station_edits: list[str] = []
            if add_lamps:
                self._complete_station(lamp_overrides or {})
            if station_table:
                self.station_doc.setdefault("station", {}).update(station_table)
                self.station.write_text(tomli_w.dumps(self.station_doc), encoding="utf-8")
            self.tokens: dict[str, str] = {}
            if serve:
                self.make_tokens()
                self.start_serve()
        except BaseException:
            self.close()  # no process outlives a fixture that failed to start
            raise
        self.control = Control(self.station_doc["simulator"]["control"])

    def make_tokens(self) -> None:
        """A token of each role (``spherelab token create``) and the clients that use them."""
        self.tokens = {role: self.token(role) for role in ("viewer", "operator", "admin")}
        self.api = Api(f"http://127.0.0.1:{self.port}", self.tokens["operator"])
        self.admin = self.api.with_token(self.tokens["admin"])

    # --- processes ---------------------------------------------------------------------------
    def _start_sim(self) -> None:
        out = (self.tmp / "sim.out").open("wb")
        self.sim = subprocess.Popen(
            [str(SPHERELAB), "sim", "--scenario", self.scenario, "--time-scale",
             f"{self.time_scale:g}", "--station-out", str(self.station),
             "--calibrations", self.calibrations],
            stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        end = time.monotonic() + 60
        while time.monotonic() < end:
            if self.sim.poll() is not None:
                raise RuntimeError(f"spherelab sim exited: {(self.tmp / 'sim.out').read_text()}")
            if b"\nstation " in (self.tmp / "sim.out").read_bytes():
                break
            time.sleep(0.05)
        else:
            raise RuntimeError("spherelab sim wrote no station file within 60 s")
        self.station_doc = tomllib.loads(self.station.read_text(encoding="utf-8"))

    def _complete_station(self, overrides: dict[str, dict[str, Any]]) -> None:
        """What a lab does to the station file the simulator wrote before serving it: add a
        ``[lamps]`` table if there is none (``spherelab sim`` before ed6b063 wrote none) and
        apply this suite's settings (``overrides``); otherwise serve it as written."""
        if "lamps" not in self.station_doc:
            with self.station.open("a", encoding="utf-8") as f:
                f.write(lamp_tables(Path(self.station_doc["simulator"]["scenario_file"]),
                                    overrides))
            self.station_edits.append("appended [lamps]")
            self.station_doc = tomllib.loads(self.station.read_text(encoding="utf-8"))
            return
        doc = self.station_doc
        changed = False
        for name, lamp in doc["lamps"].items():
            for k, v in overrides.get(name, {}).items():
                lamp[k] = v
                self.station_edits.append(f"lamps.{name}.{k} = {v}")
                changed = True
        if changed:
            self.station.write_text(tomli_w.dumps(doc), encoding="utf-8")
            self.station_doc = tomllib.loads(self.station.read_text(encoding="utf-8"))

    def token(self, role: str) -> str:
        r = subprocess.run([str(SPHERELAB), "token", "create", "--role", role, "--name",
                            f"e2e-{role}", "--db", self.db_url, "--state-dir", str(self.state)],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return r.stdout.strip().splitlines()[0]

    def start_serve(self, env: dict[str, str] | None = None) -> None:
        self.spawn_serve(env)
        self.wait_serve()

    def spawn_serve(self, env: dict[str, str] | None = None) -> None:
        self.serve_starts += 1
        log = (self.tmp / f"serve.{self.serve_starts}.log").open("wb")
        self.serve = subprocess.Popen(
            [str(SPHERELAB), "serve", "--station", str(self.station), "--port", str(self.port),
             "--db", self.db_url, "--state-dir", str(self.state)],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            env={**os.environ, **env} if env else None)

    def wait_serve(self, timeout_s: float = 90.0) -> None:
        assert self.serve is not None
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.serve.poll() is not None:
                raise RuntimeError(f"spherelab serve exited {self.serve.returncode}: "
                                   f"{self.serve_log()[-3000:]}")
            with contextlib.suppress(httpx.HTTPError):
                r = httpx.get(f"http://127.0.0.1:{self.port}/api/v1/health", timeout=2)
                if r.status_code == 200 and r.json().get("status") == "ok":
                    return
            time.sleep(0.1)
        raise RuntimeError(f"spherelab serve did not answer /health within {timeout_s:g} s")

    def serve_log(self) -> str:
        return "".join(p.read_text(errors="replace")
                       for p in sorted(self.tmp.glob("serve.*.log")))

    def kill_serve(self) -> None:
        """kill -9: no shutdown code runs in the daemon."""
        assert self.serve is not None
        os.kill(self.serve.pid, signal.SIGKILL)
        self.serve.wait(30)

    def power_cut(self) -> None:
        """kill -9 of the daemon and the whole virtual lab at once (the instruments lose
        their state, as in a power cut of the rack)."""
        assert self.serve is not None and self.sim is not None
        os.kill(self.serve.pid, signal.SIGKILL)
        os.killpg(self.sim.pid, signal.SIGKILL)  # its own session: the lab and its servers
        self.serve.wait(30)
        self.sim.wait(30)

    def restart_sim(self) -> None:
        """Power back: ``spherelab sim`` again; its station file (new transports) is completed
        as at the start, and the daemon must be started after it."""
        self._start_sim()
        self._complete_station(self.lamp_overrides)
        self.control = Control(self.station_doc["simulator"]["control"])

    def stop_serve(self) -> None:
        if self.serve is not None and self.serve.poll() is None:
            self.serve.send_signal(signal.SIGTERM)
            try:
                self.serve.wait(60)
            except subprocess.TimeoutExpired:
                self.serve.kill()
                self.serve.wait(10)

    def close(self) -> None:
        # the daemon first (it ramps lamps down through the simulated supplies), then the lab
        self.stop_serve()
        if self.sim is not None and self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
            try:
                self.sim.wait(20)
            except subprocess.TimeoutExpired:
                self.sim.kill()
                self.sim.wait(10)
        self.api.close()

    # --- what lab software does --------------------------------------------------------------
    def calibration_files(self) -> dict[str, Path]:
        """Every record the simulator wrote beside the station file, by its station key
        (``srdf``, ``standard_lamps.std_1``, …)."""
        out = {}
        for key, value in self.station_doc.get("calibrations", {}).items():
            if isinstance(value, str):
                out[key] = Path(value)
            else:
                out.update({f"{key}.{k}": Path(v) for k, v in value.items()})
        return out

    def upload_calibrations(self) -> dict[str, dict[str, Any]]:
        """``POST /calibrations/{kind}`` for every record the scenario provides; returns what
        the daemon stored, by station key."""
        stored = {}
        for key, path in self.calibration_files().items():
            payload = json.loads(path.read_text(encoding="utf-8"))
            kind = RECORD_KINDS.get(payload.get("kind"), payload.get("kind"))
            body = {"name": f"{self.scenario}-{key.replace('.', '-')}",
                    "provenance": {"source": "spherelab sim calibration record",
                                   "file": path.name},
                    "valid_from": (dt.datetime.now(dt.UTC) - dt.timedelta(days=1)).isoformat(),
                    "payload": payload}
            stored[key] = self.admin.post(f"/calibrations/{kind}", body, expect=201)
        return stored

    def truth(self) -> dict[str, Any]:
        r = subprocess.run([str(SPHERELAB), "sim", "truth", "--scenario", self.scenario],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    def rated_power_w(self) -> dict[str, float]:
        """Electrical power of each DUT at its operating point: the scenario's rated current
        times the voltage the model's I–V curve gives there (V(I_rated) = rated_voltage_v)."""
        doc = tomllib.loads(Path(self.station_doc["simulator"]["scenario_file"])
                            .read_text(encoding="utf-8"))
        return {n: lamp["rated_current_a"] * lamp["rated_voltage_v"]
                for n, lamp in doc["lamps"].items() if lamp["kind"] == "dut"}


# ----------------------------------------------------------------------------- operator & SSE
class Operator:
    """A person at the sphere: when a run awaits the operator, mount what it asks for (the
    simulator's ``POST /mount``), then ``POST /runs/{id}/confirm``."""

    def __init__(self, lab: LabDaemon) -> None:
        self.lab = lab
        self.api = lab.api.with_token(lab.tokens["operator"])
        self.control = Control(lab.control.url)
        self.actions: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self.enabled = threading.Event()
        self.enabled.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="e2e-operator", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            if self.enabled.is_set():
                try:
                    self._answer()
                except (httpx.HTTPError, AssertionError) as exc:
                    self.errors.append(str(exc))
            self._stop.wait(0.03)

    def _answer(self) -> None:
        r = self.api.request("GET", "/runs", params={"state": "awaiting_operator"})
        if r.status_code != 200:
            return
        for run in r.json()["items"]:
            awaiting = run.get("awaiting") or {}
            done = self._act(awaiting)
            c = self.api.request("POST", f"/runs/{run['id']}/confirm", json=None)
            self.actions.append({"run": run["id"], "mount": awaiting.get("mount"), **done,
                                 "confirm": c.status_code})

    def _act(self, awaiting: dict[str, Any]) -> dict[str, Any]:
        """Do what the prompt asks before confirming: mount the object it names."""
        return {"mounted": self.control.post("/mount", {"object": awaiting.get("mount")})
                ["mounted"]}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.api.close()


class SseFollower:
    """``GET /events?run_id=…&since=0`` read in a thread: the run's events replayed from the
    first and then live, in order, until the run reaches a terminal state."""

    def __init__(self, api: Api, run_id: str | None = None, since: int = 0,
                 until_terminal: bool = True) -> None:
        self.api = api
        self.run_id = run_id
        self.since = since
        self.until_terminal = until_terminal
        self.events: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="e2e-sse", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        params: dict[str, Any] = {"since": self.since}
        if self.run_id:
            params["run_id"] = self.run_id
        headers = {"Authorization": f"Bearer {self.api.token}", "Accept": "text/event-stream"}
        try:
            with httpx.stream("GET", f"{self.api.base}/api/v1/events", params=params,
                              headers=headers, timeout=httpx.Timeout(30.0, read=None)) as r:
                if r.status_code != 200:
                    self.errors.append(f"events: {r.status_code}")
                    return
                data: list[str] = []
                for line in r.iter_lines():
                    if self._stop.is_set():
                        return
                    if line.startswith("data:"):
                        data.append(line[5:].strip())
                    elif line == "" and data:
                        ev = json.loads("\n".join(data))
                        data = []
                        self.events.append(ev)
                        if (self.until_terminal and ev["type"] == "run_state"
                                and ev["data"].get("to") in TERMINAL):
                            return
        except httpx.HTTPError as exc:  # the daemon went away (crash tests)
            self.errors.append(repr(exc))
        finally:
            self.done.set()

    def of_type(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["type"] == kind]

    def states(self) -> list[str]:
        return [e["data"]["to"] for e in self.of_type("run_state")]

    def wait(self, timeout_s: float) -> bool:
        return self.done.wait(timeout_s)

    def wait_for(self, pred: Any, timeout_s: float) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < end:
            while seen < len(self.events):
                ev = self.events[seen]
                seen += 1
                if pred(ev):
                    return ev
            if self.done.is_set() and seen >= len(self.events):
                break
            time.sleep(0.005)
        raise TimeoutError(f"no matching event within {timeout_s} s "
                           f"(saw {[e['type'] for e in self.events[-10:]]})")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


def wait_state(api: Api, run_id: str, states: tuple[str, ...] = TERMINAL,
               timeout_s: float = 300.0) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while True:
        run = api.get(f"/runs/{run_id}")
        if run["state"] in states:
            return run
        if time.monotonic() > end:
            raise TimeoutError(f"run {run_id} still {run['state']} at {run['step']} after "
                               f"{timeout_s} s")
        time.sleep(0.05)


def submit(api: Api, protocol: str, parameters: dict[str, Any]) -> str:
    r = api.post("/runs", {"protocol": protocol, "parameters": parameters}, expect=201)
    return str(r["id"])


def run_to_end(lab: LabDaemon, protocol: str, parameters: dict[str, Any],
               timeout_s: float = 300.0) -> tuple[dict[str, Any], SseFollower]:
    """Submit, follow the run on SSE, wait for a terminal state (the operator fixture answers
    prompts meanwhile)."""
    run_id = submit(lab.api, protocol, parameters)
    sse = SseFollower(lab.api, run_id)
    run = wait_state(lab.api, run_id, timeout_s=timeout_s)
    sse.wait(30)
    sse.close()
    return run, sse




_POSE = re.compile(r"checkerboard pose (\d+) of (\d+):.*?rvec \[([^\]]*)\] rad, "
                   r"tvec \[([^\]]*)\] m")


class CalibrationOperator(Operator):
    """An operator who also does what ``fisheye_calibration`` asks, at the virtual lab's control
    side: holds the checkerboard at the pose each prompt states (``PUT /camera_view``), puts it
    away, moves the camera onto the rotation stage before the flat-field source's opening and
    back (``PUT /stage``), places the reference photometer's head at the precision aperture and
    takes it away (``PUT /reference_head``); every other prompt is a mount, as
    :class:`Operator` does."""

    def __init__(self, lab: LabDaemon) -> None:
        self.prompts: list[str] = []
        super().__init__(lab)

    def _act(self, awaiting: dict[str, Any]) -> dict[str, Any]:
        prompt = str(awaiting.get("prompt") or "")
        self.prompts.append(prompt)
        # the absolute method's reference photometer head, in the precision aperture's plane
        # and away again (the simulator's PUT /reference_head)
        for start, placed in (("place the reference photometer head", True),
                              ("take the reference photometer head", False)):
            if prompt.startswith(start):
                return {"prompt": prompt,
                        **self.control.put("/reference_head", {"placed": placed})}
        pose = _POSE.search(prompt)
        if pose:
            rvec = [float(v) for v in pose.group(3).split(",")]
            tvec = [float(v) for v in pose.group(4).split(",")]
            self.control.put("/camera_view", {"scene": "checkerboard", "board_rvec": rvec,
                                              "board_tvec": tvec})
            done: dict[str, Any] = {"pose": int(pose.group(1))}
        elif prompt.startswith("put the target away"):
            self.control.put("/camera_view", None)
            done = {"camera_view": None}
        elif "camera on the rotation stage" in prompt:
            self.control.put("/stage", {"holds": "camera"})
            self.control.put("/camera_view", {"scene": "flat_scan"})
            done = {"stage": "camera"}
        elif prompt.startswith("put the camera back"):
            self.control.put("/stage", {"holds": "beam"})
            self.control.put("/camera_view", None)
            done = {"stage": "beam"}
        else:
            done = super()._act(awaiting)
        return {"prompt": prompt, **done}


def run_attended(lab: LabDaemon, operator: Operator, protocol: str,
                 parameters: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """Validate, submit and follow one run to its end while ``operator`` answers its prompts;
    an operator who cannot do what a prompt asks ends the wait at once.  Returns the run, its
    event stream, the validation report and the wall and lab seconds it took."""
    report = lab.api.post("/protocols/validate", {"protocol": protocol,
                                                   "parameters": parameters}, expect=200)
    assert report["valid"], (protocol, report["problems"])
    t0, lab_t0 = time.monotonic(), lab.control.now_s()
    run_id = submit(lab.api, protocol, parameters)
    sse = SseFollower(lab.api, run_id)
    end = time.monotonic() + timeout_s
    while True:
        run = lab.api.get(f"/runs/{run_id}")
        if run["state"] in TERMINAL or operator.errors:
            break
        assert time.monotonic() < end, f"{protocol} still {run['state']} at {run['step']}"
        time.sleep(0.1)
    assert not operator.errors, (protocol, operator.errors[-3:])
    sse.wait(30)
    sse.close()
    return {"id": run_id, "run": run, "sse": sse, "report": report,
            "wall_s": time.monotonic() - t0, "lab_s": lab.control.now_s() - lab_t0}
