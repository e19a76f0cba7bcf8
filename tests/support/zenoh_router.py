"""A zenoh session from a configuration file, as a process of its own (tests).

    python tests/support/zenoh_router.py CONFIG.json5

Mostly the clinic router (``mode: "router"``), also a hub's session when a test
looks at what a process listens on. Prints ``ready ZID`` on stdout once the
session is open (its listeners are bound), then runs until SIGTERM or SIGINT.
The shipped router configuration runs the same way under ``zenohd -c`` or
``jointflow up`` with a machine whose bus mode is ``router``.
"""

from __future__ import annotations

import signal
import sys
import threading

import zenoh


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    config = zenoh.Config.from_file(argv[0])
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(config)
    print(f"ready {session.zid()}", flush=True)
    stop.wait()
    session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
