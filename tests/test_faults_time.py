"""A sample whose time is implausible cannot poison its key (issue 21, item 1).

The adapter's ``monotonic`` inputs used to keep the largest ``t_ns`` ever seen
on a key: one sample stamped 60 s ahead, from any publisher on the key, made
every real sample after it "time went backwards" for the next 60 s, and the
joint stopped. Now a sample ahead of the receive clock, or jumped ahead of the
key's last accepted time by more than the receive clock moved, is refused and
counted, and does not become what "backwards" is measured against. Through a
real adapter on an isolated session into the estimation operator: every good
sample before and after the bad one is fused, and exactly the bad one is
refused.
"""

from __future__ import annotations

import time

from pipeline.messages import encode
from tests.support import fixtures
from tests.support.faults import PERIOD_NS, LiveRig, Rig, swing_sample

rig = fixtures.rig
live_rig = fixtures.live_rig


def test_one_sample_60_s_ahead_of_the_clock_is_refused_and_the_joint_goes_on(
    live_rig: LiveRig,
) -> None:
    live_rig.good(100)
    live_rig.settle()
    last = live_rig.good_t[-1]
    live_rig.put(encode(swing_sample(time.time_ns() + 60_000_000_000, 10_000, "u1", 0.0)))
    live_rig.good(100)
    live_rig.settle()
    assert live_rig.est.bad == {"time ahead of the clock": 1}
    live_rig.all_good_fused()  # the 100 after it too
    assert max(f.t_ns for f in live_rig.fused) == live_rig.good_t[-1] > last


def test_one_sample_60_s_ahead_of_its_key_is_refused_also_on_an_old_clock(rig: Rig) -> None:
    """A replayed session (times of 2023): the receive clock cannot tell, the
    key's own recent samples can."""
    rig.good(100)
    rig.settle()
    ahead = swing_sample(rig.good_t[-1] + 60_000_000_000, 10_000, "u1", 0.0)
    rig.put(encode(ahead))
    rig.good(100)
    rig.settle()
    assert rig.est.bad == {"time jumped ahead": 1}
    rig.all_good_fused()


def test_a_real_jump_is_confirmed_by_the_next_sample_and_costs_one(rig: Rig) -> None:
    """A replay that skips a 5 s pause as fast as it can: the first sample
    after the pause is refused, the second confirms the jump, the rest go on."""
    rig.good(50)
    rig.settle()
    rig.seq += 500  # 5 s of sample time, no time at all on the receive clock
    after = rig.good(50)
    rig.settle()
    assert rig.est.bad == {"time jumped ahead": 1}
    fused = {f.t_ns for f in rig.fused}
    assert after[0].t_ns not in fused
    rig.good_t.remove(after[0].t_ns)
    rig.all_good_fused()


def test_backwards_is_measured_from_the_last_accepted_sample(rig: Rig) -> None:
    """Samples that go back are refused; so is a sample between them that
    jumps ahead. What comes next is judged against the last good sample."""
    first = rig.good(30)
    rig.put(encode(swing_sample(first[5].t_ns, 900, "u1", 0.0)))  # back
    rig.put(encode(swing_sample(first[-1].t_ns + 90_000_000_000, 901, "u1", 0.0)))  # ahead
    rig.put(encode(swing_sample(first[-1].t_ns, 902, "u1", 0.0)))  # the same time again
    rig.good(30)
    rig.settle()
    assert rig.est.bad == {"time went backwards": 1, "time jumped ahead": 1, "duplicate time": 1}
    rig.all_good_fused()


def test_a_frame_older_than_the_camera_timeout_is_counted_not_dropped_silently() -> None:
    """Issue 21, item 8: a skeleton frame that arrives after the camera's
    timeout (220 ms) has passed for it is not fused; it is counted."""
    from operators.estimation import EstimationCore
    from pipeline import keys
    from tests.support.faults import SITE, SUBJECT, T0, leg_frame, one_leg_session

    core = EstimationCore("estimation", one_leg_session(SITE, SUBJECT), persist=False)
    imu, skel = keys.imu(SITE, SUBJECT, "u1"), keys.skeleton(SITE, SUBJECT, "kinect")
    for k in range(300):  # 3 s at 100 Hz, a frame every 30 ms for the first 2 s
        t = T0 + k * PERIOD_NS
        list(core.step(imu, swing_sample(t, k, "u1", k * 0.01, amp=0.0), 0))
        if k % 3 == 0 and k < 200:
            list(core.step(skel, leg_frame(t, k, 0.0), 0))
    assert core.rejected["camera_too_old"] == 0
    list(core.step(skel, leg_frame(T0 + 250 * PERIOD_NS, 999, 0.0), 0))  # 0.5 s old
    assert core.rejected["camera_too_old"] == 1
