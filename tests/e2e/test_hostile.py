"""Hostile input against the live daemon.

- schemathesis against the served OpenAPI, every operation (the event stream aside: it never
  ends), with an operator token and without one: no 5xx, no response that violates the
  schema (status code documented, content type, body schema).  Bounded: a few examples per
  operation.
- Malformed submission and station files, oversized uploads, path-like names: a clear 4xx
  (or a CLI error naming the problem), and nothing stored changes."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import hypothesis
import pytest
import schemathesis
from e2ekit import SPHERELAB, LabDaemon
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi import checks as oa_checks

MAX_EXAMPLES = 8


@schemathesis.serializer("application/gzip")
def _gzip_bytes(ctx: Any, value: Any) -> bytes:
    # POST /runs/import takes an archive: random bytes are what a hostile client sends
    return value if isinstance(value, bytes) else str(value).encode()
CALIBRATION_KINDS = ("srdf", "photometer_s_rel", "sphere_t_rel", "camera_intrinsics",
                     "flat_field", "lamp_certificate", "spectrometer_certificate")


def snapshot(lab: LabDaemon) -> dict[str, Any]:
    """What the daemon has stored, as seen through the API and on disk."""
    admin = lab.admin
    runs = admin.get("/runs", params={"limit": 1000})["items"]
    return {
        "runs": sorted((r["id"], r["protocol"]) for r in runs),
        "calibrations": {k: sorted((c["id"] or 0, c["payload_sha256"])  # station file: no id
                                   for c in admin.get(f"/calibrations/{k}"))
                         for k in CALIBRATION_KINDS},
        "lamps": sorted(lamp["name"] for lamp in admin.get("/lamps")),
        "files": sorted(str(p.relative_to(lab.state)) for p in lab.state.rglob("*")
                        if p.is_file() and "sqlite" not in p.name),
    }


@pytest.fixture(scope="module")
def schema(lab: LabDaemon) -> Any:
    return schemathesis.openapi.from_url(f"{lab.api.base}/openapi.json")


def _operations(schema: Any) -> list[Any]:
    ops = []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path.endswith("/events"):
            continue  # an endless stream; tested by the SSE tests
        ops.append(op)
    return ops


CHECKS = (oa_checks.status_code_conformance, oa_checks.content_type_conformance,
          oa_checks.response_schema_conformance)


@pytest.mark.parametrize("auth", ["operator", "anonymous"])
def test_schemathesis_no_5xx_no_schema_violation(lab: LabDaemon, schema: Any,
                                                 auth: str) -> None:
    headers = ({"Authorization": f"Bearer {lab.tokens['operator']}"}
               if auth == "operator" else {})
    failures: list[str] = []
    calls = {"n": 0}
    ops = _operations(schema)
    assert len(ops) >= 20, [o.path for o in ops]

    for op in ops:
        @given(case=op.as_strategy())
        @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck),
                  phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate])
        def one(case: Any) -> None:
            calls["n"] += 1
            response = case.call(base_url=lab.api.base, headers=headers, timeout=30)
            where = f"{case.method} {case.formatted_path} {case.query or ''}"
            if response.status_code >= 500:
                failures.append(f"{where}: {response.status_code} {response.text[:200]}")
                return
            try:
                case.validate_response(response, checks=CHECKS)
            except Exception as exc:  # schemathesis raises a group of check failures
                failures.append(f"{where}: {response.status_code}: {str(exc)[:300]}")

        one()
    print(f"\nschemathesis ({auth}): {len(ops)} operations, {calls['n']} calls, "
          f"{len(failures)} failure(s)")
    for f in failures[:20]:
        print("  ", f)
    assert not failures, failures[:10]


# integers beyond 64 bits are refused by the API (422), not passed to the database


def test_calibration_id_beyond_int64_is_4xx(lab: LabDaemon) -> None:
    r = lab.api.request("GET", "/calibrations/srdf/99999999999999999999999")
    assert r.status_code == 422, (r.status_code, r.text[:300])


def test_runs_offset_beyond_int64_is_4xx(lab: LabDaemon) -> None:
    r = lab.api.request("GET", "/runs", params={"offset": 2**63})
    assert r.status_code == 422, (r.status_code, r.text[:300])


# ----------------------------------------------------------------------------- files & uploads
@pytest.mark.parametrize(("path", "limit_bytes"), [
    ("/calibrations/photometer_s_rel", 64 * 2**20),  # ApiSettings.max_calibration_bytes
    ("/runs", 256 * 2**10),  # ApiSettings.max_body_bytes
])
def test_oversized_upload_is_413_and_stores_nothing(lab: LabDaemon, path: str,
                                                    limit_bytes: int) -> None:
    before = snapshot(lab)
    head = b'{"name":"huge","provenance":{"source":"e2e"},"valid_from":"2026-01-01T00:00:00Z",' \
           b'"protocol":"dark","parameters":{},"payload":{"pad":"'
    tail = b'"}}'
    body = head + b"x" * (limit_bytes + 1 - len(head) - len(tail)) + tail
    assert len(body) == limit_bytes + 1
    r = lab.admin.request("POST", path, content=body,
                          headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text[:300]
    problem = r.json()
    assert problem["status"] == 413 and str(limit_bytes) in problem["detail"]
    assert snapshot(lab) == before


def test_unphysical_s_rel_record_is_refused(lab: LabDaemon) -> None:
    before = snapshot(lab)
    n = 2000
    r = lab.admin.request("POST", "/calibrations/photometer_s_rel", json={
        "name": "unphysical", "provenance": {"source": "e2e"},
        "valid_from": "2026-01-01T00:00:00Z",
        "payload": {"wavelength_nm": [i * 1000.0 for i in range(n)], "s_rel": [0.5] * n}})
    assert r.status_code == 422, r.text[:300]
    assert snapshot(lab) == before


@pytest.mark.parametrize("name", ["../../etc/passwd", "a/b", "..", "x\\..\\y", "%2e%2e%2f",
                                  "name\x00nul", "/abs"])
def test_path_like_calibration_names_are_refused(lab: LabDaemon, name: str) -> None:
    before = snapshot(lab)
    payload = json.loads(lab.calibration_files()["photometer_s_rel"].read_text())
    r = lab.admin.request("POST", "/calibrations/photometer_s_rel",
                          json={"name": name, "provenance": {"source": "e2e"},
                                "valid_from": "2026-01-01T00:00:00Z", "payload": payload})
    assert r.status_code == 422, r.text[:300]
    assert "name" in r.text
    assert snapshot(lab) == before


@pytest.mark.parametrize("path", ["/devices/..%2F..%2Fetc%2Fpasswd", "/calibrations/..%2Fsrdf",
                                  "/calibrations/srdf/..%2F1", "/runs/..%2F..%2Fx",
                                  "/runs/..%2F..%2Fx/readings", "/devices/%00"])
def test_path_like_names_in_urls_are_4xx(lab: LabDaemon, path: str) -> None:
    before = snapshot(lab)
    r = lab.api.request("GET", path)
    assert 400 <= r.status_code < 500, (path, r.status_code, r.text[:300])
    assert snapshot(lab) == before


def test_invalid_calibration_record_is_422_naming_the_field(lab: LabDaemon) -> None:
    before = snapshot(lab)
    payload = json.loads(lab.calibration_files()["photometer_s_rel"].read_text())
    payload["s_rel"] = payload["s_rel"][:-5]  # no longer the wavelength grid's length
    r = lab.admin.request("POST", "/calibrations/photometer_s_rel",
                          json={"name": "short", "provenance": {"source": "e2e"},
                                "valid_from": "2026-01-01T00:00:00Z", "payload": payload})
    assert r.status_code == 422, r.text[:300]
    assert "s_rel" in r.text
    assert snapshot(lab) == before


@pytest.mark.parametrize(("body", "needle"), [
    ({"protocol": "no_such_protocol", "parameters": {}}, "no_such_protocol"),
    ({"protocol": "substitution", "parameters": {"standard_lamp": "std_1"}}, "duts"),
    ({"protocol": "substitution", "parameters": {"standard_lamp": "std_1", "duts": ["nope"]}},
     "nope"),
    ({"protocol": "dark", "parameters": {"readings_n": "many"}}, "readings_n"),
    ({"protocol": "dark", "parameters": {"bogus": 1}}, "bogus"),
    ({"protocol": "../dark", "parameters": {}}, "protocol"),
])
def test_malformed_submissions_are_422_and_store_nothing(lab: LabDaemon, body: dict[str, Any],
                                                          needle: str) -> None:
    before = snapshot(lab)
    r = lab.api.request("POST", "/runs", json=body)
    assert r.status_code == 422, r.text[:300]
    assert needle in r.text, r.text[:500]
    assert snapshot(lab) == before


@pytest.mark.parametrize(("text", "needle"), [
    ("protocol = \"dark\"\n[parameters\nreadings_n = 3\n", "TOML"),
    ("[parameters]\nreadings_n = 3\n", "protocol"),
    ("protocol = \"no_such_protocol\"\n", "no_such_protocol"),
])
def test_malformed_submission_files_via_cli(lab: LabDaemon, tmp_path: Path, text: str,
                                            needle: str) -> None:
    before = snapshot(lab)
    f = tmp_path / "submission.toml"
    f.write_text(text, encoding="utf-8")
    r = subprocess.run([str(SPHERELAB), "submit", str(f), "--url", lab.api.base, "--token",
                        lab.tokens["operator"]], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert needle in (r.stderr + r.stdout), r.stderr + r.stdout
    assert snapshot(lab) == before


@pytest.mark.parametrize(("text", "needle"), [
    ("[instruments.photometer\n", "line"),
    ("[clock]\ntime_scale = -1\nepoch_unix = 0\n", "time_scale"),
    ("[instruments.photometer]\ndriver = \"keithley6485\"\ntransport = \"ftp://x\"\n",
     "transport"),
    ("[lamps.std_1]\nkind = \"plasma\"\n", "kind"),
    ("[calibrations]\nsrdf = \"/nonexistent/srdf.json\"\n", "srdf"),
])
def test_malformed_station_files_are_refused_line_by_line(lab: LabDaemon, tmp_path: Path,
                                                          text: str, needle: str) -> None:
    before = snapshot(lab)
    station = tmp_path / "station.toml"
    station.write_text(text, encoding="utf-8")
    check = subprocess.run([str(SPHERELAB), "check-config", "--station", str(station)],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 1, check.stdout + check.stderr
    assert needle in check.stdout, check.stdout
    serve = subprocess.run([str(SPHERELAB), "serve", "--station", str(station), "--port", "9",
                            "--db", lab.db_url, "--state-dir", str(lab.state)],
                           capture_output=True, text=True, timeout=60)
    assert serve.returncode == 2, serve.stderr[-500:]
    assert needle in serve.stderr
    assert snapshot(lab) == before
