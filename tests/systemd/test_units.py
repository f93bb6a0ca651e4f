"""The unit files, sysusers, tmpfiles and udev rules a lab PC installs.

``systemd-analyze verify`` exits 0 even when it warns, so any output at all is a failure.  The
ExecStart binary must exist for verify; the units name the install prefix /opt/spherelab, so
the test rewrites that prefix to this checkout's virtual environment in a temporary copy.
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).resolve().parents[2] / "systemd"
PREFIX = "/opt/spherelab/.venv/bin/spherelab"
UNITS = ["spherelab.service", "spherelab-sim.service"]

needs_systemd = pytest.mark.requires(
    None if shutil.which("systemd-analyze") else "no systemd-analyze (Debian package: systemd)"
)


def _units_in(tmp_path: Path) -> list[Path]:
    spherelab = Path(sys.executable).with_name("spherelab")
    assert spherelab.exists()
    out = []
    for name in UNITS:
        text = (SYSTEMD / name).read_text()
        assert PREFIX in text
        p = tmp_path / name
        p.write_text(text.replace(PREFIX, str(spherelab)))
        out.append(p)
    return out


@needs_systemd
def test_systemd_analyze_verify_is_silent(tmp_path: Path) -> None:
    units = _units_in(tmp_path)
    r = subprocess.run(
        ["systemd-analyze", "verify", *map(str, units)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r.stdout + r.stderr


@needs_systemd
def test_verify_would_catch_a_mistake(tmp_path: Path) -> None:
    # the check above can fail: a typo in a directive produces output
    unit = _units_in(tmp_path)[0]
    unit.write_text(unit.read_text().replace("ProtectHome=yes", "ProtectHome=yes\nProtectHom=1"))
    r = subprocess.run(
        ["systemd-analyze", "verify", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert "ProtectHom" in r.stdout + r.stderr


def _service(name: str) -> dict[str, list[str]]:
    cp = configparser.RawConfigParser(strict=False, delimiters=("=",), comment_prefixes=("#",))
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    values: dict[str, list[str]] = {}
    section = None
    for line in (SYSTEMD / name).read_text().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        elif "=" in line and not line.startswith("#") and section == "Service":
            k, _, v = line.partition("=")
            values.setdefault(k, []).append(v)
    return values


def test_daemon_unit_has_the_required_properties() -> None:
    s = _service("spherelab.service")
    one = {k: v[-1] for k, v in s.items()}
    assert one["Type"] == "notify" and one["Restart"] == "on-failure"
    assert int(one["WatchdogSec"]) > 0
    assert one["User"] == "spherelab"
    assert set(one["SupplementaryGroups"].split()) == {"dialout", "video", "plugdev"}
    assert one["StateDirectory"] == "spherelab"
    for k, v in {
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "DevicePolicy": "closed",
    }.items():
        assert one[k] == v, k
    assert set(one["RestrictAddressFamilies"].split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_NETLINK",
    }
    assert one["CapabilityBoundingSet"] == ""
    allowed = {v.split()[0] for v in s["DeviceAllow"]}
    assert {"char-ttyUSB", "char-usb_device", "char-hidraw", "char-video4linux"} <= allowed
    assert "serve --station" in one["ExecStart"]
    assert "PrivateDevices" not in s  # it would hide the instruments


def test_sim_unit_is_loopback_only() -> None:
    one = {k: v[-1] for k, v in _service("spherelab-sim.service").items()}
    assert "sim --scenario" in one["ExecStart"] and "--station-out" in one["ExecStart"]
    assert one["IPAddressDeny"] == "any" and one["IPAddressAllow"] == "localhost"
    assert one["RuntimeDirectory"] == "spherelab-sim"
    assert one["RemoveIPC"] == "yes" and one["UMask"] == "0077"


def _seconds(value: str) -> float:
    units = {"": 1, "s": 1, "min": 60, "m": 60, "h": 3600, "ms": 1e-3}
    total = 0.0
    for num, unit in re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", value):
        total += float(num) * units[unit]
    return total


def test_daemon_unit_gives_the_lamp_ramp_time_and_is_hardened() -> None:
    s = _service("spherelab.service")
    one = {k: v[-1] for k, v in s.items()}
    # start-up reconciliation and the stop both ramp lamps down; the daemon extends the
    # timeouts with EXTEND_TIMEOUT_USEC while it ramps, these cover the rest
    assert _seconds(one["TimeoutStartSec"]) >= 120
    # the shipped value covers the default virtual lab's worst stop (every channel lit at its
    # highest allowed current), computed as check-config computes it for a lab's own station
    from spherelab.daemon.lamp_limits import shutdown_ramp_budget
    from spherelab.simulators.lab import VirtualLab
    from spherelab.simulators.process import station_lamps

    budget = shutdown_ramp_budget(station_lamps(VirtualLab.from_scenario("default")))
    assert _seconds(one["TimeoutStopSec"]) >= budget["timeout_stop_s"]
    assert one["NotifyAccess"] == "main"  # EXTEND_TIMEOUT_USEC comes from the main process
    filters = s["SystemCallFilter"]
    assert filters[0] == "@system-service"
    assert "~@privileged @resources" in filters
    # of @resources only what the real-time sampling needs is allowed again (decision 0019)
    assert filters[filters.index("~@privileged @resources") + 1:] == ["sched_setscheduler"]
    for k, v in {"PrivateMounts": "yes", "ProcSubset": "pid", "IPAddressDeny": "any",
                 "IPAddressAllow": "localhost"}.items():
        assert one[k] == v, k
    assert one["MemoryMax"] and int(one["TasksMax"]) >= 64 and int(one["LimitNOFILE"]) >= 1024
    text = (SYSTEMD / "spherelab.service").read_text()
    assert "#   IPAddressAllow=" in text  # how a lab allows its instrument subnet


@pytest.mark.requires(None if shutil.which("systemd-sysusers") else "no systemd-sysusers (systemd)")
def test_sysusers_and_tmpfiles_apply_to_a_root(tmp_path: Path) -> None:
    (tmp_path / "etc").mkdir()
    for f in ("passwd", "group"):
        shutil.copy(f"/etc/{f}", tmp_path / "etc" / f)
    r = subprocess.run(
        ["systemd-sysusers", f"--root={tmp_path}", str(SYSTEMD / "spherelab.sysusers.conf")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text()
    assert re.search(r"^spherelab:x:\d+:\d+:", passwd, re.M)
    group = (tmp_path / "etc" / "group").read_text()
    for g in ("dialout", "video", "plugdev"):
        line = next(x for x in group.splitlines() if x.startswith(g + ":"))
        assert "spherelab" in line.split(":")[3].split(","), line
    r = subprocess.run(
        [
            "systemd-tmpfiles",
            f"--root={tmp_path}",
            "--create",
            str(SYSTEMD / "spherelab.tmpfiles.conf"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and r.stderr == "", r.stderr
    etc = tmp_path / "etc" / "spherelab"
    assert etc.is_dir() and oct(etc.stat().st_mode & 0o777) == "0o750"


RULE_KEY = re.compile(
    r"^(SUBSYSTEM|ATTRS?\{[a-zA-Z_]+\}|ENV\{[A-Z_]+\}|SYMLINK|GROUP|MODE)"
    r'(==|\+=|=)"([^"]*)"$'
)


def test_udev_rules_are_well_formed() -> None:
    rules = [
        ln
        for ln in (SYSTEMD / "60-spherelab.rules").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    names = set()
    for rule in rules:
        pairs = [p.strip() for p in rule.split(", ")]
        parsed = [RULE_KEY.match(p) for p in pairs]
        assert all(parsed), (rule, [p for p, m in zip(pairs, parsed, strict=True) if not m])
        kv = {m.group(1): (m.group(2), m.group(3)) for m in parsed if m}
        assert kv["SYMLINK"][0] == "+=" and kv["SYMLINK"][1].startswith("spherelab/")
        assert kv["MODE"] == ("=", "0660")
        subsystem = kv["SUBSYSTEM"][1]
        expected_group = {
            "tty": "dialout",
            "usb": "plugdev",
            "hidraw": "plugdev",
            "video4linux": "video",
        }[subsystem]
        assert kv["GROUP"] == ("=", expected_group), rule
        names.add(kv["SYMLINK"][1])
    assert {
        "spherelab/photometer",
        "spherelab/supply_std",
        "spherelab/supply_aux",
        "spherelab/spectroradiometer",
        "spherelab/relay",
        "spherelab/camera",
    } <= names


@needs_systemd
def test_check_config_writes_a_stop_timeout_dropin_systemd_accepts(tmp_path: Path) -> None:
    """``spherelab check-config --systemd-dropin`` sets TimeoutStopSec from the station's
    [lamps]: per channel the slowest ramp of its lamps, summed, plus the overheads; the drop-in
    beside the unit passes ``systemd-analyze verify`` silently and overrides the unit's value."""
    from spherelab.daemon.lamp_limits import PER_CHANNEL_OVERHEAD_S, STOP_OVERHEAD_S

    station = tmp_path / "station.toml"
    station.write_text(
        "[instruments.photometer]\ndriver = \"keithley6485\"\n"
        "transport = \"serial:///dev/pts/5?baud=9600\"\n"
        "[lamps.std]\nkind = \"standard\"\nmax_current_a = 6.0\nramp_rate_a_per_s = 0.02\n"
        "channel = \"s1\"\ncompliance_voltage_v = 30.0\n"
        "[lamps.led_a]\nkind = \"dut\"\nmax_current_a = 0.5\nramp_rate_a_per_s = 0.05\n"
        "channel = \"s2\"\ncompliance_voltage_v = 30.0\n"
        "[lamps.led_b]\nkind = \"dut\"\nmax_current_a = 1.0\nramp_rate_a_per_s = 0.05\n"
        "channel = \"s2\"\ncompliance_voltage_v = 30.0\n"
    )
    unit = _units_in(tmp_path)[0]
    dropin = tmp_path / "spherelab.service.d" / "stop-timeout.conf"
    spherelab = Path(sys.executable).with_name("spherelab")
    r = subprocess.run([str(spherelab), "check-config", "--station", str(station),
                        "--systemd-dropin", str(dropin)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    # 6 A at 0.02 A/s = 300 s on s1; s2's slowest is led_b, 1 A at 0.05 A/s = 20 s
    expected = 300 + 20 + 2 * PER_CHANNEL_OVERHEAD_S + STOP_OVERHEAD_S
    want = int(-(-expected // 10) * 10)
    assert f"TimeoutStopSec >= {want}" in r.stdout
    assert f"TimeoutStopSec={want}" in dropin.read_text().splitlines()
    v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert v.returncode == 0 and v.stdout == "" and v.stderr == "", v.stdout + v.stderr
    # systemd really reads it: a typo in the drop-in is reported against the unit
    dropin.write_text(dropin.read_text().replace("TimeoutStopSec=", "TimeoutStopSe="))
    v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert "TimeoutStopSe" in v.stdout + v.stderr


def test_daemon_unit_allows_bounded_real_time_sampling() -> None:
    """Decision 0019: the sequencer's sampling runs SCHED_FIFO at [station] realtime_priority
    (default 10) as the unprivileged spherelab user, so the unit grants that priority and
    bounds a runaway; RestrictRealtime=yes would refuse it."""
    from spherelab.daemon.config import DEFAULT_REALTIME_PRIORITY

    s = _service("spherelab.service")
    one = {k: v[-1] for k, v in s.items()}
    assert "RestrictRealtime" not in s
    assert int(one["LimitRTPRIO"]) >= DEFAULT_REALTIME_PRIORITY
    soft, _, hard = one["LimitRTTIME"].partition(":")
    assert 0 < _seconds(soft) < _seconds(hard) <= 5.0  # SIGXCPU first, SIGKILL later
    assert one["CapabilityBoundingSet"] == ""  # the rlimit, not CAP_SYS_NICE


# What `systemd-analyze security --offline` finds open in the daemon's unit, each with its
# reason; anything else opening up fails the test below.  RestrictRealtime= and the
# @resources filter (sched_setscheduler) are open for the real-time sampling (decision 0019):
# exposure 1.4 before it, 1.6 with it.
EXPOSED = {
    "SystemCallFilter=~@resources",  # sched_setscheduler: the sampling thread's policy
    "RestrictRealtime=",  # SCHED_FIFO within LimitRTPRIO=
    "RootDirectory=/RootImage=",
    "SupplementaryGroups=",  # dialout, video, plugdev: the instruments
    "PrivateDevices=",  # it would hide the instruments
    "MemoryDenyWriteExecute=",  # ctypes/cffi callbacks
    "RestrictAddressFamilies=~AF_NETLINK",  # libusb/hidapi hotplug
    "RestrictAddressFamilies=~AF_UNIX",
    "RestrictAddressFamilies=~AF_(INET|INET6)",  # the API, Modbus TCP, GigE cameras
    "PrivateNetwork=",
    "PrivateUsers=",  # it unmaps the device groups
    "DeviceAllow=",
    "IPAddressDeny=",  # localhost allowed
    "UMask=",  # 0027: the spherelab group reads the state
}
EXPOSURE = 1.6


@needs_systemd
def test_daemon_unit_exposure_is_what_it_was_but_for_real_time(tmp_path: Path) -> None:
    unit = _units_in(tmp_path)[0]
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    out = r.stdout + r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out)
    assert m, out
    exposed = {line.split()[1] for line in out.splitlines() if line.startswith("✗")}
    assert exposed == EXPOSED, (sorted(exposed - EXPOSED), sorted(EXPOSED - exposed))
    assert float(m.group(1)) <= EXPOSURE, out
