"""Benchmarks of the MCAP commands (issue 6, Done when; issue 9 items 4-5).

``python -m apps.bench.mcap process [--seconds 600] [--batch-ms 10]``: a
simulated squat session (drivers/sim) with 4 units at 1 kHz (thigh, shank and
foot of the right leg, and a left thigh unit that mirrors the right one as a
``thigh_left_incl`` joint), camera at 30 Hz and truth; the IMU samples and the
truth in batches of ``--batch-ms`` (ImuBatch on ``imu/{unit}/batch``,
JointAngleBatch on ``truth/{joint}/batch``, as drivers with ``batch_ms``
publish them; ``--batch-ms 0``: one message per sample, the recording of
before). Then, in the same run, ``process_file`` (the estimation operator) and
``bare_pass`` (read the same file with the mcap library and write as many
messages, no estimation). Prints messages/s and IMU samples/s, the ratio of
the two passes, and the real-time factor.

``python -m apps.bench.mcap record [--units 16 --rate 1000 --seconds 60]
[--batch-ms 10]``: a real ``jointflow record`` process listening on
127.0.0.1, fed by this process at ``units`` × ``rate`` samples/s in real time
over TCP, in ImuBatch of ``--batch-ms`` (0: ImuSample per sample); then the
recording's own statistics and a count of every sample sent against every
sample in the file (a batch counts its samples). Also the recorder's write
path alone (its core, no bus) against the mcap library writing the same
messages directly.

Both are bounded in time and clean up what they started.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from pipeline import keys
from pipeline.mcap_io import McapSink, read_info, stats_from_metadata
from pipeline.messages import ImuBatch, ImuSample, TimesColumn, encode, sample_count

REPO = Path(__file__).resolve().parents[1]
JOINTFLOW = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]


# -- process --------------------------------------------------------------------------


def sim_recording(path: Path, *, seconds: float, seed: int = 1, batch_ms: float = 0.0) -> Path:
    """Write the simulated recording and its SESSION.toml; returns the latter.
    ``batch_ms`` > 0: IMU samples and truth in batches of that much sample
    time (drivers/sim ``Simulation.messages``), else one message per sample."""
    from drivers.sim import simulate
    from drivers.sim.model import ImuErrors
    from pipeline import session as session_mod
    from pipeline.session import Joint, Unit

    sim = simulate(
        "squat",
        seed,
        seconds,
        imu_errors=ImuErrors(rate_hz=(1000.0, 1000.0)),
        site="clinic-a",
        subject="bench",
    )
    s = sim.session
    units = dict(s.units)
    units["thigh_left"] = Unit(segment="thigh_left")
    joints = dict(s.joints)
    joints["thigh_left_incl"] = Joint(kind="inclination", distal="thigh_left")
    s = msgspec.structs.replace(s, units=units, joints=joints)
    cfg = path.with_suffix(".toml")
    cfg.write_text(session_mod.dumps(s))
    left_key = keys.imu(s.site, s.subject, "thigh_left")
    if batch_ms > 0:
        left_key = keys.batch(left_key)
    events: list[tuple[int, str, bytes]] = []
    for arrival, key, msg in sim.messages(batch_ms, truth=True):
        events.append((arrival, key, encode(msg)))
        if isinstance(msg, ImuSample | ImuBatch) and msg.unit == "thigh_right":
            left = msgspec.structs.replace(msg, unit="thigh_left")
            events.append((arrival + 1, left_key, encode(left)))
    events.sort(key=lambda e: e[0])
    with McapSink(path) as sink:
        for arrival, key, payload in events:
            sink.write(key, payload, arrival)
    return cfg


class _Span(msgspec.Struct):
    ts_ns: TimesColumn = b""


_span = msgspec.json.Decoder(_Span)


def count_samples(path: Path, kind: str = "imu") -> tuple[int, int]:
    """(messages, samples) of one kind of key in a recording: a batch message
    (``{key}/batch``) counts its samples, every other message one."""
    from pipeline.mcap_io import iter_messages

    messages = samples = 0
    for m in iter_messages(path, topics=lambda t: f"/{kind}/" in t):
        messages += 1
        samples += sample_count(_span.decode(m.data).ts_ns) if m.topic.endswith("/batch") else 1
    return messages, samples


def bench_process(
    *, seconds: float = 600.0, batch_ms: float = 10.0, tmp: Path | None = None
) -> dict[str, Any]:
    from apps.process import bare_pass, process_file

    with tempfile.TemporaryDirectory(prefix="jf-bench-process-") as d:
        work = tmp or Path(d)
        rec = work / "input.mcap"
        t0 = time.perf_counter()
        cfg = sim_recording(rec, seconds=seconds, batch_ms=batch_ms)
        made = time.perf_counter() - t0
        imu_messages, imu = count_samples(rec, "imu")
        st = process_file(rec, cfg, work / "out.mcap")
        bare_lib = bare_pass(rec, work / "bare.mcap", work / "out.mcap", reader="library")
        bare_fast = bare_pass(rec, work / "bare-fast.mcap", work / "out.mcap", reader="fast")
        out = {
            "batch_ms": batch_ms,
            "recording_s": round(st.recording_s, 1),
            "input_messages": st.input_messages,
            "imu_messages": imu_messages,
            "imu_samples": imu,
            "imu_samples_s": round(imu / st.seconds),
            "output_messages": st.output_messages,
            "process_s": round(st.seconds, 2),
            "bare_library_s": round(bare_lib, 2),
            "bare_fast_reader_s": round(bare_fast, 2),
            "process_msgs_s": round(st.samples_per_s),
            "bare_library_msgs_s": round(st.input_messages / bare_lib),
            "bare_fast_reader_msgs_s": round(st.input_messages / bare_fast),
            "process_ratio": round(bare_lib / st.seconds, 3),
            "process_ratio_vs_fast_reader": round(bare_fast / st.seconds, 3),
            "process_realtime_factor": round(st.realtime_factor, 1),
            "bad": dict(st.bad),
            "accuracy": st.accuracy,
            "simulate_and_write_s": round(made, 1),
        }
    return out


# -- record ---------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench_record(
    *,
    units: int = 16,
    rate_hz: float = 1000.0,
    seconds: float = 60.0,
    batch_ms: float = 10.0,
    tmp: Path | None = None,
) -> dict[str, Any]:
    from pipeline.bus import BusOptions, build_config

    with tempfile.TemporaryDirectory(prefix="jf-bench-record-") as d:
        work = tmp or Path(d)
        out = work / "load.mcap"
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        errlog = open(work / "record.log", "w+b")  # noqa: SIM115
        child = subprocess.Popen(
            [
                *JOINTFLOW,
                "record",
                "-o",
                str(out),
                "--listen",
                endpoint,
                "--duration",
                str(seconds + 120),
                "jf/**",
            ],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=errlog,
        )
        session = zenoh.open(build_config(BusOptions(connect=(endpoint,))))
        names = [f"u{i:02d}" for i in range(units)]
        sent = 0
        late_max = 0.0
        try:
            alive = keys.alive("local", "recorder", "recorder")
            deadline = time.monotonic() + 20
            while not list(session.liveliness().get(alive, timeout=0.5)):
                if time.monotonic() > deadline or child.poll() is not None:
                    raise RuntimeError("the recorder did not come up")
            # per message: one sample, or the samples of batch_ms (ImuBatch)
            per = max(1, int(rate_hz * batch_ms / 1000.0)) if batch_ms > 0 else 1
            pubs = [
                session.declare_publisher(
                    keys.batch(keys.imu("clinic-a", "load", u))
                    if batch_ms > 0
                    else keys.imu("clinic-a", "load", u),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                for u in names
            ]
            n = int(seconds * rate_hz)
            t0_ns = time.time_ns()
            began = time.monotonic()
            acc, gyr = (0.1, 9.8, 0.2), (0.01, 0.0, -0.02)
            for seq in range(0, n, per):
                k = min(per, n - seq)
                due = began + (seq + k - 1) / rate_hz  # when its last sample is taken
                lag = time.monotonic() - due
                if lag < 0:
                    time.sleep(-lag)
                else:
                    late_max = max(late_max, lag)
                ts = [t0_ns + int(i * 1e9 / rate_hz) for i in range(seq, seq + k)]
                for u, pub in zip(names, pubs, strict=True):
                    if batch_ms > 0:
                        pub.put(encode(ImuBatch.of(seq, u, ts, [acc] * k, [gyr] * k)))
                    else:
                        pub.put(encode(ImuSample(ts[0], seq, u, acc, gyr)))
                sent += units * k
            publish_s = time.monotonic() - began
            time.sleep(0.5)
            child.send_signal(signal.SIGINT)
            child.wait(120)
            for pub in pubs:
                pub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            session.close()  # type: ignore[no-untyped-call]
        info = read_info(out)
        stats = stats_from_metadata(info.metadata["jointflow.statistics"])
        imu = {k: s for k, s in stats.items() if "/imu/" in k}
        messages, recorded = count_samples(out, "imu")
        errlog.seek(0)
        tail = errlog.read().decode(errors="replace").strip().splitlines()[-3:]
        errlog.close()
        core = recorder_write_rate(units=units, samples=20_000)
        return {
            "units": units,
            "rate_hz": rate_hz,
            "seconds": seconds,
            "batch_ms": batch_ms,
            "sent": sent,
            "recorded": recorded,
            "recorded_messages": messages,
            "lost": sent - recorded,
            "stats_missed": sum(s.missed for s in imu.values()),
            "stats_invalid": sum(s.invalid for s in imu.values()),
            "publish_s": round(publish_s, 2),
            "publisher_late_max_ms": round(late_max * 1e3, 1),
            "file_mb": round(out.stat().st_size / 1e6, 1),
            "recorder_exit": child.returncode,
            "recorder_said": tail,
            **core,
        }


def recorder_write_rate(*, units: int = 16, samples: int = 20_000) -> dict[str, Any]:
    """The recorder core's step (validate, seq statistics, write) against the
    mcap library's writer taking the same payloads directly (no bus in either)."""
    from mcap.writer import CompressionType, Writer

    from operators.recorder import Recorder
    from pipeline.mcap_io import CHUNK_SIZE

    payloads = [
        (
            keys.imu("clinic-a", "load", f"u{i % units:02d}"),
            encode(
                ImuSample(
                    10**18 + i * 62_500,
                    i // units,
                    f"u{i % units:02d}",
                    (0.1, 9.8, 0.2),
                    (0.01, 0.0, -0.02),
                )
            ),
        )
        for i in range(samples)
    ]
    with tempfile.TemporaryDirectory(prefix="jf-bench-write-") as d:
        core = Recorder("rec", out=Path(d) / "core.mcap", query_calibration=False)
        core.open()
        t = time.perf_counter()
        for i, (k, p) in enumerate(payloads):
            core.step(k, p, 10**18 + i * 62_500)
        core.close()
        core_s = time.perf_counter() - t
        t = time.perf_counter()
        with open(Path(d) / "direct.mcap", "wb") as f:
            w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            w.start()
            sid = w.register_schema("ImuSample", "jsonschema", b"{}")
            chans: dict[str, int] = {}
            for i, (k, p) in enumerate(payloads):
                c = chans.get(k)
                if c is None:
                    c = chans[k] = w.register_channel(k, "json", sid)
                w.add_message(c, 10**18 + i * 62_500, p, 10**18 + i * 62_500)
            w.finish()  # type: ignore[no-untyped-call]
        direct_s = time.perf_counter() - t
    return {
        "recorder_core_msgs_s": round(samples / core_s),
        "direct_write_msgs_s": round(samples / direct_s),
        "record_write_ratio": round(direct_s / core_s, 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m apps.bench.mcap")
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("process")
    p.add_argument("--seconds", type=float, default=600.0)
    r = sub.add_parser("record")
    r.add_argument("--units", type=int, default=16)
    r.add_argument("--rate", type=float, default=1000.0)
    r.add_argument("--seconds", type=float, default=60.0)
    for q in (p, r):
        q.add_argument(
            "--batch-ms",
            type=float,
            default=10.0,
            help="IMU (and truth) in batches of this many ms (default 10; 0: one per sample)",
        )
    args = parser.parse_args(argv)
    if not 0.0 <= args.batch_ms <= 1000.0:
        parser.error(f"--batch-ms {args.batch_ms}: must be in 0..1000")
    if args.what == "process":
        result = bench_process(seconds=args.seconds, batch_ms=args.batch_ms)
    else:
        result = bench_record(
            units=args.units, rate_hz=args.rate, seconds=args.seconds, batch_ms=args.batch_ms
        )
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
