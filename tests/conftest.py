"""Suite-wide settings and guards.

* Under CI (``CI`` set to anything but an empty/false value) the property tests run with a
  fresh random seed, printed in the pytest header so that a failure can be replayed with
  ``pytest --hypothesis-seed=N``; locally hypothesis explores freely and keeps its database.
* ``LABCTL_REQUIRE_ALL_TESTS`` (same truthiness) turns the skips of tests that need
  something of this machine (root for a tmpfs, libgphoto2's virtual camera) into failures:
  CI sets it, so those tests cannot silently stop running there. Such a test carries the
  marker ``environment(reason)`` (``reason`` ``None`` = available here) or asks the
  ``environment_unavailable`` fixture at run time. Tests for real hardware (a D7100, a
  C-867 on a port) keep plain skips: no CI machine has them.
* No test may leave threads behind, and libgphoto2 settings stay local.
"""

from __future__ import annotations

import os
import secrets
import threading
from collections.abc import Callable, Iterator
from typing import NoReturn

import pytest
from hypothesis import HealthCheck, settings

_FALSE = frozenset({"", "0", "false", "no", "off"})
REQUIRE_ALL_TESTS = "LABCTL_REQUIRE_ALL_TESTS"


def env_flag(name: str) -> bool:
    """Whether environment variable ``name`` is set to a true value.

    Unset, empty, ``0``, ``false``, ``no`` and ``off`` (any case, surrounding blanks ignored)
    are false; any other value is true (CI services set ``CI=true``, ``CI=1`` or a name).
    """
    return os.environ.get(name, "").strip().lower() not in _FALSE


# Hypothesis loads its own derandomised "ci" profile whenever CI is in the environment, even
# as CI=false; the profile is chosen here instead. Under CI: a fresh seed per run (so the
# property tests explore; see pytest_configure), each test's own budget of examples, no
# deadline on a loaded machine, the blob of a failing example printed for
# `@reproduce_failure`, and no example database (the seed is what replays a run).
settings.register_profile(
    "labctl-ci",
    settings.get_profile("default"),
    derandomize=False,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    # tryfirst: the seed must be in place before hypothesis' own plugin reads the option.
    if env_flag("CI"):
        settings.load_profile("labctl-ci")
        if config.getoption("hypothesis_seed", None) is None:
            config.option.hypothesis_seed = str(secrets.randbelow(2**32))
    else:
        settings.load_profile("default")
    config.addinivalue_line(
        "markers",
        "environment(reason): needs something of this machine; reason None = available. "
        f"Skipped otherwise, a failure when {REQUIRE_ALL_TESTS} is set.",
    )


def pytest_report_header(config: pytest.Config) -> list[str]:
    lines = []
    seed = config.getoption("hypothesis_seed", None)
    if seed is not None:
        lines.append(f"hypothesis seed: {seed} (replay: CI=1 pytest --hypothesis-seed={seed})")
    if env_flag(REQUIRE_ALL_TESTS):
        lines.append(f"{REQUIRE_ALL_TESTS}: environment skips are failures")
    return lines


def environment_unavailable(reason: str) -> NoReturn:
    """Skip the running test because this machine lacks ``reason``'s need, or fail it when
    ``LABCTL_REQUIRE_ALL_TESTS`` says this machine must run every test."""
    if env_flag(REQUIRE_ALL_TESTS):
        pytest.fail(f"{reason} ({REQUIRE_ALL_TESTS} is set: this test must run here)", False)
    pytest.skip(reason)


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("environment"):
        reason = mark.args[0] if mark.args else mark.kwargs.get("reason")
        if reason is not None:
            environment_unavailable(str(reason))


@pytest.fixture(name="environment_unavailable")
def _environment_unavailable() -> Callable[[str], NoReturn]:
    """:func:`environment_unavailable`, for fixtures that find out at run time."""
    return environment_unavailable


@pytest.fixture(autouse=True)
def _no_leaked_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    leaked: list[threading.Thread] = []
    for t in set(threading.enumerate()) - before:
        t.join(timeout=2.0)
        if t.is_alive():
            leaked.append(t)
    assert not leaked, f"test left threads running: {leaked}"


@pytest.fixture(autouse=True)
def _private_xdg(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    # libgphoto2 persists host-side camera settings under XDG_CONFIG_HOME.
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path_factory.mktemp("xdg")))


@pytest.fixture(autouse=True)
def _private_lock_dir(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Device ownership locks (labctl.ownership), never the machine's /run/lock.
    monkeypatch.setenv("LABCTL_LOCK_DIR", str(tmp_path_factory.mktemp("locks")))
