"""The recorder's "lost" counts only messages really missing from a series
(issue 21, item 8): a second publisher on a key (an injected sample, a
misconfigured second driver) or a restarted driver is a numbering of its
own, not a gap (pipeline/mcap_io.py, ``SeqTracker``).

Before: the flood's numbering from 10⁹ made "1 000 285 560 lost"; a driver
numbering from 0 beside one at 5 000 made a 5 000-sample gap of each of its
messages and filled it again with the next.
"""

from __future__ import annotations

import random
import socket
import time
from pathlib import Path

import msgspec
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from operators.recorder import lost
from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.mcap_io import ChannelStats, SeqTracker, read_info, stats_from_metadata
from pipeline.messages import ImuSample, encode
from tests.support.bus import Running, publisher

SITE, SUBJECT = "lab", "p01"
IMU = keys.imu(SITE, SUBJECT, "u1")
MS = 1_000_000


def sample(seq: int, t_ns: int) -> bytes:
    return encode(ImuSample(t_ns, seq, "u1", (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)))


def observe_all(events: list[tuple[int, int, str]]) -> tuple[ChannelStats, list[tuple[int, int]]]:
    """``(seq, receive ms, source)`` one by one, as a recorder sees them."""
    s = ChannelStats(topic=IMU, type="ImuSample")
    tracker = SeqTracker()
    gaps = []
    for seq, ms, source in events:
        gap = tracker.observe(seq, (s,), source=source, log_ns=ms * MS, t_ns=ms * MS)
        if gap:
            gaps.append(gap)
    return s, gaps


