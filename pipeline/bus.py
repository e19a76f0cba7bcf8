"""Zenoh session configuration: the one place that builds a ``zenoh.Config``.

Shaped like zenoh-python's ``add_config_arguments`` / ``get_config_from_args``:
every ``jointflow`` command that touches the bus calls ``add_bus_arguments``
and ``config_from_args``. The default is an *isolated* session: no listen and
no connect endpoints, multicast scouting and gossip off. Nothing here ever
listens on all interfaces or scouts by multicast; a deployment that wants that
must say so in its own ``--zenoh-config`` file.

Reconnection: with ``--connect`` the session retries quickly (100 ms, backing
off to 500 ms) so that it is back within a second of its router. A ``client``
session cannot even open while its router is down, so hubs use ``peer`` mode
with the router as their only connect endpoint and gossip off (see
docs/deviations.md): same routing through the router and its access control,
but the hub's own pipeline starts and runs with the network gone.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh

BusMode = Literal["peer", "client", "router"]

RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}


@dataclass(frozen=True)
class BusOptions:
    """What a command line or a dataflow file says about the session."""

    mode: BusMode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def isolated(self) -> bool:
        return not (self.listen or self.connect or self.config_file)


def isolated_config() -> zenoh.Config:
    """An in-memory session that talks to nobody: for tests and the demo."""
    return build_config(BusOptions())


def build_config(opts: BusOptions) -> zenoh.Config:
    if opts.config_file is not None:
        path = Path(opts.config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config {path} does not exist")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            raise ValueError(f"zenoh config {path}: {e}") from None
    else:
        config = zenoh.Config()
        # Safe defaults first; a config file is taken as written.
        _insert(config, "scouting/multicast/enabled", False)
        _insert(config, "scouting/gossip/enabled", False)
        _insert(config, "scouting/delay", 0)  # nothing to scout: open 0.5 s sooner
        _insert(config, "listen/endpoints", [])
        _insert(config, "connect/endpoints", [])
    if opts.config_file is None or opts.mode != "peer":
        _insert(config, "mode", opts.mode)
    for endpoint in opts.listen:
        _check_endpoint(endpoint, listening=True)
    if opts.listen:
        _insert(config, "listen/endpoints", list(opts.listen))
    if opts.connect:
        _insert(config, "connect/endpoints", list(opts.connect))
        _insert(config, "connect/timeout_ms", -1)  # keep retrying in the background
        _insert(config, "connect/exit_on_failure", False)
        _insert(config, "connect/retry", RETRY)
    for key, value in opts.overrides.items():
        _insert(config, key, value)
    return config


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise ValueError(f"zenoh config {key}={value!r}: {e}") from None


def _check_endpoint(endpoint: str, *, listening: bool) -> None:
    proto, _, address = endpoint.partition("/")
    if not proto or not address:
        raise ValueError(f"endpoint {endpoint!r} is not PROTO/HOST:PORT (tcp/127.0.0.1:7447)")
    host = address.rsplit(":", 1)[0].strip("[]")
    if listening and _unspecified(host):
        raise ValueError(
            f"refusing to listen on all interfaces ({endpoint}); "
            "name the address, or put it in a --zenoh-config file on purpose"
        )


def _unspecified(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return host == ""


def open_session(opts: BusOptions | None = None) -> zenoh.Session:
    return zenoh.open(build_config(opts or BusOptions()))


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("bus (zenoh)")
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default="peer",
        help="zenoh mode (default: peer)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; never all interfaces)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="connect endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="zenoh JSON5 configuration for anything else (TLS, access control)",
    )


def options_from_args(args: argparse.Namespace) -> BusOptions:
    return BusOptions(
        mode=args.mode,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        config_file=args.zenoh_config,
    )
