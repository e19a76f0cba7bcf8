"""Wire formats of an inertial unit on a serial line: binary frames and CSV lines.

No zenoh and no serial port here: bytes in, raw records out, every refused byte
counted by reason. ``drivers/imu.py`` turns the records into ``ImuSample``.

Binary frame, version 1 (docs/imu-frame-format.md is the reference for
firmware writers; all integers little-endian)::

    offset size  field
    0      2     sync  0xA5 0x5A
    2      1     len   bytes from ``ver`` to the last value (21 in version 1;
                       21..64 accepted, extra bytes are ignored)
    3      1     ver   1
    4      1     flags bit 0: the device has no clock (``t_us`` not valid)
    5      1     unit  the unit's number on this line (0..255)
    6      2     seq   uint16, +1 per sample, wraps at 65536
    8      4     t_us  uint32, device microseconds, wraps at 2^32
    12     12    ax ay az gx gy gz   int16 raw counts
    3+len  4     crc   CRC-32 (IEEE 802.3, as zlib.crc32) of bytes 2 .. 3+len-1

CRC-32 rather than CRC-16: a fuzzed or noisy stream offers many candidate
frames, and a 16-bit check would let one in 65 536 corrupted frames through;
32 bits make that one in four billion.

CSV line: ``seq,t_us,ax,ay,az,gx,gy,gz`` then ``\\n`` (``\\r\\n`` accepted), an
empty ``t_us`` when the device has no clock, and an optional checksum suffix
``*XXXXXXXX``: the same CRC-32 as the binary frames, of every byte before the
``*``, in 8 upper-case hex digits. When present it must match; a driver told that its
device always sends it refuses lines without (``missing_checksum``).

Counted reasons (``FrameParser.counts`` / ``CsvLineParser.counts``):
``garbage_bytes`` (bytes outside any frame), ``bad_length`` (a sync followed by
an impossible length), ``bad_crc``, ``truncated`` (a frame cut short by the
start of the next one, or by the end of the stream), ``unknown_version``;
for CSV: ``malformed`` (wrong field count, not a number), ``bad_value`` (a
non-finite number), ``bad_checksum``, ``missing_checksum``, ``line_too_long``.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from collections import Counter
from typing import NamedTuple

SYNC = b"\xa5\x5a"
VERSION = 1
BODY_V1 = 21  # ver .. gz
MIN_BODY = BODY_V1
MAX_BODY = 64
HEADER = 3  # sync + len
CRC_SIZE = 4
FRAME_V1 = HEADER + BODY_V1 + CRC_SIZE  # 28 bytes
FLAG_NO_TIME = 0x01

_BODY = struct.Struct("<BBBHI6h")  # ver flags unit seq t_us ax ay az gx gy gz
_CRC = struct.Struct("<I")
INT16_MIN, INT16_MAX = -32768, 32767


class RawRecord(NamedTuple):
    """One sample as the device sent it: raw counts (binary) or numbers (CSV)."""

    seq: int
    t_us: int | None  # None: the device sends no time
    acc: tuple[float, float, float]
    gyr: tuple[float, float, float]
    unit: int | None = None  # the frame's unit number (binary only)


def crc32(data: bytes | bytearray | memoryview) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


def encode_frame(
    *,
    unit: int,
    seq: int,
    t_us: int | None,
    acc: tuple[int, int, int],
    gyr: tuple[int, int, int],
) -> bytes:
    """One version-1 frame; ``seq`` and ``t_us`` are taken modulo their width."""
    if not 0 <= unit <= 255:
        raise ValueError(f"unit number must be 0..255, got {unit}")
    for v in (*acc, *gyr):
        if not INT16_MIN <= v <= INT16_MAX:
            raise ValueError(f"raw value {v} does not fit int16")
    flags = FLAG_NO_TIME if t_us is None else 0
    body = _BODY.pack(VERSION, flags, unit, seq & 0xFFFF, (t_us or 0) & 0xFFFFFFFF, *acc, *gyr)
    covered = bytes([len(body)]) + body
    return SYNC + covered + _CRC.pack(crc32(covered))


class FrameParser:
    """Incremental parser of binary frames: feed bytes, get the good records.

    Resynchronises by searching for the sync bytes; a frame is emitted only
    when its CRC matches, so a corrupted frame never becomes a sample. After a
    bad frame the search resumes at the first sync inside it (the frame may
    have been cut short by the next one), else just after it.
    """

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.frames = 0
        self._buf = bytearray()

    def feed(self, data: bytes | bytearray | memoryview) -> list[RawRecord]:
        buf = self._buf
        buf += data
        out: list[RawRecord] = []
        pos = 0
        n = len(buf)
        counts = self.counts
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                keep = 1 if n > pos and buf[n - 1] == SYNC[0] else 0
                if n - keep > pos:
                    counts["garbage_bytes"] += n - keep - pos
                pos = n - keep
                break
            if i > pos:
                counts["garbage_bytes"] += i - pos
                pos = i
            if n - pos < HEADER:
                break
            body_len = buf[pos + 2]
            if not MIN_BODY <= body_len <= MAX_BODY:
                counts["bad_length"] += 1
                pos += 1
                continue
            total = HEADER + body_len + CRC_SIZE
            if n - pos < total:
                # Waiting for the rest; but a whole good frame starting inside
                # the span means this one was cut short (or its length damaged):
                # do not hold the good one back.
                j = self._good_frame_inside(pos + 1)
                if j < 0:
                    break
                counts["truncated"] += 1
                pos = j
                continue
            end = pos + HEADER + body_len
            (crc,) = _CRC.unpack_from(buf, end)
            if crc != crc32(memoryview(buf)[pos + 2 : end]):
                j = buf.find(SYNC, pos + 1, pos + total + 1)
                if j >= 0:
                    counts["truncated" if self._plausible(j) else "bad_crc"] += 1
                    pos = j
                else:
                    counts["bad_crc"] += 1
                    pos += total
                    if buf[pos - 1] == SYNC[0]:
                        pos -= 1  # may start a sync whose second byte is still to come
                continue
            ver, flags, unit, seq, t_us, ax, ay, az, gx, gy, gz = _BODY.unpack_from(buf, pos + 3)
            pos += total
            if ver != VERSION:
                counts["unknown_version"] += 1
                continue
            self.frames += 1
            out.append(
                RawRecord(
                    seq=seq,
                    t_us=None if flags & FLAG_NO_TIME else t_us,
                    acc=(ax, ay, az),
                    gyr=(gx, gy, gz),
                    unit=unit,
                )
            )
        del buf[:pos]
        return out

    def _good_frame_inside(self, start: int) -> int:
        """The start of the first complete frame with a good CRC at or after ``start``."""
        buf = self._buf
        n = len(buf)
        j = buf.find(SYNC, start)
        while 0 <= j <= n - (HEADER + MIN_BODY + CRC_SIZE):
            body_len = buf[j + 2]
            end = j + HEADER + body_len
            if MIN_BODY <= body_len <= MAX_BODY and end + CRC_SIZE <= n:
                (crc,) = _CRC.unpack_from(buf, end)
                if crc == crc32(memoryview(buf)[j + 2 : end]):
                    return j
            j = buf.find(SYNC, j + 1)
        return -1

    def _plausible(self, j: int) -> bool:
        """Whether a sync at ``j`` looks like the start of a real frame."""
        buf = self._buf
        if j + 3 >= len(buf):
            return True
        return MIN_BODY <= buf[j + 2] <= MAX_BODY and buf[j + 3] == VERSION

    def end(self) -> None:
        """The stream ended (port closed): count what is left as cut short."""
        if self._buf:
            if self._buf.startswith(SYNC):
                self.counts["truncated"] += 1
            else:
                self.counts["garbage_bytes"] += len(self._buf)
        self._buf.clear()

    @property
    def pending(self) -> int:
        return len(self._buf)


# -- CSV lines ---------------------------------------------------------------

MAX_LINE = 256
_INT = rb"\+?[0-9]{1,20}"
_NUM = rb"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]{1,4})?"
_SP = rb"[ \t]*"
_LINE = re.compile(
    rb"\A" + _SP + rb"(" + _INT + rb")" + _SP + rb"," + _SP + rb"(" + _INT + rb")?" + _SP
    + (rb"," + _SP + rb"(" + _NUM + rb")" + _SP) * 6
    + rb"\Z"
)  # fmt: skip
_HEX8 = re.compile(rb"\A[0-9A-F]{8}\Z")  # upper case only: a flipped case is damage


def format_csv_line(
    seq: int,
    t_us: int | None,
    acc: tuple[float, float, float],
    gyr: tuple[float, float, float],
    *,
    checksum: bool = False,
) -> bytes:
    """One CSV line as a device would print it (floats in shortest round-trip form)."""
    fields = [str(seq), "" if t_us is None else str(t_us)]
    fields += [repr(float(v)) if isinstance(v, float) else str(v) for v in (*acc, *gyr)]
    line = ",".join(fields).encode("ascii")
    if checksum:
        line += b"*%08X" % crc32(line)
    return line + b"\n"


def parse_csv_line(line: bytes, *, require_checksum: bool = False) -> RawRecord | str:
    """A record, or the reason the line is refused."""
    star = line.rfind(b"*")
    if star >= 0:
        digest = line[star + 1 :]
        line = line[:star]
        if not _HEX8.match(digest):
            return "malformed"
        if int(digest, 16) != crc32(line):
            return "bad_checksum"
    elif require_checksum:
        return "missing_checksum"
    m = _LINE.match(line)
    if m is None:
        return "malformed"
    seq_s, t_s, *vals = m.groups()
    nums = [float(v) for v in vals]
    for x in nums:
        if not math.isfinite(x):  # 1e999
            return "bad_value"
    return RawRecord(
        seq=int(seq_s),
        t_us=None if t_s is None else int(t_s),
        acc=(nums[0], nums[1], nums[2]),
        gyr=(nums[3], nums[4], nums[5]),
    )


class CsvLineParser:
    """Incremental parser of CSV lines: feed bytes, get the lines that parse.

    Without the ``*XXXXXXXX`` suffix a line carries no integrity check: a
    changed digit is a valid number. Use the checksum (``require_checksum``) or
    binary frames where that matters; what cannot parse is always refused.
    Garbage spoils at most the line it lands in.
    """

    def __init__(self, *, max_line: int = MAX_LINE, require_checksum: bool = False) -> None:
        self.counts: Counter[str] = Counter()
        self.lines = 0
        self.max_line = max_line
        self.require_checksum = require_checksum
        self._buf = bytearray()
        self._discarding = False  # inside an over-long line: drop to its end

    def feed(self, data: bytes | bytearray | memoryview) -> list[RawRecord]:
        buf = self._buf
        buf += data
        out: list[RawRecord] = []
        start = 0
        while True:
            nl = buf.find(b"\n", start)
            if nl < 0:
                break
            line = bytes(buf[start:nl])
            start = nl + 1
            if self._discarding:
                self._discarding = False
                continue
            if line.endswith(b"\r"):
                line = line[:-1]
            if not line.strip(b" \t\r"):
                continue
            if len(line) > self.max_line:
                self.counts["line_too_long"] += 1
                continue
            rec = parse_csv_line(line, require_checksum=self.require_checksum)
            if isinstance(rec, str):
                self.counts[rec] += 1
            else:
                self.lines += 1
                out.append(rec)
        del buf[:start]
        if len(buf) > self.max_line:
            if not self._discarding:
                self.counts["line_too_long"] += 1
            self._discarding = True
            buf.clear()
        return out

    def end(self) -> None:
        """The stream ended: an unterminated last line is counted as cut short."""
        if self._buf.strip(b" \t\r") and not self._discarding:
            self.counts["truncated"] += 1
        self._buf.clear()
        self._discarding = False

    @property
    def pending(self) -> int:
        return len(self._buf)
