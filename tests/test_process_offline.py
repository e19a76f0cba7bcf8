"""``jointflow process`` (apps/process.py) driven by a tiny core of the
test's own: log-time order, stamping, ticks on log time, determinism,
accuracy against truth, the bare pass."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from apps.process import bare_pass, process_file
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs
from pipeline.mcap_io import McapSink, iter_messages, read_info
from pipeline.messages import JointAngle, OperatorDiag, decoder, encode
from tests.support.offline import SITE, SUBJECT, Integrator, recording


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    path = tmp_path / "in.mcap"
    recording(path)
    return path


@pytest.fixture
def config(tmp_path: Path) -> Path:
    path = tmp_path / "SESSION.toml"
    path.write_text(f'site = "{SITE}"\nsubject = "{SUBJECT}"\n')
    return path


def run(rec: Path, config: Path, out: Path, cores: list[Integrator] | None = None) -> Any:
    def factory(ctx: Context) -> Core:
        core = Integrator(ctx)
        if cores is not None:
            cores.append(core)
        return core

    return process_file(rec, config, out, factory=factory, site=SITE, subject=SUBJECT)


def test_same_input_same_bytes(rec: Path, config: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    run(rec, config, a)
    run(rec, config, b)
    assert a.read_bytes() == b.read_bytes()
    assert b"time" not in read_info(a).metadata["jointflow"].get("created", "").encode()


def test_outputs_are_stamped_with_the_input_log_time(
    rec: Path, config: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out.mcap"
    cores: list[Integrator] = []
    stats = run(rec, config, out, cores)
    (core,) = cores
    inputs: dict[int, int] = {}
    for m in iter_messages(rec):
        if "/imu/thigh" in m.topic:
            inputs.setdefault(m.publish_ns, m.log_ns)  # the duplicate is refused
    angles = [m for m in iter_messages(out) if "/angle/" in m.topic]
    assert len(angles) == 600
    for m in angles:
        t_ns = decoder(JointAngle).decode(m.data).t_ns
        assert m.publish_ns == t_ns and m.log_ns == inputs[t_ns]
    # the core saw log times as receive times, in order; the duplicate and the
    # refused unit were counted, not lost silently
    assert core.seen_recv == sorted(core.seen_recv) and len(core.seen_recv) == 601
    assert stats.bad == {"duplicate time": 1, "unit refused": 1}
    # ticks run on log time: every 0.5 s of recording from the first message
    first = min(inputs.values())
    assert core.ticks == [first + k * 500_000_000 for k in range(1, len(core.ticks) + 1)]
    assert len(core.ticks) == 5
    diags = [m for m in iter_messages(out) if m.topic == keys.diag(SITE, SUBJECT, "estimation")]
    last = decoder(OperatorDiag).decode(diags[-1].data)
    assert last.received == stats.input_messages and last.bad["duplicate time"] == 1
    assert stats.output_messages == read_info(out).message_count


def test_accuracy_summary_when_truth_is_there(rec: Path, config: Path, tmp_path: Path) -> None:
    stats = run(rec, config, tmp_path / "out.mcap")
    acc = stats.accuracy["thigh_incl/gyro"]
    assert acc["n"] == 599  # the last estimate is after the last truth sample
    assert acc["rmse_deg"] < 0.5  # Eq. 2 on a clean gyro
    stored = read_info(tmp_path / "out.mcap").metadata["jointflow.accuracy"]
    assert '"rmse_deg"' in stored["thigh_incl/gyro"]


def test_bare_pass_writes_as_many_messages(rec: Path, tmp_path: Path) -> None:
    for reader in ("library", "fast"):
        out = tmp_path / f"bare-{reader}.mcap"
        seconds = bare_pass(rec, out, 1234, reader=reader)
        assert seconds > 0 and read_info(out).message_count == 1234


def test_bare_pass_writes_what_process_wrote(rec: Path, config: Path, tmp_path: Path) -> None:
    run(rec, config, tmp_path / "out.mcap")
    bare_pass(rec, tmp_path / "bare.mcap", tmp_path / "out.mcap")
    payloads = [m.data for m in iter_messages(tmp_path / "out.mcap")]
    assert payloads and [m.data for m in iter_messages(tmp_path / "bare.mcap")] == payloads


@pytest.mark.slow
def test_the_command_with_the_estimation_operator_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real estimation core over a simulated squat (drivers/sim): the same
    bytes twice, every output key in the contract, an accuracy summary."""
    pytest.importorskip("operators.estimation", reason="the estimation operator (issue 3)")
    from apps.bench.mcap import sim_recording
    from pipeline.cli import main

    rec = tmp_path / "squat.mcap"
    cfg = sim_recording(rec, seconds=8.0)  # a hinge found (vqf) after ~4.5 s
    outs = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    for out in outs:
        assert (
            main(["process", str(rec), "--config", str(cfg), "-o", str(out), "--no-progress"]) == 0
        )
    assert outs[0].read_bytes() == outs[1].read_bytes()
    info = read_info(outs[0])
    kinds = {keys.parse(c.topic).kind for c in info.channels.values()}
    assert {"angle", "diag"} <= kinds
    sources = {keys.parse(c.topic).rest[1] for c in info.channels.values() if "/angle/" in c.topic}
    assert {"fused", "accel", "gyro"} <= sources
    assert "knee_right/fused" in capsys.readouterr().out


class Watcher(Core):
    """Records what reaches a liveliness input offline."""

    def __init__(self, ctx: Context) -> None:
        super().__init__("watch")
        self.seen: list[tuple[str, Any, int]] = []

    def inputs(self) -> Sequence[Input]:
        return [Input(keys.alive(SITE, SUBJECT, "camera"), kind="liveliness")]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        self.seen.append((key, msg, recv_ns))
        return ()


def test_recorded_liveliness_reaches_liveliness_inputs(config: Path, tmp_path: Path) -> None:
    from pipeline.core import Presence

    path = tmp_path / "alive.mcap"
    key = keys.alive(SITE, SUBJECT, "camera")
    with McapSink(path) as sink:
        sink.write(key, encode(Presence(t_ns=5, alive=True)), 5)
        sink.write(keys.alive(SITE, SUBJECT, "other"), encode(Presence(t_ns=6, alive=True)), 6)
        sink.write(key, encode(Presence(t_ns=9, alive=False)), 9)
    cores: list[Watcher] = []

    def factory(ctx: Context) -> Core:
        cores.append(Watcher(ctx))
        return cores[-1]

    process_file(path, config, tmp_path / "o.mcap", factory=factory, site=SITE, subject=SUBJECT)
    assert cores[0].seen == [(key, Presence(5, True), 5), (key, Presence(9, False), 9)]
