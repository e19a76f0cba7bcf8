"""``jointflow recover``: a file cut anywhere gives a whole file with every
message of every complete chunk, in order, and nothing invented."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader

from apps.recover import recover
from pipeline import keys
from pipeline.cli import main
from pipeline.mcap_io import McapSink, iter_messages, read_info, stats_from_metadata
from pipeline.messages import ImuSample, encode

KEY = keys.imu("s", "p", "u")


def payload(seq: int) -> bytes:
    return encode(ImuSample(seq * 1000, seq, "u", (0.0, 0.1 * (seq % 5), 9.8), (0.0, 0.0, 0.0)))


def flushed_file(path: Path, n: int = 3000, every: int = 250) -> list[int]:
    """Returns the file size after each flush (the ends of complete chunks)."""
    ends = []
    with McapSink(path, metadata={"jointflow": {"software_version": "t"}}) as sink:
        for seq in range(n):
            sink.write(KEY, payload(seq), seq * 1_000_000)
            if (seq + 1) % every == 0:
                sink.flush()
                ends.append(path.stat().st_size)
    return ends


def test_cut_anywhere(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    ends = flushed_file(src)
    data = src.read_bytes()
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        chunk_ends = [c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes]
    cuts = [ends[0], ends[3] + 17, ends[-1] - 3, len(data) - 40, len(data) // 2]
    cuts += [chunk_ends[0] - 1, chunk_ends[0], chunk_ends[5] - 100]
    for cut_at in cuts:
        cut = tmp_path / f"cut{cut_at}.mcap"
        cut.write_bytes(data[:cut_at])
        r = recover(cut, tmp_path / f"rec{cut_at}.mcap")
        assert not r.complete
        msgs = list(iter_messages(r.output))
        complete_chunks = sum(1 for e in chunk_ends if e <= cut_at)
        assert len(msgs) == 250 * complete_chunks, cut_at
        assert [m.data for m in msgs] == [payload(s) for s in range(len(msgs))]
        info = read_info(r.output)
        assert info.metadata["jointflow"] == {"software_version": "t"}
        assert info.metadata["jointflow.recovered"]["complete"] == "false"
        stats = stats_from_metadata(info.metadata["jointflow.statistics"])
        if msgs:
            assert stats[KEY].messages == len(msgs) and stats[KEY].missed == 0


def test_a_whole_file_is_copied_whole(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    flushed_file(src, n=600)
    r = recover(src, tmp_path / "copy.mcap")
    assert r.complete and r.messages == 600
    assert list(iter_messages(src)) == list(iter_messages(r.output))


def test_the_command(tmp_path: Path, capsys: object) -> None:
    src = tmp_path / "k.mcap"
    data_ends = flushed_file(src, n=1000)
    src.write_bytes(src.read_bytes()[: data_ends[1] + 5])
    assert main(["recover", str(src)]) == 0
    out = tmp_path / "k-recovered.mcap"
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
    assert read_info(out).message_count == 500
    assert main(["recover", str(tmp_path / "missing.mcap")]) == 2
