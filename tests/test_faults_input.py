"""The named bad inputs of issue 8 item 2, through a real adapter on an
isolated session, into the estimation operator and the recorder.

Each bad input is refused or skipped with a counted reason; the operator goes
on and nothing else is lost: every good sample sent after (and before) the bad
ones is fused (its ``t_ns`` appears in the fused output) and recorded.

Cases: NaN and infinities (in the JSON, as msgspec reads ``NaN`` and
``1e999``); times going backwards and a duplicated sample (same ``seq`` and
``t_ns`` twice); a skeleton with missing joints and with a zero-length
segment (the estimation counts them and goes on); an accelerometer at
saturation (±16 g clipped: the estimate does not blow up, Eq. 4 trusts it
less); a 10 MB payload (refused as "too large" without decoding, the next
message processed).
"""

from __future__ import annotations

import itertools
import math
import time

from pipeline.messages import encode
from tests.support import fixtures, wait_for
from tests.support.faults import (
    IMU,
    PERIOD_NS,
    T0,
    G,
    Rig,
    leg_frame,
    swing_sample,
)

rig = fixtures.rig


def imu_json(t_ns: int, seq: int, acc: str, gyr: str = "[0,0,0]") -> bytes:
    return f'{{"t_ns":{t_ns},"seq":{seq},"unit":"u1","acc_m_s2":{acc},"gyr_rad_s":{gyr}}}'.encode()


def test_nan_and_infinities_are_refused_and_counted(rig: Rig) -> None:
    rig.good(50)
    t = T0 + rig.seq * PERIOD_NS
    bad = [
        imu_json(t + 1, 10_001, "[NaN,0,9.8]"),
        imu_json(t + 2, 10_002, "[1e999,0,9.8]"),
        imu_json(t + 3, 10_003, "[0,0,9.8]", "[0,-Infinity,0]"),
        imu_json(t + 4, 10_004, "[0,0,9.8]", "[0,Infinity,0]"),
        imu_json(t + 5, 10_005, "[null,0,9.8]"),
    ]
    for b in bad:
        rig.put(b)
    rig.seq += 1  # leave room: the next good sample is after the refused ones' times
    rig.good(50)
    rig.settle()
    # NaN and ±Infinity are not JSON (malformed); 1e999 reads as inf (non-finite)
    assert rig.est.bad == {"malformed": 3, "non-finite": 1, "invalid": 1}
    rig.all_good_fused()
    assert all(math.isfinite(f.angle_rad) for f in rig.fused)


def test_times_going_backwards_and_duplicates_are_dropped_and_counted(rig: Rig) -> None:
    first = rig.good(30)
    dup = first[-1]
    rig.put(encode(dup))  # the same sample twice (same seq, same t_ns)
    for k in range(1, 6):  # five samples stamped in the past
        back = swing_sample(dup.t_ns - k * PERIOD_NS, 900 + k, "u1", 0.0)
        rig.put(encode(back))
    rig.good(30)
    rig.settle()
    assert rig.est.bad["duplicate time"] == 1
    assert rig.est.bad["time went backwards"] == 5
    rig.all_good_fused()
    ts = [f.t_ns for f in rig.fused]
    assert ts == sorted(ts) and len(ts) == len(set(ts)) == len(rig.good_t)
    rig.close()
    stats = rig.rec_core.stats[IMU]
    assert stats.duplicates == 1  # the recorder sees the repeated seq too
    assert stats.restarts + stats.reordered >= 1  # seq 901.. then back: not silent


def test_skeletons_with_missing_joints_or_zero_length_segments_are_counted(rig: Rig) -> None:
    rig.good(20)
    # Order across inputs is kept only within one of the adapter's batches: let
    # the samples in before the frames, as they would be after 20 samples live.
    rig.settle()
    t = T0 + (rig.seq - 1) * PERIOD_NS
    rig.frame(leg_frame(t, 1, 0.0, knee_right=None))  # the knee is missing
    rig.frame(leg_frame(t + 1, 2, 0.0, knee_right=(0.0, 1.0, 2.5)))  # hip == knee
    rig.frame(leg_frame(t + 2, 3, 0.0, hip_right=None, knee_right=None))
    rig.good(30)
    assert wait_for(lambda: rig.est.received >= rig.sent, timeout=10)
    rig.settle()
    rej = rig.est_core.rejected
    assert rej["camera_missing_joint"] == 2
    assert rej["camera_zero_length"] == 1
    assert rig.est.crashes == 0
    rig.all_good_fused()


def test_accelerometer_at_saturation_is_trusted_less_and_the_estimate_holds(rig: Rig) -> None:
    rig.good(200)
    rig.settle()
    rig.all_good_fused()
    before = next(f.angle_rad for f in rig.fused if f.t_ns == rig.good_t[-1])
    r_normal = max(a.var_rad2 for a in rig.accel[-50:])  # type: ignore[type-var]
    sat = 16 * G
    for _ in range(50):  # 0.5 s of a clipped accelerometer (an impact, a fall)
        s = rig.good_sample(acc=(sat, -sat, sat))
        rig.put(encode(s))
        rig.good_t.append(s.t_ns)
    rig.good(100)
    rig.settle()
    rig.all_good_fused()
    sat_ts = set(rig.good_t[200:250])
    sat_accel = [a for a in rig.accel if a.t_ns in sat_ts]
    assert len(sat_accel) == 50
    # Eq. 4 widens the paper's accelerometer variance; VQF's front end
    # (docs/contract.md §1.7) takes no accelerometer beyond 6 g at all
    if rig.est_core.session.filter.method == "paper":
        assert all(a.var_rad2 > 1e6 * r_normal for a in sat_accel)  # type: ignore[operator]
    else:  # VQF steps the clipped samples on the gyro alone, and says so
        assert rig.est_core.notes()["accel/u1"].startswith("50 samples beyond 6 g")
    fused = {f.t_ns: f.angle_rad for f in rig.fused}
    during = [fused[t] for t in sorted(sat_ts)]
    assert all(math.isfinite(x) for x in fused.values())
    # the gyro carries the estimate: it follows the swing (≤ 0.4 rad), no jump
    assert max(abs(b - a) for a, b in itertools.pairwise(during)) < math.radians(1.5)
    assert abs(during[0] - before) < math.radians(1.5)
    assert rig.est.crashes == 0
    rig.all_good_fused()


def test_a_finite_spike_far_beyond_saturation_is_survived(rig: Rig) -> None:
    rig.good(20)
    s = rig.good_sample(acc=(500.0, 0.0, 0.0))  # 51 g: a corrupt but finite sample
    rig.put(encode(s))
    rig.good(20)
    rig.settle()
    assert rig.est.crashes == 0
    rig.all_good_fused()


def test_a_10_mb_payload_is_refused_as_too_large_and_the_next_is_processed(rig: Rig) -> None:
    rig.good(20)
    t = T0 + rig.seq * PERIOD_NS
    huge = imu_json(t, rig.seq, "[0,0,9.8]").replace(b'"u1"', b'"' + b"u" * 10_000_000 + b'"')
    assert len(huge) > 10_000_000
    t0 = time.monotonic()
    rig.put(huge)
    rig.seq += 1
    rig.good(20)
    rig.settle()
    assert rig.est.bad["too large"] == 1
    assert rig.rec.bad["too large"] == 1
    assert time.monotonic() - t0 < 5
    rig.all_good_fused()
    rig.close()
    assert rig.rec_core.stats[IMU].missing == [(20, 20)]  # the refused one, reported
