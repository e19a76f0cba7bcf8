"""What anyone publishes on the demo's keys cannot break its summary (issue 21,
item 3): one message on the bare subject key ``jf/sim/s01`` made the summary
raise IndexError (exit 1, after the whole session). The recording holds what
came; the summary counts what it cannot use and goes on."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest

from apps.demo import Accuracy
from drivers.sim import simulate
from pipeline import keys
from pipeline.mcap_io import McapSink
from pipeline.messages import JointAngle, encode


def test_a_message_on_the_bare_subject_key_and_other_strays_are_counted(
    tmp_path: Path,
) -> None:
    sim = simulate("squat", 1, 3.0, camera_until_s=1.5)
    site, subject = sim.session.site, sim.session.subject
    recording = tmp_path / "session.mcap"
    sink = McapSink(recording)
    accuracy = Accuracy("accuracy", sim, sim.start_ns + 1_500_000_000)
    fused = keys.angle(site, subject, "knee_right", "fused")

    def put(key: str, payload: bytes, t_ns: int) -> None:
        """What the demo's recorder and its accuracy sink get of one message."""
        sink.write(key, payload, t_ns)
        if "/angle/" in key:  # what the accuracy sink subscribes to
            accuracy.step(key, payload, t_ns)

    t_last = 0
    for a in sim.truth["knee_right"]:  # the estimate is the truth: RMSE 0
        put(fused, encode(JointAngle(a.t_ns, "knee_right", "fused", a.angle_rad)), a.t_ns)
        t_last = a.t_ns
    put(keys.prefix(site, subject), encode(sim.camera[0][1]), t_last + 1)  # the bare subject key
    put(fused, b"{not json", t_last + 2)
    stray = keys.angle(site, subject, "elbow_left", "fused")  # no such joint in the session
    put(stray, encode(JointAngle(t_last + 3, "elbow_left", "fused", 0.1)), t_last + 3)
    sink.close()
    summary = accuracy.summary(recording, sink.stats)
    assert summary["messages"]["(other)"] == 2  # the bare key and the stray joint
    assert summary["messages"]["(undecodable)"] == 1
    assert summary["messages"]["angle"] == len(sim.truth["knee_right"]) + 2
    knee = summary["joints"]["knee_right"]
    assert knee["samples"] == len(sim.truth["knee_right"])
    assert knee["rmse_with_camera_deg"] == 0.0 and knee["rmse_without_camera_deg"] == 0.0
    assert set(summary["joints"]) == {"knee_right"}
    assert not math.isnan(knee["rmse_with_camera_deg"])


@pytest.mark.slow
def test_a_slow_set_up_does_not_send_the_first_seconds_in_a_burst(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 21, item 7: the demo fixed its start time, then simulated the
    whole session and rendered every frame; what that took past its 0.5 s
    lead went out at once, and the summary of a 1200 s demo stopped after
    12 s said 42.9° where every later window was under 1°. Here the set-up
    takes 6 s more (the plan of the session, slowed): the session plays 6 s later
    instead, and its summary is its accuracy (before: 22.8° for the ankle)."""
    import apps.demo as demo
    from drivers.sim import plan as real

    def slow(*args: Any, **kwargs: Any) -> Any:
        sim = real(*args, **kwargs)
        time.sleep(6.0)  # on purpose: a slow set-up is what is under test
        return sim

    monkeypatch.setattr(demo, "plan", slow)
    summary = demo.run(task="squat", duration_s=12.0, out=tmp_path / "demo", camera_until_s=12.0)
    for joint, s in summary["joints"].items():
        assert s["rmse_with_camera_deg"] <= 3.0, (joint, s)
