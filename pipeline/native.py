"""The compiled hot loops: ``operators/_kernel.c`` (the filter, Eq. 3-6, the
gyro integral) and ``pipeline/_columns.c`` (the batch messages' checks).

Each is a second writing of Python code that stays beside it as the
reference: bit-identical results (tests/test_kernel.py runs both in
lockstep). ``JOINTFLOW_PURE_PYTHON=1`` runs the Python alone; a build of
jointflow without a C compiler is not supported (the install builds them).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

#: JOINTFLOW_PURE_PYTHON=1: the Python reference only
PURE_PYTHON = os.environ.get("JOINTFLOW_PURE_PYTHON", "") not in ("", "0")


def load(module: str) -> ModuleType | None:
    """The compiled ``module``, or None with JOINTFLOW_PURE_PYTHON."""
    return None if PURE_PYTHON else importlib.import_module(module)
