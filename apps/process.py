"""``jointflow process FILE.mcap --config SESSION.toml -o OUT.mcap``: the
estimation, offline, over a recording (docs/contract.md §5).

No network: the estimation core built from SESSION.toml (the same
``operators.estimation`` core the live pipeline runs) is driven directly.
Every input message is fed to ``step`` in log-time order (as it arrived live,
late camera frames included), decoded and checked as the adapter does (its
type, ``monotonic``); each output is written with the log time of the input
that produced it and publish time = its ``t_ns``. ``tick`` runs on log time
(every ``tick_period_s`` of recording), never on the wall clock; the core's
state directory is a fresh empty one, so no calibration store of a previous
run leaks in. Outputs: the core's ``angle/``, ``calib/`` and ``diag/`` keys,
plus ``diag/{operator}`` OperatorDiag every second of log time, like the
adapter's.

Deterministic: the same input and configuration give the same bytes. The
output's metadata holds only fixed things (software version, the
configuration text, the input's name and counts), never a wall-clock time.

With ``truth/{joint}`` topics in the input, a short accuracy summary (RMSE,
max error, bias per joint and source, in degrees) is printed and stored in
the output's ``jointflow.accuracy`` record.

Batches (docs/deviations.md item 9) go through the same path: an ImuBatch
input is stepped as one message (the core answers it with JointAngleBatch and
FilterDiagBatch outputs on ``/batch`` keys, written like any output; a joint's
rows of consecutive batches answered together, ``BATCH_OUT_S`` at a time:
docs/deviations.md item 17), and the accuracy summary takes the samples of
``truth/{joint}/batch`` and of the JointAngleBatch outputs column by column,
so a recording of batches gives the summary its per-sample recording gives.
``ProcessStats.input_samples`` counts the samples of the batches it decodes
(inputs stepped, truth).

For benchmarks: ``process_file(...)`` returns ``ProcessStats``;
``bare_pass(...)`` is the I/O limit (read the same file with the mcap library
and write what ``process`` wrote, no estimation).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from array import array
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh
from mcap.writer import CompressionType, Writer
from msgspec import Struct

import pipeline
from pipeline import keys
from pipeline.core import Context, Core, Input, Presence, Skip
from pipeline.mcap_io import (
    CHUNK_SIZE,
    LogMessage,
    McapSink,
    iter_messages,
    iter_messages_library,
    read_info,
)
from pipeline.messages import (
    BATCH_OF,
    JointAngle,
    JointAngleBatch,
    OperatorDiag,
    decoder,
    encode,
    extend_packed,
)

DIAG_PERIOD_NS = 1_000_000_000
#: seconds of samples in each batch output (a joint's rows of several ImuBatch
#: in one message per stream: fewer messages to build, encode and write)
BATCH_OUT_S = 1.0
CoreFactory = Callable[[Context], Core]


class _T(Struct):
    t_ns: int


_t_decoder = msgspec.json.Decoder(_T)


@dataclass
class ProcessStats:
    input_messages: int = 0
    #: input messages counted in samples: a batch decoded (stepped, or truth)
    #: counts its samples, every other message one
    input_samples: int = 0
    stepped: int = 0
    output_messages: int = 0
    bad: Counter[str] = field(default_factory=Counter)
    seconds: float = 0.0
    recording_s: float = 0.0
    accuracy: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        return (self.input_samples or self.input_messages) / self.seconds if self.seconds else 0.0

    @property
    def realtime_factor(self) -> float:
        return self.recording_s / self.seconds if self.seconds else 0.0


def estimation_factory(config: str | Path) -> tuple[CoreFactory, str, str]:
    """The estimation core of a SESSION.toml: ``(factory, site, subject)``."""
    from pipeline import session as session_mod
    from pipeline.registry import factory

    s = session_mod.load(config)
    make = factory("estimation")

    def build(ctx: Context) -> Core:
        # no calibration store; batch outputs of BATCH_OUT_S each
        return make("estimation", {"persist": False, "batch_out_s": BATCH_OUT_S}, ctx)

    return build, s.site, s.subject


class _Route:
    __slots__ = ("batch", "decoder", "input", "last_t")

    def __init__(self, inp: Input | None) -> None:
        self.input = inp
        msg_type: type[Struct] | None = None
        if inp is not None and inp.kind == "liveliness":
            msg_type = Presence
        if inp is not None and inp.msg_type is not None:
            msg_type = inp.msg_type
        self.decoder = None if msg_type is None else decoder(msg_type).decode
        self.batch = msg_type in BATCH_OF
        self.last_t: int | None = None


def _routes(core: Core) -> Callable[[str], _Route]:
    # samples, and liveliness as the recorder wrote it (Presence on alive/ keys);
    # queries need a network: there are none offline
    inputs = [i for i in core.inputs() if i.kind in ("sample", "liveliness")]
    exprs = [(zenoh.KeyExpr(i.keyexpr), i) for i in inputs]
    cache: dict[str, _Route] = {}

    def route(topic: str) -> _Route:
        r = cache.get(topic)
        if r is None:
            match = None
            try:
                k = zenoh.KeyExpr(topic)
                match = next((i for e, i in exprs if e.includes(k)), None)
            except zenoh.ZError:
                pass
            r = cache[topic] = _Route(match)
        return r

    return route


def process_file(
    input_path: str | Path,
    config: str | Path,
    output_path: str | Path,
    *,
    factory: CoreFactory | None = None,
    site: str | None = None,
    subject: str | None = None,
    copy_inputs: bool = False,
    progress: Any = None,
    name: str = "estimation",
    config_label: str | None = None,
) -> ProcessStats:
    """Run the estimation core over ``input_path``; write ``output_path``.

    ``factory`` builds the core from a Context (default: the estimation
    operator of ``config``); tests pass their own. ``config_label`` is what the
    output's metadata names as the configuration's path (default ``config``).
    Nothing is written when no message of the input is an input of the core
    (``NothingToProcess``, saying what the file holds).
    """
    config = Path(config)
    if factory is None:
        factory, s_site, s_subject = estimation_factory(config)
        site, subject = site or s_site, subject or s_subject
    site, subject = site or "offline", subject or "offline"
    info = read_info(input_path)
    stats = ProcessStats(recording_s=max(0, info.end_ns - info.start_ns) / 1e9)
    metadata = {
        "jointflow": {
            "software_version": pipeline.__version__,
            "writer": "jointflow process",
            "input": Path(input_path).name,
            "input_messages": str(info.message_count),
        },
        "jointflow.session": {"path": config_label or str(config), "text": config.read_text()},
    }
    diag_key = keys.diag(site, subject, name)
    truth: dict[str, Series] = {}
    #: truth topic -> whether it carries batches
    truth_topics = {
        c.topic: c.topic.endswith("/batch") for c in info.channels.values() if "/truth/" in c.topic
    }
    has_truth = bool(truth_topics)
    estimates: dict[tuple[str, str], Series] = {}
    span = max(1, info.end_ns - info.start_ns)
    began = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="jointflow-process-") as state_dir:
        ctx = Context(
            site=site,
            subject=subject,
            session_file=str(config),
            base_dir=str(config.parent),
            state_dir=state_dir,
        )
        core = factory(ctx)
        route = _routes(core)
        if not any(route(c.topic).input is not None for c in info.channels.values()):
            raise NothingToProcess(_nothing_to_process(input_path, core, site, subject, info))
        tick_ns = int(core.tick_period_s * 1e9) if core.tick_period_s else None
        sink = McapSink(output_path, metadata=metadata, validate=False)
        write = sink.write
        add_message = sink.channel(diag_key)[0].add_message
        bad = stats.bad
        n_in = n_out = stepped = extra = 0  # extra: samples of batches beyond one each
        next_tick: int | None = None
        next_diag: int | None = None
        log_ns = info.start_ns
        published = 0

        #: per output key: its channel, and the series of its angles kept for
        #: the accuracy summary (None: not an angle, or no truth to compare)
        outs: dict[str, tuple[int, Series | None]] = {}

        def out_channel(key: str, msg: Struct | bytes) -> tuple[int, Series | None]:
            series = None
            if has_truth and type(msg) in (JointAngle, JointAngleBatch):
                a: Any = msg
                series = estimates.setdefault((a.joint, a.source), _series())
            outs[key] = (sink.channel(key)[1], series)
            return outs[key]

        def emit(outputs: Iterable[tuple[str, Struct | bytes]], at_ns: int) -> int:
            n = 0
            for out_key, out_msg in outputs:
                ch = outs.get(out_key) or out_channel(out_key, out_msg)
                a: Any = out_msg
                if type(a) is bytes:
                    payload = a
                    t_ns = _t_decoder.decode(payload).t_ns
                else:
                    payload = encode(a)
                    t_ns = a.t_ns
                    series = ch[1]
                    if series is not None:
                        if type(a) is JointAngleBatch:  # a batch: its samples
                            extend_packed(series[0], a.ts_ns_le)
                            extend_packed(series[1], a.angle_rad_le)
                        else:
                            series[0].append(t_ns)
                            series[1].append(a.angle_rad)
                add_message(ch[0], at_ns, payload, t_ns)
                n += 1
            return n

        for m in iter_messages(input_path):
            log_ns = m.log_ns
            n_in += 1
            if tick_ns is not None:
                if next_tick is None:
                    next_tick = log_ns + tick_ns
                while log_ns >= next_tick:
                    published += emit(_guard(core.tick, bad, next_tick), next_tick)
                    next_tick += tick_ns
            if next_diag is None:
                next_diag = log_ns + DIAG_PERIOD_NS
            elif log_ns >= next_diag:
                _write_diag(
                    write, diag_key, name, next_diag, info.start_ns, n_in - 1, published, bad, core
                )
                n_out += 1
                while next_diag <= log_ns:
                    next_diag += DIAG_PERIOD_NS
            if copy_inputs:
                write(m.topic, m.data, log_ns, m.publish_ns)
                n_out += 1
            if has_truth and m.topic in truth_topics:
                extra += _collect_truth(truth, m, truth_topics[m.topic])
            r = route(m.topic)
            inp = r.input
            if inp is None:
                continue
            if r.decoder is None:
                msg: Any = m.data
            else:
                try:
                    msg = r.decoder(m.data)
                except msgspec.DecodeError as e:
                    bad[_reason(e)] += 1
                    continue
                if r.batch:
                    extra += (len(msg.ts_ns_le) >> 3) - 1  # its samples (len(), in short)
                if inp.monotonic:
                    last = r.last_t
                    if last is not None and msg.t_ns <= last:
                        bad["duplicate time" if msg.t_ns == last else "time went backwards"] += 1
                        continue
                    r.last_t = msg.t_ns
            stepped += 1
            try:
                outputs = core.step(m.topic, msg, log_ns)
                if outputs:  # most batches answer nothing yet (BATCH_OUT_S)
                    published += emit(outputs, log_ns)
            except Skip as s:
                bad[s.reason] += 1
            if progress is not None and (n_in & 4095) == 0:
                progress.update((log_ns - info.start_ns) / span, f"{n_in} msgs")
        published += emit(_guard(core.close, bad), log_ns)
        _write_diag(write, diag_key, name, log_ns, info.start_ns, n_in, published, bad, core)
        n_out += published + 1
        stats.accuracy = accuracy(truth, estimates)
        if stats.accuracy:
            sink.add_metadata(
                "jointflow.accuracy",
                {k: msgspec.json.encode(v).decode() for k, v in sorted(stats.accuracy.items())},
            )
        sink.close()
    stats.input_messages, stats.stepped, stats.output_messages = n_in, stepped, n_out
    stats.input_samples = n_in + extra
    stats.seconds = time.perf_counter() - began
    if progress is not None:
        progress.done(f"{n_in} msgs")
    return stats


class NothingToProcess(ValueError):
    """No message of the recording is an input of the core."""


def _nothing_to_process(path: str | Path, core: Core, site: str, subject: str, info: Any) -> str:
    from pipeline.cli import holds

    wants = ", ".join(sorted({i.keyexpr for i in core.inputs() if i.kind == "sample"}))
    return (
        f"{path}: nothing in it is an input of the estimation for {site}/{subject} "
        f"(it takes {wants}); the file holds {holds(c.topic for c in info.channels.values())}. "
        "Give --config the session of the subject recorded, or leave --config out to use "
        "the session recorded in the file"
    )


def _guard(call: Callable[..., Iterable[Any]], bad: Counter[str], *args: Any) -> list[Any]:
    try:
        return list(call(*args))
    except Skip as s:
        bad[s.reason] += 1
        return []


def _reason(e: msgspec.DecodeError) -> str:
    from pipeline.adapter import classify

    return classify(e)


def _write_diag(
    write: Callable[[str, bytes, int, int], None],
    key: str,
    name: str,
    t_ns: int,
    start_ns: int,
    received: int,
    published: int,
    bad: Counter[str],
    core: Core,
) -> None:
    allbad = Counter(bad)
    allbad.update(core.rejected)
    diag = OperatorDiag(
        t_ns=t_ns,
        operator=name,
        received=received,
        published=published,
        bad=dict(sorted(allbad.items())),
        uptime_s=round((t_ns - start_ns) / 1e9, 3),
        notes=dict(sorted(core.notes().items())),
    )
    write(key, encode(diag), t_ns, t_ns)


#: a stream's times (ns) and angles (rad), packed (8 bytes a value, none a
#: Python object kept), until the end for the accuracy summary
Series = tuple["array[int]", "array[float]"]


def _series() -> Series:
    return array("q"), array("d")


def _collect_truth(truth: dict[str, Series], m: LogMessage, batch: bool = False) -> int:
    """Add a ``truth/{joint}`` message (``truth/{joint}/batch`` when ``batch``)
    to the truth series; returns its samples beyond one (0 if it does not decode)."""
    try:
        a = decoder(JointAngleBatch if batch else JointAngle).decode(m.data)
    except msgspec.DecodeError:
        return 0
    series = truth.get(a.joint)
    if series is None:
        series = truth[a.joint] = _series()
    if type(a) is JointAngleBatch:
        extend_packed(series[0], a.ts_ns_le)
        extend_packed(series[1], a.angle_rad_le)
        return len(a) - 1
    assert type(a) is JointAngle
    series[0].append(a.t_ns)
    series[1].append(a.angle_rad)
    return 0


def accuracy(
    truth: dict[str, Series], estimates: dict[tuple[str, str], Series]
) -> dict[str, dict[str, float]]:
    """Per ``joint/source``: RMSE, max |error| and mean error in degrees, and
    the number of estimates compared, against truth interpolated at their t_ns."""
    out: dict[str, dict[str, float]] = {}
    for (joint, source), (t, a) in sorted(estimates.items()):
        if joint not in truth or source == "truth" or not t or not truth[joint][0]:
            continue
        t_int = np.asarray(truth[joint][0], dtype=np.int64)
        t0 = int(t_int.min())  # times from the first: float64 keeps them exact to the ns
        tt = (t_int - t0).astype(np.float64)
        ta = np.asarray(truth[joint][1], dtype=np.float64)
        order = np.argsort(tt, kind="stable")
        tt, ta = tt[order], ta[order]
        te = (np.asarray(t, dtype=np.int64) - t0).astype(np.float64)
        inside = (te >= tt[0]) & (te <= tt[-1])
        if not inside.any():
            continue
        err = np.degrees(np.asarray(a, dtype=np.float64)[inside] - np.interp(te[inside], tt, ta))
        out[f"{joint}/{source}"] = {
            "rmse_deg": round(float(np.sqrt(np.mean(err**2))), 4),
            "max_abs_deg": round(float(np.max(np.abs(err))), 4),
            "bias_deg": round(float(np.mean(err)), 4),
            "n": float(int(inside.sum())),
        }
    return out


def format_accuracy(acc: dict[str, dict[str, float]]) -> str:
    lines = ["accuracy against truth/ (degrees):"]
    lines.append(f"  {'joint/source':32s} {'RMSE':>8s} {'max':>8s} {'bias':>8s} {'n':>8s}")
    for k, v in acc.items():
        lines.append(
            f"  {k:32s} {v['rmse_deg']:8.3f} {v['max_abs_deg']:8.3f} {v['bias_deg']:8.3f} "
            f"{int(v['n']):8d}"
        )
    return "\n".join(lines)


# -- the I/O limit, for benchmarks ------------------------------------------------


def bare_pass(
    input_path: str | Path,
    output_path: str | Path,
    outputs: int | str | Path,
    *,
    reader: str = "library",
) -> float:
    """Seconds to read ``input_path`` in log-time order and write ``outputs``
    with the mcap library's writer, spread evenly over the input, on a few
    channels, with the same chunk size as ``process`` and zstd at the
    library's level (3; ``process`` writes level 1); no decoding, no
    estimation. ``outputs``: ``process``'s output file, whose payloads are
    written (read before the clock starts: the bytes ``process`` wrote, in as
    many messages), or a number of messages, each an input payload.

    ``reader="library"`` reads with the mcap library's reader (the baseline of
    issue 9); ``"fast"`` with jointflow's chunk reader (the one ``process`` uses).
    """
    if isinstance(outputs, int):
        payloads: list[bytes] | None = None
        count = outputs
    else:
        payloads = [m.data for m in iter_messages(outputs)]
        count = len(payloads)
    began = time.perf_counter()
    messages = (
        iter_messages_library(input_path) if reader == "library" else iter_messages(input_path)
    )
    n_in = read_info(input_path).message_count
    with open(output_path, "wb") as f:
        w = Writer(
            f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        w.start(profile="", library="bare pass")
        sid = w.register_schema("JointAngle", "jsonschema", b"{}")
        chans = [w.register_channel(f"bare/{i}", "json", sid) for i in range(4)]
        written = 0
        for i, m in enumerate(messages):
            due = (i + 1) * count // max(1, n_in)
            while written < due:
                data = m.data if payloads is None else payloads[written]
                w.add_message(chans[written & 3], m.log_ns, data, m.publish_ns)
                written += 1
        w.finish()  # type: ignore[no-untyped-call]
    return time.perf_counter() - began


def floor_pass(input_path: str | Path, output_path: str | Path, outputs: str | Path) -> float:
    """Seconds for what ``process`` does besides the estimation: ``input_path``
    read with its reader, every message of a known type decoded and checked
    as it decodes them (``decoder``), and the messages of ``outputs`` (a
    ``process`` output, decoded before the clock starts) encoded and written
    with its writer, each after the input message of the same rank. The
    floor of ``process``'s time: an estimation that cost nothing would take
    this long (docs/performance.md)."""
    from pipeline.mcap_io import message_type

    built: list[tuple[str, int, int, Struct]] = []
    for m in iter_messages(outputs):
        t = message_type(m.topic)
        if t is not None:
            built.append((m.topic, m.log_ns, m.publish_ns, decoder(t).decode(m.data)))
    n_in = read_info(input_path).message_count
    decoders: dict[str, Callable[[bytes], Any] | None] = {}
    began = time.perf_counter()
    written = 0
    with McapSink(output_path, validate=False) as sink:
        for i, m in enumerate(iter_messages(input_path)):
            if m.topic not in decoders:
                t = message_type(m.topic)
                decoders[m.topic] = None if t is None else decoder(t).decode
            decode = decoders[m.topic]
            if decode is not None:
                decode(m.data)
            due = (i + 1) * len(built) // max(1, n_in)
            while written < due:
                key, log_ns, publish_ns, msg = built[written]
                sink.write(key, encode(msg), log_ns, publish_ns)
                written += 1
    return time.perf_counter() - began


# -- the command ------------------------------------------------------------------


def recorded_session(recording: Path, folder: Path) -> Path:
    """The session recorded in ``recording`` (its ``jointflow.session`` record,
    written by the recorder and by ``process``), as ``folder/session.toml``."""
    from pipeline.cli import UserError

    text = read_info(recording).metadata.get("jointflow.session", {}).get("text")
    if not text:
        raise UserError(
            f"{recording} holds no session (no jointflow.session record): give --config "
            "SESSION.toml"
        )
    path = folder / "session.toml"
    path.write_text(text)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="a recording")
    parser.add_argument(
        "--config",
        metavar="SESSION.toml",
        help="the session (default: the one recorded in FILE, its jointflow.session record)",
    )
    parser.add_argument("-o", "--output", required=True, metavar="OUT.mcap")
    parser.add_argument(
        "--copy-inputs", action="store_true", help="also copy every input message to OUT"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from apps.replay import Progress
    from pipeline.cli import UserError

    src, out = Path(args.file), Path(args.output)  # checked by pipeline/cli.py
    with tempfile.TemporaryDirectory(prefix="jointflow-session-") as tmp:
        label = None
        if args.config is None:
            cfg, label = recorded_session(src, Path(tmp)), f"{src.name} (jointflow.session)"
        else:
            cfg = Path(args.config)
        try:
            stats = process_file(
                src,
                cfg,
                out,
                copy_inputs=args.copy_inputs,
                progress=Progress("process", enabled=False if args.no_progress else None),
                config_label=label,
            )
        except NothingToProcess as e:
            raise UserError(str(e)) from None
    samples = (
        f" ({stats.input_samples} samples)"
        if stats.input_samples not in (0, stats.input_messages)
        else ""
    )
    print(
        f"process: {stats.input_messages} messages{samples} in ({stats.stepped} to the "
        f"estimation), {stats.output_messages} out, {stats.seconds:.2f} s "
        f"({stats.samples_per_s:,.0f} samples/s, {stats.realtime_factor:.1f}x real time) -> {out}",
        file=sys.stderr,
    )
    if stats.bad:
        detail = ", ".join(f"{k}: {v}" for k, v in sorted(stats.bad.items()))
        print(f"process: refused inputs: {detail}", file=sys.stderr)
    if stats.accuracy:
        print(format_accuracy(stats.accuracy))
    return 0
