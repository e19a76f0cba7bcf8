"""Fixtures that some test modules share (tests/conftest.py holds everyone's).

A module takes one by naming it at its top level, ``rig = fixtures.rig``
(importing the name itself would read as unused to the linter).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import pytest
import zenoh

from tests.support.faults import LiveRig, Rig

R = TypeVar("R", bound=Rig)


def _running(kind: type[R]) -> Callable[[zenoh.Session, Path], Iterator[R]]:
    def fixture(session: zenoh.Session, tmp_path: Path) -> Iterator[R]:
        r = kind(session, tmp_path / "rec.mcap")
        try:
            yield r
        finally:
            r.close()

    return fixture


#: the fault rig on the test's isolated session, recording to rec.mcap
rig = pytest.fixture(_running(Rig), name="rig")
#: the same, its samples stamped on the wall clock
live_rig = pytest.fixture(_running(LiveRig), name="live_rig")
