"""A small zenoh program for the multi-host tests, run inside a namespace.

python tests/support/netns_agent.py sub CONFIG OUT KEYEXPR   # append "key seq" lines to OUT
python tests/support/netns_agent.py pub CONFIG RATE_HZ KEY [KEY ...]  # publish a counter
python tests/support/netns_agent.py open CONFIG             # exit 0 if a client opens, 3 if refused
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Any

import zenoh


def main(argv: list[str]) -> int:
    mode, config_file, *rest = argv
    config = zenoh.Config.from_file(config_file)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if mode == "open":
        try:
            session = zenoh.open(config)
        except zenoh.ZError as e:
            print(f"refused: {e}", flush=True)
            return 3
        session.close()  # type: ignore[no-untyped-call]
        return 0
    session = zenoh.open(config)
    print("ready", flush=True)
    if mode == "sub":
        out_path, keyexpr = rest
        out = open(out_path, "a", buffering=1)  # noqa: SIM115 - closed below

        def on_sample(sample: zenoh.Sample) -> None:
            out.write(f"{sample.key_expr} {sample.payload.to_bytes().decode()} {time.time_ns()}\n")

        sub: Any = session.declare_subscriber(keyexpr, on_sample)
        stop.wait()
        sub.undeclare()
        out.close()
    elif mode == "pub":
        rate, *keys = rest
        pubs: list[Any] = [
            session.declare_publisher(
                k,
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            for k in keys
        ]
        seq = 0
        while not stop.wait(1.0 / float(rate)):
            for p in pubs:
                p.put(str(seq).encode())
            seq += 1
    session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
