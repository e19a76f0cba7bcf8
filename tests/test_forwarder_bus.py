"""The catch-up as a plain operator on one in-memory session (operators/forwarder.py).

The hub's forwarder (``serve``) answers from its recording; the clinic's
catch-up sees a seq gap in the live samples, asks the hub through the
adapter (a ``Query`` output, the replies back to ``step``) and republishes,
on the machine's own session, exactly what the clinic's recording lacks.
No second session: the catch-up's inputs, queries and puts are the node's.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import msgspec
import zenoh

from operators.forwarder import CatchUpOperator, make
from pipeline.adapter import Node
from pipeline.core import Context, Query, Reply
from pipeline.mcap_io import McapSink
from pipeline.messages import ImuSample, encode
from tests.support import wait_for

SITE, SUBJECT = "home-0412", "s-0412"
P = f"jf/{SITE}/{SUBJECT}"
KEY = f"{P}/imu/thigh"


def test_the_catch_up_asks_through_the_adapter_and_republishes_what_is_missing(
    session: zenoh.Session, tmp_path: Path
) -> None:
    t0 = time.time_ns() + 1_000_000_000  # live: not older than the margin when received
    margin_ns = 50_000_000
    samples = [
        encode(ImuSample(t0 + i * 10_000_000, i, "thigh", (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)))
        for i in range(40)
    ]
    live = [*range(0, 10), *range(20, 40)]  # 10..19 lost on the way to the clinic
    with McapSink(tmp_path / "home.mcap") as hub_rec:  # the hub recorded everything
        for i, s in enumerate(samples):
            hub_rec.write(KEY, s, t0 + i * 10_000_000)
    with McapSink(tmp_path / "clinic.mcap") as clinic_rec:  # the clinic, what came live
        for i in live:
            clinic_rec.write(KEY, samples[i], t0 + i * 10_000_000)

    hub = Node(session)
    serve = make(
        "forwarder", {"recording": "home.mcap"}, Context(SITE, SUBJECT, base_dir=str(tmp_path))
    )
    hub.add(serve, site=SITE, subject=SUBJECT)
    clinic = Node(session)
    params = {
        "role": "catch-up",
        "hubs": [f"{SITE}/{SUBJECT}"],
        "recording": "clinic.mcap",
        "margin_s": margin_ns / 1e9,
        "lag_s": 0.3,
        "query_timeout_s": 5.0,
    }
    catch_up = make("catch-up", params, Context("clinic-a", "s-0977", base_dir=str(tmp_path)))
    assert isinstance(catch_up, CatchUpOperator) and not catch_up.is_source
    host = clinic.add(catch_up, site="clinic-a", subject="s-0977")
    seen: Counter[int] = Counter()
    sub = session.declare_subscriber(
        KEY, lambda s: seen.update([msgspec.json.decode(s.payload.to_bytes())["seq"]])
    )
    with hub, clinic:
        pub = session.declare_publisher(KEY)
        for i in live:
            pub.put(samples[i])
        assert wait_for(lambda: catch_up.core.counts["queries"] == 1, timeout=10), (
            host.diagnostics()
        )
        assert wait_for(lambda: all(seen[i] for i in range(10, 20)), timeout=5), seen
        notes = host.diagnostics().notes
        pub.undeclare()  # type: ignore[no-untyped-call]
    sub.undeclare()  # type: ignore[no-untyped-call]
    # 10..19 republished, each once; nothing the clinic's recording held again
    assert seen == Counter(range(40))
    # the range asked: the gap (9 -> 20) widened by the margin on each side
    t_from, t_to = t0 + 90_000_000 - margin_ns, t0 + 200_000_000 + margin_ns
    held = [i for i in live if t_from <= t0 + i * 10_000_000 <= t_to]
    assert notes["caught_up"] == "10" and notes["already_held"] == str(len(held)), notes
    assert notes["seq_gaps"] == "1" and "queries_failed" not in notes, notes


def test_a_page_that_fails_is_asked_again(tmp_path: Path) -> None:
    """Driven without a bus: the Query output, its end with an error, the retry."""
    params = {"role": "catch-up", "hubs": [f"{SITE}/{SUBJECT}"], "recording": "c.mcap"}
    core = make("catch-up", {**params, "lag_s": 1.0}, Context("c", "s", base_dir=str(tmp_path)))
    assert isinstance(core, CatchUpOperator)
    for seq in (0, 1, 5):
        t = seq * 10_000_000
        core.step(KEY, encode(ImuSample(t, seq, "thigh", (0.0,) * 3, (0.0,) * 3)), t)
    # the gap (1 -> 5) widened by margin_s (2 s), asked lag_s (1 s) after its end
    assert list(core.tick(3_000_000_000)) == []
    ((selector, query),) = core.tick(3_100_000_000)
    assert isinstance(query, Query) and selector.startswith(f"{P}/**?t_ns_from=")
    assert list(core.tick(3_200_000_000)) == []  # one page at a time
    failed = Reply(selector, done=True, error="no route")
    assert list(core.step(selector, failed, 3_300_000_000)) == []
    assert core.core.counts["queries failed"] == 1
    assert list(core.tick(4_200_000_000)) == []  # asked again lag_s later
    ((again, _),) = core.tick(4_400_000_000)
    assert again == selector
