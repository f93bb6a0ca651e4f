"""Configuration shared by every test: what happens when a test's external dependency is missing.

A test that needs something outside Python (a PostgreSQL server, Aravis and its fake camera,
systemd's analysis tools) is marked ``@pytest.mark.requires(reason)``, where ``reason`` is
``None`` when the dependency is there and otherwise says what is missing and how to get it.  On
a workstation such a test is skipped with that reason.  With ``CI=true`` in the environment it
fails instead: a CI run must not pass without having run it.  Fixtures call the same rule
through the ``require_or_skip`` fixture.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest


def _in_ci() -> bool:
    return os.environ.get("CI") == "true"


def require_or_skip(reason: str | None) -> None:
    """Return when ``reason`` is ``None``; otherwise skip with it, or fail with it under CI=true."""
    if reason is None:
        return
    if _in_ci():
        pytest.fail(f"missing test dependency (CI=true, so this fails instead of skipping): "
                    f"{reason}", pytrace=False)
    pytest.skip(reason)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "requires(reason): reason is None when the test's external dependency is present, else "
        "what is missing; the test is then skipped, or fails when CI=true",
    )


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers(name="requires"):
        require_or_skip(mark.args[0] if mark.args else mark.kwargs["reason"])


@pytest.fixture(name="require_or_skip")
def _require_or_skip() -> Callable[[str | None], None]:
    """:func:`require_or_skip` for fixtures, which cannot import this module by name."""
    return require_or_skip


# ----------------------------------------------------------------------------- xdist scheduling
# scripts/test runs the suite on several workers with ``--dist loadgroup`` and this scheduler.
# A work unit is a test file (as ``--dist loadfile``: the file's module fixtures, the virtual lab
# of an e2e module among them, are set up once) unless its tests carry ``xdist_group`` marks: a
# long serial module marked in groups is spread over several workers, each group setting its
# module fixtures up for itself.
#
# The wall time is the busiest worker's.  xdist's own order (the units with the most tests
# first) puts the e2e modules, a few tests of minutes each, last, where they became the tail of
# the run on one or two workers while the others had finished.  This scheduler hands out the
# longest units first (the estimates below: measured seconds of each unit's tests, setup
# included; a unit not listed counts 0.5 s a test).  An estimate that goes stale costs wall
# time only, never a result.
UNIT_COST_S: dict[str, float] = {
    # seconds on a 2-core machine shared with other work (18 Dec 2026, 4 workers): only their
    # order and size against each other matter here
    "tests/e2e/test_faults.py": 880,
    "tests/sequencer/test_fisheye_calibration.py": 690,
    "tests/e2e/test_stations.py": 650,
    "tests/e2e/test_calibrations_rest.py": 450,
    "crash-a": 270, "crash-b": 270,  # tests/e2e/test_crash.py
    "realtime-shutdown-a": 250, "realtime-shutdown-b": 250,  # tests/e2e/test_realtime_shutdown.py
    "tests/e2e/test_overnight.py": 300,
    "tests/e2e/test_substitution.py": 270,
    "tests/e2e/test_absolute.py": 260,
    "tests/e2e/test_absolute_blank.py": 400,
    "tests/daemon/test_cli_serve.py": 250,
    "tests/protocols/test_uncertainty_coverage.py": 220,
    "tests/e2e/test_dead_lab_stop.py": 200,
    "tests/sequencer/test_fisheye_ks.py": 190,
    "tests/e2e/test_console.py": 170,
    "tests/e2e/test_hostile.py": 160,
    "tests/sequencer/test_provenance.py": 130,
    "tests/sequencer/test_srdf_scan.py": 120,
    "tests/sequencer/test_substitution.py": 110,
    "tests/sequencer/test_absolute.py": 100,
    "tests/simulators/test_sim_process.py": 95,
    "tests/sequencer/test_reports.py": 95,
    "tests/daemon/test_api.py": 80,
    "tests/sequencer/test_crash_resume.py": 65,
    "tests/unit/test_demo.py": 65,
    "tests/sequencer/test_result_fields.py": 60,
    "tests/photometry/test_fisheye.py": 60,
    "tests/sequencer/test_protocols_e2e.py": 55,
    "tests/daemon/test_storage.py": 45,
    "tests/hil/test_photometer_hil.py": 45,
    "tests/drivers/test_coverage_of_tables.py": 40,
    "tests/sequencer/test_control.py": 40,
    "tests/unit/test_cli.py": 35,
    "tests/sequencer/test_api_path.py": 35,
    "tests/camera/test_aravis.py": 35,
    "tests/sequencer/test_lamp_ceilings.py": 35,
    "tests/daemon/test_stations.py": 30,
    "tests/sequencer/test_relay_aux.py": 30,
    "tests/camera/test_fisheye_sim.py": 30,
    "tests/sequencer/test_spectral_throughput.py": 30,
    "tests/simulators/test_lab_dynamics.py": 25,
    "tests/usb/test_spectral_calibration.py": 25,
    "tests/simulators/test_radiosity.py": 20,
    "tests/sequencer/test_storage_failure.py": 20,
}


def unit_cost_s(unit: str, n_tests: int) -> float:
    return UNIT_COST_S.get(unit, 0.5 * n_tests)


@pytest.hookimpl(optionalhook=True, tryfirst=True)
def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object:
    if config.getvalue("dist") != "loadgroup":
        return None
    return _longest_first_scheduling()(config, log)


def _longest_first_scheduling() -> type:
    from xdist.scheduler import LoadGroupScheduling  # only ever called under xdist

    class LongestFirstScheduling(LoadGroupScheduling):  # type: ignore[misc]
        """``--dist loadgroup`` with a file as the unit of an unmarked test, the units handed
        out longest first, and a worker that is still busy with a long unit given a short one
        as its next (a worker must hold a next test to run its last one)."""

        def _split_scope(self, nodeid: str) -> str:
            scope = super()._split_scope(nodeid)
            return nodeid.split("::", 1)[0] if scope == nodeid else scope

        def schedule(self) -> None:
            assert self.collection_is_completed
            if self.collection is not None:  # a node added later: as xdist does
                super().schedule()
                return
            if not self._check_nodes_have_same_collection():
                self.log("**Different tests collected, aborting run**")
                return
            self.collection = list(next(iter(self.registered_collections.values())))
            if not self.collection:
                return
            units: dict[str, dict[str, bool]] = {}
            for nodeid in self.collection:
                units.setdefault(self._split_scope(nodeid), {})[nodeid] = False
            for unit, tests in sorted(units.items(),
                                      key=lambda kv: -unit_cost_s(kv[0], len(kv[1]))):
                self.workqueue[unit] = tests
            nodes = [n for n in self.nodes if n in self.registered_collections]
            for unused in nodes[len(self.workqueue):]:  # more workers than units
                del self.assigned_work[unused]
                unused.shutdown()
            nodes = nodes[:len(self.workqueue)]
            for node in nodes:
                self._assign_work_unit(node)
            for node in nodes:
                self._reschedule(node)
            if not self.workqueue:
                for node in self.nodes:
                    node.shutdown()

        def _remaining_s(self, node: object) -> float:
            left = 0.0
            for unit, tests in self.assigned_work.get(node, {}).items():
                pending = list(tests.values()).count(False)
                if pending:
                    left += unit_cost_s(unit, len(tests)) * pending / len(tests)
            return left

        def _reschedule(self, node: object) -> None:
            if (node.shutting_down or node not in self.registered_collections  # type: ignore[attr-defined]
                    or not self.workqueue or self._pending_of(self.assigned_work[node]) > 2):
                super()._reschedule(node)
                return
            # still busy for a while: a short unit now, the next long one when it is free
            last = self._remaining_s(node) > 10.0
            unit, tests = self.workqueue.popitem(last=last)
            self.workqueue[unit] = tests
            self.workqueue.move_to_end(unit, last=False)
            self._assign_work_unit(node)

    return LongestFirstScheduling
