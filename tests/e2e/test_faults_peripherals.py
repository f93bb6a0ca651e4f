"""The fault matrix (``faultmatrix.py`` says what each case injects and checks) for
the relay board (interlocks and the shutter) and the climate sensor.
On a virtual lab of its own, so that the matrix's three modules run side by side."""

from faultmatrix import baseline, baseline_dut, fault_table, matrix_test

# the matrix's module-scoped fixtures, used by the test by name
__all__ = ["baseline", "baseline_dut", "fault_table", "test_fault"]

test_fault = matrix_test(("relay", "climate"))
