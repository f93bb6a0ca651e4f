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
