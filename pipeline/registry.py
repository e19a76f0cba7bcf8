"""Operator kinds: a dataflow's ``kind`` names a factory.

A builtin kind maps to ``module:factory``; any other kind must itself be
``module:attr`` (a researcher's own operator). Modules are imported only when
a dataflow uses them, so an optional camera backend costs nothing otherwise.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from pipeline.core import Context, Core

Factory = Callable[[str, dict[str, Any], Context], Core]

BUILTIN: dict[str, str] = {
    "imu": "drivers.imu:make",
    "camera": "drivers.camera:make",
    "estimation": "operators.estimation:make",
    # the estimation's parts, to run on other machines (docs/contract.md §4)
    "accel-angle": "operators.accel_angle:make",
    "gyro-integrator": "operators.gyro_integrator:make",
    "kinect-angle": "operators.split:kinect_angle",
    "fusion": "operators.split:fusion",
    "recorder": "operators.recorder:make",
    "viewer": "operators.viewer:make",
    "view-relay": "operators.viewrelay:make",
    "forwarder": "operators.forwarder:make",
    "clock": "operators.clock:make",
}


def factory(kind: str) -> Factory:
    target = BUILTIN.get(kind, kind)
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        known = ", ".join(sorted(BUILTIN))
        raise ValueError(f"unknown operator kind {kind!r} (builtin: {known}; or module:attr)")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise ValueError(f"operator kind {kind!r}: cannot import {module_name} ({e})") from None
    make = getattr(module, attr, None)
    if not callable(make):
        raise ValueError(f"operator kind {kind!r}: {module_name} has no factory {attr!r}")
    return make  # type: ignore[no-any-return]
