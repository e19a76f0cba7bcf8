"""Shared fixtures: isolated zenoh sessions, hypothesis profiles, data paths."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import HealthCheck, settings

from pipeline.bus import isolated_config
from tests.support import REPO, SHARED_DATA

# Hypothesis: "ci" (the default run), "fast" (make test-fast) and "thorough"
# (>= 10 000 cases a target):
#   JOINTFLOW_HYPOTHESIS=thorough .venv/bin/pytest tests -k fuzz
settings.register_profile(
    "ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "fast", max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "thorough", max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck)
)
settings.load_profile(os.environ.get("JOINTFLOW_HYPOTHESIS", "ci"))


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    """An isolated in-memory zenoh session (no endpoints, no scouting)."""
    s = zenoh.open(isolated_config())
    yield s
    s.close()


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(
            f"the public recordings are not here ({SHARED_DATA}): set JOINTFLOW_DATA "
            "(docs/datasets.md says where to download them)"
        )
    return SHARED_DATA


@pytest.fixture(scope="session")
def checker(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """tests/mcapcheck built once: an MCAP reader that is not jointflow's code
    (tests/test_mcap_check.py); skipped without Go."""
    go = shutil.which("go")
    if go is None:
        pytest.skip("Go is not installed (needed for the independent MCAP check)")
    binary = tmp_path_factory.mktemp("mcapcheck") / "mcapcheck"
    built = subprocess.run(
        [go, "build", "-o", str(binary), "."],
        cwd=REPO / "tests" / "mcapcheck",
        capture_output=True,
        text=True,
        timeout=600,
    )
    if built.returncode != 0:
        pytest.skip(
            f"could not build tests/mcapcheck (Go modules unreachable?): {built.stderr[-300:]}"
        )
    return binary


# -- tiers ---------------------------------------------------------------------------------
# Every test is in one tier, found from what its module touches, so that a new
# test module needs no table entry (README, "Tests"):
#   unit   pure functions and cores on signals and files (no zenoh, no processes)
#   bus    operators on isolated in-memory zenoh sessions
#   procs  real subprocesses: routers, drivers, the CLI, over 127.0.0.1
#   netns  network namespaces (root)
# ``pytest -m "unit or bus" -m "not slow"`` (make test-fast) is the fast tier.
TIERS = ("unit", "bus", "procs", "netns")
_PROCS = (
    "subprocess",
    "Popen",
    "sys.executable",
    "tests.support.zenoh_router",
    "tests.support.zenoh_deploy",
)
_BUS = ("zenoh.open", "isolated_config", "pipeline.adapter", "pipeline.bus", "zenoh.Session")
_tier_of_file: dict[str, str] = {}


def tier_of(path: Path) -> str:
    """The tier of a test module, from its source: the heaviest thing it uses."""
    key = str(path)
    if key not in _tier_of_file:
        text = path.read_text(encoding="utf-8")
        if "netns" in path.name or "pytest.mark.netns" in text:
            tier = "netns"
        elif any(s in text for s in _PROCS):
            tier = "procs"
        elif any(s in text for s in _BUS):
            tier = "bus"
        else:
            tier = "unit"
        _tier_of_file[key] = tier
    return _tier_of_file[key]


#: fixtures that put a test in a heavier tier than its module's source says
_FIXTURE_TIER = {"session": "bus", "checker": "procs"}


#: modules whose scenarios kill routers and bound how long the data stops: on
#: two workers they run one after another (one xdist group), never beside each
#: other, where each starved the other's processes (a 107 ms stop against 50)
SERIAL_OUTAGES = {"test_faults_router", "test_forwarder_deploy", "test_netns_deploy"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = Path(str(item.fspath)).stem
        # make test's --dist loadgroup: a module's tests on one worker (its
        # fixtures made once), the outage scenarios all on one
        item.add_marker(pytest.mark.xdist_group("outages" if module in SERIAL_OUTAGES else module))
        tier = tier_of(Path(str(item.fspath)))
        for name in getattr(item, "fixturenames", ()):
            by_fixture = _FIXTURE_TIER.get(name, "unit")
            if TIERS.index(by_fixture) > TIERS.index(tier):
                tier = by_fixture
        item.add_marker(getattr(pytest.mark, tier))
