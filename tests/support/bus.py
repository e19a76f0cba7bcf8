"""A recorder on its own thread on the test's session, and a publisher that
loses nothing (reliable, blocking), for tests through the bus."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import zenoh

from operators.recorder import Recorder, record


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


class Running:
    """A recorder on its own thread, on the test's session."""

    def __init__(self, session: zenoh.Session, out: Path, *exprs: str) -> None:
        self.core = Recorder("rec", out=out, keyexprs=exprs or ("jf/**",), query_calibration=False)
        self.stop = threading.Event()
        ready = threading.Event()
        self.stats: dict[str, Any] = {}
        self.thread = threading.Thread(
            target=lambda: self.stats.update(
                record(self.core, session, stop=self.stop, ready=ready, install_signals=False)
            )
        )
        self.thread.start()
        assert ready.wait(5)

    def finish(self) -> dict[str, Any]:
        self.stop.set()
        self.thread.join(30)
        assert not self.thread.is_alive()
        return self.stats