def test_an_injected_numbering_interleaved_is_not_a_gap() -> None:
    # a 1 kHz driver, seq 0..1999 with 300..309 lost; an injector from 10**9 every 10 ms
    events = []
    for q in range(2000):
        if not 300 <= q < 310:
            events.append((q, q, ""))
        if q % 10 == 5:
            events.append((10**9 + q // 10, q, ""))
    s, gaps = observe_all(events)
    assert gaps == [(300, 309)]
    assert (s.missed, s.missing, s.jumps, s.restarts, s.duplicates) == (10, [(300, 309)], 1, 0, 0)


def test_a_second_driver_numbering_from_0_beside_one_at_5000() -> None:
    events = []
    for i in range(1000):
        events.append((5000 + i, 5000 + i, ""))
        if i >= 100:
            events.append((i - 100, 5000 + i, ""))  # started 100 ms later, from 0
    s, gaps = observe_all(events)
    assert (gaps, s.missed, s.duplicates, s.reordered) == ([], 0, 0, 0)
    assert s.restarts == 1  # one numbering more, once


def test_a_restarted_driver_is_a_new_series_and_its_gaps_count() -> None:
    events = [(q, q, "") for q in range(3000)]
    events += [(q, 3500 + q, "") for q in range(500) if q != 42]  # back from 0, 42 lost
    s, gaps = observe_all(events)
    assert gaps == [(42, 42)]
    assert (s.missed, s.restarts, s.jumps) == (1, 1, 0)


def test_a_long_outage_is_still_a_gap() -> None:
    # 10 minutes without samples of a 1 kHz unit: 600 000 lost, not a new numbering
    events = [(q, q, "") for q in range(100)] + [(q, q, "") for q in range(600_100, 600_200)]
    s, gaps = observe_all(events)
    assert gaps == [(100, 600_099)] and (s.missed, s.jumps) == (600_000, 0)


def test_publishers_told_by_zenoh_are_series_of_their_own() -> None:
    # two publishers numbering alike: only zenoh's source id tells them apart
    events = []
    for q in range(1000):
        events.append((q, q, "a:1"))
        if q != 500:
            events.append((q, q, "b:1"))
    s, gaps = observe_all(events)
    assert gaps == [(500, 500)]
    assert (s.missed, s.duplicates, s.restarts, s.jumps) == (1, 0, 0, 0)


def test_a_catch_up_after_an_outage_fills_the_gap_whatever_it_repeats() -> None:
    """A hub's link is cut from seq 1000 to 2199 (100 Hz, stamped as sent).
    The live samples come back first; the catch-up then replays the cut from
    its recording, widened to 950..2249 and with some of what arrived live
    again (its de-duplication is not complete). Before the fix, the first
    repeated number began a "restarted" series that swallowed the late
    samples: the whole cut stayed missing. The hub itself lost 1500. The
    same when the catch-up comes before the live samples do."""
    live = [(q, q * 10, "") for q in range(3000) if not 1000 <= q < 2200]
    live = [(q, ms + (20_000 if q >= 2200 else 0), "") for q, ms, _ in live]
    replay = [q for q in range(950, 2250) if q != 1500 and (1000 <= q < 2200 or q % 3 == 0)]
    for before_live in (False, True):
        at = 22_000 + (0 if before_live else 30_000)
        catch_up = [(q, at + i, "") for i, q in enumerate(replay)]
        events = sorted(live + catch_up, key=lambda e: e[1])
        s = ChannelStats(topic=IMU, type="ImuSample")
        tracker = SeqTracker()
        for seq, ms, source in events:  # stamped when the hub sent it
            tracker.observe(seq, (s,), source=source, log_ns=ms * MS, t_ns=seq * 10 * MS)
        assert (s.missed, s.missing, s.restarts, s.jumps) == (1, [(1500, 1500)], 0, 0)
        repeated = sum(1 for q in replay if not 1000 <= q < 2200)
        if not before_live:  # the cut came late, what was there before came again
            assert (s.reordered, s.duplicates) == (1199, repeated)


@given(st.integers(0, 2**32 - 1))
def test_any_outage_and_catch_up_leaves_only_what_the_hub_lost(seed: int) -> None:
    """A 100 Hz unit whose hub loses a few samples of its own; a cut of 2-18 s;
    the live samples back after 0-20 s; a catch-up of the cut widened by up
    to 0.5 s each side, repeating half of what the clinic had, in 1-5 pages,
    before or after the live samples: only the hub's own losses stay missing."""
    rnd = random.Random(seed)
    lost = {q for q in range(3000) if rnd.random() < 0.002}
    cut = rnd.randrange(300, 1200)
    back = cut + rnd.randrange(200, 1800)
    delay = rnd.choice([0, 1, 2, 5, 20]) * 1000
    live = [(q, q * 10 + (delay if q >= back else 0)) for q in range(3000) if q not in lost]
    live = [e for e in live if not cut <= e[0] < back]
    k0, k1 = rnd.randrange(50), rnd.randrange(50)
    replay = [
        q
        for q in range(cut - k0, min(back + k1, 3000))  # what the hub has
        if q not in lost and (cut <= q < back or rnd.random() < 0.5)
    ]
    at = (back + k1) * 10 + rnd.choice([0, delay]) + rnd.choice([100, 1000, 3000, 15000])
    pages = rnd.choice([1, 2, 5])
    catch_up = [(q, at + i * pages // len(replay) * 1000) for i, q in enumerate(replay)]
    s = ChannelStats(topic=IMU, type="ImuSample")
    tracker = SeqTracker()
    for seq, ms in sorted(live + catch_up, key=lambda e: e[1]):
        tracker.observe(seq, (s,), log_ns=ms * MS, t_ns=seq * 10 * MS)
    want = sorted(q for q in lost if live[0][0] < q < live[-1][0])
    assert [q for a, b in s.missing for q in range(a, b + 1)] == want
    assert s.missed == len(want) and (s.restarts, s.jumps) == (0, 0)


def test_gaps_of_two_series_stay_sorted_and_counted_once() -> None:
    s = ChannelStats(topic=IMU, type="ImuSample")
    tracker = SeqTracker()
    for seq, ms in [(0, 0), (1, 1), (500, 2), (501, 3)]:  # 2..499 missing
        tracker.observe(seq, (s,), log_ns=ms * MS, t_ns=ms * MS)
    for seq, ms in [(10**6, 4), (10**6 + 1, 5), (10**6 + 900, 6)]:  # a numbering of its own
        tracker.observe(seq, (s,), log_ns=ms * MS, t_ns=ms * MS)
    tracker.observe(505, (s,), log_ns=7 * MS, t_ns=7 * MS)
    assert s.missing == [(2, 499), (502, 504), (10**6 + 2, 10**6 + 899)]
    assert s.missed == 498 + 3 + 898


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_the_recorder_over_tcp_counts_only_the_drivers_lost_samples(tmp_path: Path) -> None:
    """A recorder on one session, a driver and two injectors on another over
    127.0.0.1: one plain ``put`` numbering from 10⁹ (zenoh does not tell its
    publisher) and a second driver that attaches its ``source_info`` and
    numbers as the first does, sending the 10 it lost too. The recorder's
    lost count is the first driver's 10 lost samples."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rec_session = zenoh.open(build_config(BusOptions(listen=(endpoint,))))
    pub_session = zenoh.open(build_config(BusOptions(connect=(endpoint,))))
    out = tmp_path / "rec.mcap"
    try:
        rec = Running(rec_session, out, f"jf/{SITE}/{SUBJECT}/**")
        driver, told = publisher(pub_session, IMU), publisher(pub_session, IMU)
        # wait until the recorder's subscription is known to the publishing side
        deadline = time.monotonic() + 10
        while not driver.matching_status.matching and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.01)
        assert driver.matching_status.matching  # type: ignore[attr-defined]
        t0 = time.time_ns()
        for q in range(1000):
            t = t0 + q * MS
            if not 300 <= q < 310:
                driver.put(sample(q, t))
            # a second driver numbering as this one does, telling who it is
            told.put(sample(q, t), source_info=zenoh.SourceInfo(told.id, q))
            if q % 10 == 5:
                pub_session.put(IMU, sample(10**9 + q // 10, t))  # unidentified
            if q % 100 == 99:
                time.sleep(0.01)
        stats = rec.finish()
        driver.undeclare()  # type: ignore[no-untyped-call]
        told.undeclare()  # type: ignore[no-untyped-call]
    finally:
        pub_session.close()  # type: ignore[no-untyped-call]
        rec_session.close()  # type: ignore[no-untyped-call]
    s = stats[IMU]
    assert s.messages == 990 + 1000 + 100
    assert (s.missed, s.missing) == (10, [(300, 309)])
    assert lost(stats) == 10
    assert s.jumps == 1  # the unidentified numbering from 10**9
    assert s.duplicates == 0  # the second driver's seq are its own, not repeats
    stored = stats_from_metadata(read_info(out).metadata["jointflow.statistics"])
    assert msgspec.to_builtins(stored[IMU]) == msgspec.to_builtins(s)
