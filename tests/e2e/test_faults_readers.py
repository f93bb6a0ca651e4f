"""The fault matrix (``faultmatrix.py`` says what each case injects and checks) for
the instruments a result is read from: photometer, spectroradiometer, fisheye camera.
On a virtual lab of its own, so that the matrix's three modules run side by side."""

from __future__ import annotations

from typing import Any

import pytest
from e2ekit import LabDaemon, Operator
from faultmatrix import baseline, baseline_dut, cases, fault_table, run_case

# the matrix's module-scoped fixtures, used here by name
__all__ = ["baseline", "baseline_dut", "fault_table"]


INSTRUMENTS = ("photometer", "spectroradiometer", "fisheye")


@pytest.mark.parametrize(("instrument", "kind"), cases(INSTRUMENTS))
def test_fault(lab: LabDaemon, operator: Operator, truth_default: dict[str, Any],
               fault_table: list[dict[str, Any]], request: pytest.FixtureRequest,
               instrument: str, kind: str) -> None:
    run_case(lab, truth_default, fault_table, request, instrument, kind)
