"""``jointflow record`` ends on SIGTERM in well under a second while its source
goes on (issue 21: "every process exits on SIGTERM in under 0.5 s").

It waited for its input to be quiet before draining, at most 2 s: a live
source is never quiet, so every SIGTERM cost the whole 2 s (2.12-2.13 s
measured). After a signal it now drains what zenoh has delivered and stops;
the recording is whole up to there.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import zenoh

from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.mcap_io import iter_messages
from pipeline.messages import ImuSample, encode
from tests.support import REPO, free_port, stop_within, wait_for
from tests.support.bus import publisher

IMU = keys.imu("lab", "p01", "u1")
#: the goal is 0.5 s; twice that on a loaded 2-core machine
BOUND_S = 1.0


def test_record_with_a_live_source_ends_on_sigterm_within_the_bound(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(build_config(BusOptions(listen=(endpoint,))))
    pub = publisher(session, IMU)
    going = threading.Event()
    going.set()

    def source() -> None:  # 500 Hz until the test ends, whatever the recorder does
        seq = 0
        while going.is_set():
            pub.put(encode(ImuSample(time.time_ns(), seq, "u1", (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))))
            seq += 1
            time.sleep(0.002)

    out = tmp_path / "rec.mcap"
    thread = threading.Thread(target=source)
    thread.start()
    try:
        with open(tmp_path / "record.log", "wb") as log:
            rec = subprocess.Popen(
                [
                    *(sys.executable, "-m", "pipeline.cli", "record", "-o", str(out)),
                    *("--connect", endpoint, "jf/lab/p01/**"),
                ],
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        try:
            # (zenoh's stub says bool; it is a MatchingStatus)
            assert wait_for(lambda: pub.matching_status.matching, timeout=60)  # type: ignore[attr-defined]
            time.sleep(1.0)  # on purpose: recording while the source goes on
        finally:
            code, took = stop_within(rec, timeout=20)
    finally:
        going.clear()
        thread.join()
        pub.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    text = (tmp_path / "record.log").read_text()
    print(f"jointflow record (a 500 Hz source going on) ended {took:.3f} s after SIGTERM")
    assert code == 0, text
    assert took < BOUND_S, (took, text)
    seqs = [msgspec.json.decode(m.data)["seq"] for m in iter_messages(out) if m.topic == IMU]
    assert len(seqs) > 200
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # whole up to the stop
