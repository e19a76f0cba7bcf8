"""The forwarder's pure parts (operators/forwarder.py), without a bus.

- RecordingIndex reads a recording while the recorder writes it (flushed
  chunks only; a record cut at the end waits), by key expression and
  publish-time range, leaving out liveliness records;
- ServeCore answers a selector in time order with at most ``limit`` replies
  and refuses a selector without a range;
- CatchUpCore: the token gone and back asks the gap widened by the margin,
  lag_s after its end; a seq jump asks too; replies the clinic's recording
  holds (or that came twice) are dropped; a full page asks for the rest.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from operators.forwarder import (
    CatchUpCore,
    CatchUpParams,
    Range,
    RecordingIndex,
    ServeCore,
    parse_selector,
    recording_files,
)
from pipeline.core import Presence, Skip
from pipeline.mcap_io import McapSink
from pipeline.messages import ImuSample, JointAngle, encode

P = "jf/home-0412/s-0412"
S = 1_000_000_000


def imu(seq: int, t_s: float, unit: str = "thigh") -> bytes:
    return encode(ImuSample(int(t_s * S), seq, unit, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)))


def angle(t_s: float) -> bytes:
    return encode(JointAngle(int(t_s * S), "knee_right", "fused", 0.1))


def test_index_reads_a_recording_while_it_is_written(tmp_path: Path) -> None:
    out = tmp_path / "home.mcap"
    sink = McapSink(out)
    index = RecordingIndex(lambda: recording_files(out))
    for i in range(100):
        sink.write(f"{P}/imu/thigh", imu(i, 10 + i / 100), int((10 + i / 100) * S))
        sink.write(f"{P}/angle/knee_right/fused", angle(10 + i / 100), int((10 + i / 100) * S))
    sink.write(f"{P}/alive/camera", encode(Presence(t_ns=int(10.5 * S), alive=True)), int(10.5 * S))
    want = Range(f"{P}/**", int(10.2 * S), int(10.29 * S))
    assert list(index.messages(want)) == []  # nothing flushed yet
    sink.flush()
    got = list(index.messages(want))
    assert [k for k, _, _ in got] == [f"{P}/imu/thigh", f"{P}/angle/knee_right/fused"] * 10
    assert [t for _, t, _ in got] == sorted(t for _, t, _ in got)
    imu_only = list(index.messages(Range(f"{P}/imu/*", 0, 2**62)))
    assert len(imu_only) == 100
    assert list(index.messages(Range(f"{P}/alive/**", 0, 2**62))) == []
    for i in range(100, 150):
        sink.write(f"{P}/imu/thigh", imu(i, 10 + i / 100), int((10 + i / 100) * S))
    sink.flush()
    assert len(list(index.messages(Range(f"{P}/imu/*", 0, 2**62)))) == 150
    sink.close()
    # a second file (the recorder restarted): both are read
    with McapSink(tmp_path / "home-1.mcap") as again:
        again.write(f"{P}/imu/thigh", imu(0, 20), 20 * S)
    assert len(list(index.messages(Range(f"{P}/imu/*", 0, 2**62)))) == 151


def test_index_reads_a_file_cut_short_up_to_its_last_chunk(tmp_path: Path) -> None:
    out = tmp_path / "cut.mcap"
    sink = McapSink(out)
    for i in range(50):
        sink.write(f"{P}/imu/thigh", imu(i, 1 + i / 100), int((1 + i / 100) * S))
    sink.flush()
    first = out.stat().st_size
    for i in range(50, 60):
        sink.write(f"{P}/imu/thigh", imu(i, 1 + i / 100), int((1 + i / 100) * S))
    sink.flush()
    second = out.stat().st_size
    sink.close()
    cut = tmp_path / "cut2.mcap"
    cut.write_bytes(out.read_bytes()[: (first + second) // 2])  # the last chunk cut short
    index = RecordingIndex(lambda: [cut])
    assert len(list(index.messages(Range(f"{P}/**", 0, 2**62)))) == 50


def test_serve_answers_in_time_order_with_a_limit(tmp_path: Path) -> None:
    out = tmp_path / "home.mcap"
    with McapSink(out) as sink:
        for i in range(30):
            sink.write(f"{P}/imu/thigh", imu(i, 1 + i / 100), int((1 + i / 100) * S))
    core = ServeCore("forwarder", keyexpr=f"{P}/**", index=RecordingIndex(lambda: [out]), limit=20)
    replies = list(core.answer(f"{P}/**?t_ns_from={S};t_ns_to={2 * S}"))
    assert len(replies) == 20  # the limit; the clinic asks again from the last t_ns
    five = list(core.answer(Range(f"{P}/imu/thigh", int(1.1 * S), int(1.14 * S)).selector()))
    assert [r[1] for r in five] == [imu(i, 1 + i / 100) for i in range(10, 15)]
    with pytest.raises(Skip):
        list(core.answer(f"{P}/**"))
    with pytest.raises(Skip):
        parse_selector(f"{P}/**?t_ns_from=5;t_ns_to=4")


def params(**kw: object) -> CatchUpParams:
    return CatchUpParams(hubs=["home-0412/s-0412"], recording="clinic.mcap", **kw)  # type: ignore[arg-type]


TOKEN = f"{P}/alive/forwarder"


def test_token_gone_and_back_asks_the_gap_after_the_lag() -> None:
    core = CatchUpCore(params(margin_s=2.0, after_s=2.0, lag_s=3.0))
    core.presence(TOKEN, True, 0)
    for i in range(100):
        core.live(f"{P}/imu/thigh", imu(i, 10 + i / 100), int((10 + i / 100) * S))
    core.presence(TOKEN, False, 21 * S)  # the lease ran out 10 s after the cut
    assert core.due(100 * S) == []  # nobody to ask while the hub is gone
    core.presence(TOKEN, True, 30 * S)
    assert core.due(34 * S) == []  # lag_s after the gap's end (30 + 2 s)
    (want,) = core.due(35 * S)
    assert (want.keyexpr, want.t_from, want.t_to) == (f"{P}/**", int(8.99 * S), 32 * S)
    assert core.due(36 * S) == []


def test_seq_gap_asks_and_replies_are_deduplicated() -> None:
    core = CatchUpCore(params(margin_s=1.0, lag_s=1.0))
    for i in [*range(10), *range(20, 25)]:  # 10..19 lost on the way
        core.live(f"{P}/imu/thigh", imu(i, 1 + i / 100), int((1 + i / 100) * S))
    (want,) = core.due(10 * S)
    assert (want.t_from, want.t_to) == (int(0.09 * S), int(2.2 * S))
    held = [(f"{P}/imu/thigh", 0, imu(i, 1 + i / 100)) for i in [*range(10), *range(20, 25)]]
    held.append((f"{P}/angle/knee_right/fused", 0, angle(1.0)))
    core.begin(want, iter(held))
    new = [i for i in range(25) if core.reply(want, f"{P}/imu/thigh", imu(i, 1 + i / 100))]
    assert new == list(range(10, 20))
    assert not core.reply(want, f"{P}/imu/thigh", imu(12, 1.12))  # twice in the replies
    assert not core.reply(want, f"{P}/angle/knee_right/fused", angle(1.0))  # held
    assert core.reply(want, f"{P}/angle/knee_right/fused", angle(1.01))
    assert not core.reply(want, f"{P}/imu/thigh", imu(99, 5.0))  # outside the range
    assert not core.reply(want, "jf/home-0977/s-0977/imu/thigh", imu(1, 1.0))  # another hub
    core.finished(want, 26, int(1.24 * S), 11 * S)
    assert core.due(100 * S) == []


def test_a_full_page_asks_for_the_rest_without_repeating_itself() -> None:
    core = CatchUpCore(params(limit=5))
    want = Range(f"{P}/**", 0, 10 * S, 5)
    core.begin(want, iter([]))
    for i in range(5):
        assert core.reply(want, f"{P}/imu/thigh", imu(i, 1 + i // 2))  # t: 1 1 2 2 3
    core.finished(want, 5, 3 * S, 0)
    (rest,) = core.due(0)
    assert (rest.t_from, rest.t_to) == (3 * S, 10 * S)
    core.begin(rest, iter([]))
    assert not core.reply(rest, f"{P}/imu/thigh", imu(4, 3))  # republished on the last page
    assert core.reply(rest, f"{P}/imu/thigh", imu(5, 3))


def test_a_range_asked_between_two_pages_does_not_make_the_next_page_repeat() -> None:
    core = CatchUpCore(params(limit=2))
    want = Range(f"{P}/**", 0, 10 * S, 2)
    core.begin(want, iter([]))
    a, b = imu(1, 2), imu(2, 2)  # the same t_ns: the next page starts there
    assert core.reply(want, f"{P}/imu/thigh", a) and core.reply(want, f"{P}/imu/thigh", b)
    core.finished(want, 2, 2 * S, 0)
    other = Range(f"{P}/**", 50 * S, 60 * S, 2)  # another gap came due meanwhile
    core.begin(other, iter([]))
    assert core.reply(other, f"{P}/imu/thigh", imu(100, 55))
    core.finished(other, 1, 55 * S, 0)
    (rest,) = core.due(0)
    assert (rest.t_from, rest.t_to) == (2 * S, 10 * S)
    core.begin(rest, iter([]))
    assert not core.reply(rest, f"{P}/imu/thigh", a)  # republished by the first page
    assert not core.reply(rest, f"{P}/imu/thigh", b)
    assert core.reply(rest, f"{P}/imu/thigh", imu(3, 3))


def test_a_failed_page_keeps_its_carry_for_the_retry() -> None:
    core = CatchUpCore(params(limit=2))
    want = Range(f"{P}/**", 0, 10 * S, 2)
    core.begin(want, iter([]))
    a = imu(1, 2)
    assert core.reply(want, f"{P}/imu/thigh", a) and core.reply(want, f"{P}/imu/thigh", imu(2, 2))
    core.finished(want, 2, 2 * S, 0)
    (rest,) = core.due(0)
    core.begin(rest, iter([]))
    core.failed(rest, 0)  # the hub's link died while it was asked
    (retry,) = core.due(10**3 * S)
    assert retry.attempt == 1
    core.begin(retry, iter([]))
    assert not core.reply(retry, f"{P}/imu/thigh", a)


def test_replayed_samples_coming_back_live_are_not_a_gap() -> None:
    core = CatchUpCore(params())
    for i in range(10):
        core.live(f"{P}/imu/thigh", imu(1000 + i, 100 + i / 100), 100 * S)
    for i in range(5):  # the catch-up's own republications, seen by its session
        core.live(f"{P}/imu/thigh", imu(10 + i, 99 + i / 100), 100 * S)
        core.live(f"{P}/imu/thigh", imu(2000 + i, 50 + i / 100), 100 * S)
    core.live(f"{P}/imu/thigh", imu(1010, 100.1), 100 * S)
    assert core.due(10**12 * S) == []


def test_a_page_reads_about_a_page_of_the_recording(tmp_path: Path) -> None:
    """Regression (issue 8, the 10-minute outage): a page of ``limit`` replies
    read every chunk after its start, so catching up N pages read the
    recording N times over and a 10-minute cut never caught up in time."""
    out = tmp_path / "home.mcap"
    with McapSink(out) as sink:
        for i in range(2000):
            t = 10 + i / 100
            sink.write(f"{P}/imu/thigh", imu(i, t), int(t * S))
            sink.write(f"{P}/angle/knee_right/fused", angle(t), int(t * S))
            if i == 1234:  # a late sample: recorded in a later chunk than its time
                sink.write(f"{P}/imu/shank", imu(0, 10.005, "shank"), int(10.005 * S))
            if i % 100 == 99:
                sink.flush()  # 20 chunks of 1 s
    index = RecordingIndex(lambda: [out])
    reads = 0
    records = index._records

    def counted(body: bytes) -> bytes:
        nonlocal reads
        reads += 1
        return records(body)

    index.refresh()
    index._records = counted  # type: ignore[method-assign]
    everything = Range(f"{P}/**", 0, 2**62)
    full = list(index.messages(everything))
    assert reads == 20 and len(full) == 4001
    for start, limit in [(0, 150), (int(10.005 * S), 150), (int(15.5 * S), 1000), (0, 10_000)]:
        want = Range(f"{P}/**", start, 2**62)
        reads = 0
        page = list(index.messages(want, limit))
        expected = [m for m in full if m[1] >= start]
        assert page[:limit] == expected[:limit]
        # the chunks of the page, the late sample's, and one more at most
        assert reads <= min(20, limit // 200 + 3), (start, limit, reads)
    core = ServeCore("forwarder", keyexpr=f"{P}/**", index=index, limit=150)
    reads = 0
    replies = list(core.answer(everything.selector()))
    assert replies == [(k, p) for k, _t, p in full[:150]] and reads <= 3


def test_a_chunk_of_now_and_of_minutes_ago_is_read_only_for_those_times(tmp_path: Path) -> None:
    """The clinic's recording while it catches up: each chunk holds live
    samples (now) and republished ones (minutes ago). A page's look at what
    the clinic holds must not read every such chunk (regression: each page
    of a 10-minute catch-up read all the chunks written since it began)."""
    out = tmp_path / "clinic.mcap"
    with McapSink(out) as sink:
        for page in range(10):
            for i in range(100):
                now = 1000 + page + i / 100  # live
                old = 100 + page * 10 + i / 10  # republished: 10 s of the cut a page
                sink.write(f"{P}/imu/thigh", imu(100_000 + page * 100 + i, now), int(now * S))
                sink.write(f"{P}/imu/shank", imu(page * 100 + i, old, "shank"), int(old * S))
            sink.flush()
    index = RecordingIndex(lambda: [out])
    index.refresh()
    reads = 0
    records = index._records

    def counted(body: bytes) -> bytes:
        nonlocal reads
        reads += 1
        return records(body)

    index._records = counted  # type: ignore[method-assign]
    got = list(index.messages(Range(f"{P}/**", 150 * S, 159 * S)))
    assert reads == 1 and len(got) == 91 and {k for k, _, _ in got} == {f"{P}/imu/shank"}
    reads = 0
    assert len(list(index.messages(Range(f"{P}/**", 500 * S, 900 * S)))) == 0 and reads == 0
    reads = 0
    assert len(list(index.messages(Range(f"{P}/**", 1000 * S, 2000 * S)))) == 1000 and reads == 10


def test_count_new_reads_each_chunk_once(tmp_path: Path) -> None:
    out = tmp_path / "clinic.mcap"
    sink = McapSink(out)
    index = RecordingIndex(lambda: [out])
    want = Range(f"{P}/imu/*", 10 * S, 20 * S)
    seen: set[tuple[Path, int]] = set()
    for i in range(50):
        sink.write(f"{P}/imu/thigh", imu(i, 5 + i / 5), int((5 + i / 5) * S))  # 5 … 14.8 s
    sink.flush()
    assert index.count_new(want, seen) == 25 and index.count_new(want, seen) == 0
    for i in range(50, 100):
        sink.write(f"{P}/imu/thigh", imu(i, 5 + i / 5), int((5 + i / 5) * S))  # 15 … 24.8 s
    sink.flush()
    assert index.count_new(want, seen) == 26 and len(seen) == 2
    sink.close()
    assert sum(1 for _ in index.messages(want)) == 51
