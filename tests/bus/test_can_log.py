"""Log reading: candump -L lines, python-can formats, malformed lines counted with reasons."""

import can
import pytest

from motoekf.bus.can_log import LogFormatError, LogStats, parse_candump_line, read_log


def test_parse_standard_extended_fd_remote_error():
    assert parse_candump_line("(1700000000.010000) can0 100#0A0B") == (1700000000.01, 0x100, b"\x0a\x0b", False)
    assert parse_candump_line("(1.5) vcan0 1ABCDEF0#") == (1.5, 0x1ABCDEF0, b"", True)
    assert parse_candump_line("(2.0) can0 123##1" + "00" * 12) == (2.0, 0x123, bytes(12), False)
    assert parse_candump_line("(2.0) can0 123#R") is None
    assert parse_candump_line("(2.0) can0 20000004#0000000000000000") is None


@pytest.mark.parametrize(
    "line,reason",
    [
        ("garbage", "expected"),
        ("(abc) can0 100#00", "bad timestamp"),
        ("(1.0) can0 100-00", "bad frame"),
        ("(1.0) can0 10#00", "3- or 8-digit"),
        ("(1.0) can0 XYZ#00", "bad CAN ID"),
        ("(1.0) can0 100#0G", "bad data"),
        ("(1.0) can0 100#000", "bad data"),
    ],
)
def test_malformed_lines_raise_with_reason(line, reason):
    with pytest.raises(LogFormatError, match=reason):
        parse_candump_line(line)


def test_read_log_counts_and_skips_malformed(tmp_path):
    p = tmp_path / "x.log"
    p.write_text("(1.0) can0 100#01\nnot a frame\n\n(1.1) can0 101#R\n(1.2) can0 101#0203\n")
    stats = LogStats()
    frames = list(read_log(p, stats))
    assert frames == [(1.0, 0x100, b"\x01", False), (1.2, 0x101, b"\x02\x03", False)]
    assert stats.malformed == 1 and stats.skipped_special == 1 and stats.frames == 2
    assert stats.first_errors[0].startswith(f"{p}:2: expected")


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_python_can_formats_give_the_same_frames(tmp_path, suffix):
    msgs = [can.Message(timestamp=10.0 + i * 0.01, arbitration_id=0x100 + i, data=bytes([i, 2, 3]),
                        is_extended_id=False) for i in range(5)]
    path = tmp_path / f"x{suffix}"
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    frames = list(read_log(path))
    assert [(f[1], f[2]) for f in frames] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
    # .asc and .blf may store times relative to the start of the file: compare intervals
    assert [f[0] - frames[0][0] for f in frames] == pytest.approx([m.timestamp - 10.0 for m in msgs], abs=1e-5)
