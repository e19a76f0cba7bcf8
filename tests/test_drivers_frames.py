"""The serial wire formats: binary frames and CSV lines, with property-based fuzzing.

The properties: whatever the bytes, the parsers never raise; a frame or a
checksummed line that was damaged (flipped bits, cut short) never becomes a
record; every intact frame or line among garbage does, exactly once, in order,
however the stream is split into reads.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from drivers.frames import (
    CRC_SIZE,
    FRAME_V1,
    HEADER,
    MAX_BODY,
    SYNC,
    CsvLineParser,
    FrameParser,
    RawRecord,
    crc32,
    encode_frame,
    format_csv_line,
    parse_csv_line,
)

# Test vectors of docs/imu-frame-format.md (firmware writers check against these).
VECTORS: list[tuple[dict[str, Any], str]] = [
    (
        dict(unit=1, seq=2, t_us=3, acc=(1, -1, 2), gyr=(100, -100, 32767)),
        "a55a150100010200030000000100ffff020064009cffff7ff9f60ed6",
    ),
    (
        dict(unit=0, seq=65535, t_us=4294967295, acc=(0, 0, 2048), gyr=(0, 0, 0)),
        "a55a15010000ffffffffffff000000000008000000000000dd95e07c",
    ),
    (
        dict(unit=7, seq=0, t_us=None, acc=(-32768, 0, 0), gyr=(0, 0, -1)),
        "a55a1501010700000000000000800000000000000000ffff92181333",
    ),
]


def test_crc32_is_the_ieee_one() -> None:
    assert crc32(b"123456789") == 0xCBF43926


def test_vectors() -> None:
    for fields, hexframe in VECTORS:
        frame = encode_frame(**fields)
        assert len(frame) == FRAME_V1
        assert frame.hex() == hexframe, frame.hex()
        (rec,) = FrameParser().feed(frame)
        assert rec.seq == fields["seq"] and rec.t_us == fields["t_us"]
        assert rec.acc == fields["acc"] and rec.gyr == fields["gyr"]
        assert rec.unit == fields["unit"]


def test_counts_by_reason() -> None:
    good = encode_frame(unit=0, seq=1, t_us=10, acc=(1, 2, 3), gyr=(4, 5, 6))
    bad_crc = bytearray(good)
    bad_crc[10] ^= 0x10
    p = FrameParser()
    out = p.feed(b"noise" + bytes(bad_crc) + good[:12] + good + SYNC + b"\xff" + good)
    assert len(out) == 2
    assert p.counts["garbage_bytes"] == 5 + 2  # "noise", then 5A FF after the bad length
    assert p.counts["bad_crc"] == 1
    assert p.counts["truncated"] == 1
    assert p.counts["bad_length"] == 1
    p.feed(good[:7])
    p.end()
    assert p.counts["truncated"] == 2


def test_unknown_version_is_refused_even_with_a_good_crc() -> None:
    frame = bytearray(encode_frame(unit=0, seq=1, t_us=10, acc=(1, 2, 3), gyr=(4, 5, 6)))
    frame[3] = 2
    frame[-4:] = crc32(frame[2:-4]).to_bytes(4, "little")
    p = FrameParser()
    assert p.feed(bytes(frame)) == []
    assert p.counts["unknown_version"] == 1


def test_longer_frames_of_a_later_firmware_are_read() -> None:
    base = encode_frame(unit=3, seq=9, t_us=5, acc=(1, 2, 3), gyr=(4, 5, 6))
    covered = bytes([base[2] + 4]) + base[3:-4] + b"\x01\x02\x03\x04"
    frame = SYNC + covered + crc32(covered).to_bytes(4, "little")
    (rec,) = FrameParser().feed(frame)
    assert rec.seq == 9 and rec.acc == (1, 2, 3)


# -- fuzzing: binary ------------------------------------------------------------

int16 = st.integers(-32768, 32767)
records = st.builds(
    lambda unit, seq, t, acc, gyr: dict(unit=unit, seq=seq, t_us=t, acc=acc, gyr=gyr),
    st.integers(0, 255),
    st.integers(0, 65535),
    st.one_of(st.none(), st.integers(0, 2**32 - 1)),
    st.tuples(int16, int16, int16),
    st.tuples(int16, int16, int16),
)


def _as_record(f: dict[str, object]) -> RawRecord:
    return RawRecord(f["seq"], f["t_us"], f["acc"], f["gyr"], f["unit"])  # type: ignore[arg-type]


def _feed_in_pieces(
    parser: FrameParser | CsvLineParser, data: bytes, cuts: list[int]
) -> list[RawRecord]:
    out: list[RawRecord] = []
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    for a, b in itertools.pairwise(points):
        out += parser.feed(data[a:b])
    return out


@given(st.binary(max_size=2000), st.lists(st.integers(0, 10_000), max_size=8))
def test_fuzz_frames_random_bytes_never_crash(data: bytes, cuts: list[int]) -> None:
    p = FrameParser()
    out = _feed_in_pieces(p, data, cuts)
    p.end()
    assert p.pending == 0
    assert all(isinstance(r, RawRecord) for r in out)
    # A record needs a whole frame with its CRC: never more records than frames fit.
    assert len(out) <= len(data) // FRAME_V1


# One item of a stream: an intact frame, a damaged one, a cut one, or garbage.
item = st.one_of(
    st.tuples(st.just("good"), records),
    st.tuples(
        st.just("flip"),
        records,
        st.lists(st.integers(0, FRAME_V1 * 8 - 1), min_size=1, max_size=6, unique=True),
    ),
    st.tuples(st.just("cut"), records, st.integers(1, FRAME_V1 - 1)),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=60)),
    st.tuples(st.just("sync_garbage"), st.binary(max_size=8)),
)


@given(st.lists(item, max_size=40), st.lists(st.integers(0, 10_000), max_size=10))
def test_fuzz_frames_stream(items: list[tuple], cuts: list[int]) -> None:  # type: ignore[type-arg]
    stream = bytearray()
    expected: list[RawRecord] = []
    for it in items:
        kind = it[0]
        if kind == "good":
            stream += encode_frame(**it[1])
            expected.append(_as_record(it[1]))
        elif kind == "flip":
            frame = bytearray(encode_frame(**it[1]))
            for bit in it[2]:
                frame[bit // 8] ^= 1 << (bit % 8)
            stream += frame
        elif kind == "cut":
            stream += encode_frame(**it[1])[: it[2]]
        elif kind == "garbage":
            stream += it[1]
        else:  # a sync with a plausible length, then noise: a frame that never was
            stream += SYNC + bytes([21, 1]) + it[1]
    p = FrameParser()
    out = _feed_in_pieces(p, bytes(stream), cuts)
    assert p.pending <= MAX_BODY + HEADER + CRC_SIZE
    # Exactly the intact frames, in order: none lost, none from the damage.
    assert out == expected


@given(records, st.integers(0, 255), st.integers(1, 255))
def test_fuzz_frames_any_single_byte_change_is_refused(
    fields: dict[str, object], at: int, xor: int
) -> None:
    frame = bytearray(encode_frame(**fields))  # type: ignore[arg-type]
    frame[at % len(frame)] ^= xor
    assert FrameParser().feed(bytes(frame)) == []


def test_length_bounds() -> None:
    assert MAX_BODY < 256


# -- CSV -------------------------------------------------------------------------


def test_csv_lines() -> None:
    p = CsvLineParser()
    out = p.feed(
        b"MPU6050 ready\r\n"
        b"1,100,0.1,-0.2,9.81,0,0,1e-3\r\n"
        b"2,,1,2,3,4,5,6\n"
        b"3,300,nan,0,0,0,0,0\n"
        b"4,400,1e999,0,0,0,0,0\n"
        b"5,500,1,2,3\n"
        b"\n"
    )
    assert [r.seq for r in out] == [1, 2]
    assert out[0].acc == (0.1, -0.2, 9.81) and out[0].gyr == (0.0, 0.0, 0.001)
    assert out[1].t_us is None
    assert p.counts == {"malformed": 3, "bad_value": 1}


def test_csv_checksum() -> None:
    line = format_csv_line(7, 70, (0.5, 0.25, 9.75), (0.0, 0.125, -1.0), checksum=True)
    assert line.startswith(b"7,70,0.5,0.25,9.75,0.0,0.125,-1.0*")
    rec = parse_csv_line(line.rstrip(b"\n"))
    assert isinstance(rec, RawRecord) and rec.seq == 7
    assert parse_csv_line(line.rstrip(b"\n").replace(b"9.75", b"9.76")) == "bad_checksum"
    assert parse_csv_line(b"7,70,0,0,0,0,0,0", require_checksum=True) == "missing_checksum"


def test_csv_overlong_line_is_dropped_to_its_end() -> None:
    p = CsvLineParser()
    assert p.feed(b"9" * 300) == []
    assert p.feed(b"9" * 300 + b"\n1,1,0,0,0,0,0,0\n")[0].seq == 1
    assert p.counts["line_too_long"] == 1


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
csv_fields = st.tuples(
    st.integers(0, 2**40),
    st.one_of(st.none(), st.integers(0, 2**32 - 1)),
    st.tuples(finite, finite, finite),
    st.tuples(finite, finite, finite),
)


@given(st.binary(max_size=2000), st.lists(st.integers(0, 10_000), max_size=8), st.booleans())
def test_fuzz_csv_random_bytes_never_crash(data: bytes, cuts: list[int], req: bool) -> None:
    p = CsvLineParser(require_checksum=req)
    out = _feed_in_pieces(p, data, cuts)
    p.end()
    assert p.pending == 0
    for r in out:
        assert all(math.isfinite(v) for v in (*r.acc, *r.gyr))
    assert len(out) <= data.count(b"\n")


csv_item = st.one_of(
    st.tuples(st.just("good"), csv_fields),
    st.tuples(
        st.just("foreign"), csv_fields, st.integers(0, 10_000), st.sampled_from(b"#?~xZ\xff*")
    ),
    st.tuples(
        st.just("flip"),
        csv_fields,
        st.lists(st.integers(0, 10_000), min_size=1, max_size=6, unique=True),
    ),
    st.tuples(st.just("cut"), csv_fields, st.integers(0, 10_000)),
    st.tuples(st.just("garbage"), st.binary(max_size=60)),
)


@given(
    st.lists(csv_item, max_size=30), st.lists(st.integers(0, 10_000), max_size=10), st.booleans()
)
def test_fuzz_csv_stream(items: list[tuple], cuts: list[int], checksum: bool) -> None:  # type: ignore[type-arg]
    """Damaged lines: with the CRC, never a record; without, a foreign byte is
    still refused. Intact lines among newline-ended garbage always come out."""
    stream = bytearray()
    expected: list[tuple[int, int | None, tuple[float, ...], tuple[float, ...]]] = []
    for it in items:
        kind = it[0]
        if kind == "garbage":
            # garbage ends at a newline and is never a number line (a '#' in it)
            stream += it[1].replace(b"\n", b"") + b"#\n"
            continue
        seq, t, acc, gyr = it[1]
        line = bytearray(format_csv_line(seq, t, acc, gyr, checksum=checksum))
        body = len(line) - 1  # before the newline
        if kind == "good":
            expected.append((seq, t, acc, gyr))
        elif kind == "foreign":
            if line[it[2] % body] == it[3]:
                continue  # the same byte: nothing changed
            line[it[2] % body] = it[3]
        elif kind == "flip":
            if not checksum:
                continue  # without a CRC a changed digit is undetectable (documented)
            for bit in it[2]:
                line[(bit // 8) % body] ^= 1 << (bit % 8)
            line = line[:body].replace(b"\n", b"") + b"\n"
            if line == format_csv_line(seq, t, acc, gyr, checksum=checksum):
                continue  # flips that cancelled out
        else:  # cut short, then the next line starts
            if not checksum:
                continue
            line = line[: it[2] % body] + b"\n"
        stream += line
    p = CsvLineParser(require_checksum=checksum)
    out = _feed_in_pieces(p, bytes(stream), cuts)
    assert [(r.seq, r.t_us, r.acc, r.gyr) for r in out] == expected


def test_regression_a_sync_at_the_end_of_a_bad_frame_is_kept() -> None:
    """Found by the thorough profile: a bad frame ending a read, the next frame's
    first sync byte its last byte; that byte must not be skipped with it."""
    f = encode_frame(unit=0, seq=0, t_us=None, acc=(0, 0, 0), gyr=(0, 0, 0))
    stream = f[:20] + f[:20] + f[:27] + f + b"\0" * 9 + f + f
    p = FrameParser()
    out = p.feed(stream[:68]) + p.feed(stream[68:])
    assert len(out) == 3
