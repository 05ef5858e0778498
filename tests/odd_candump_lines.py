"""candump -L lines of every kind the streaming reader tells apart (tests of the bulk reader)."""

# every kind of line the streaming reader distinguishes, and forms only its parser accepts
ODD_LINES = [
    "(1700000000.000100) can0 100#0A0B0C0D0E0F1011",
    "(1700000000.000200) can0 101#0a0b0c0d0e0f1011",  # lowercase hex
    "",  # blank
    "   ",
    "# a comment",
    "  # an indented comment",
    "(1700000000.000300) can0 123#R",  # remote
    "(1700000000.000301) can0 123#r8",
    "(1700000000.000400) can0 20000004#0000000000000000",  # error frame
    "(1700000000.000500) can0 1ABCDEF0#DEADBEEF",  # extended
    "(1700000000.000600) can0 1ABCDEF0#",  # extended, no data
    "(1700000000.000700) can0 123##1" + "00" * 12,  # CAN FD, 12 bytes
    "(1700000000.000800) can0 123##1" + "AB" * 64,  # CAN FD, 64 bytes
    "(1700000000.000900) can0 100#000",  # odd data: malformed
    "(1700000000.001000) can0 100#0G",  # bad data
    "(1700000000.001100) can0 XYZ#00",  # bad ID
    "(1700000000.001200) can0 10#00",  # 2-digit ID
    "(abc) can0 100#00",  # bad timestamp
    "(abc) can0 555#00",  # bad timestamp on a filtered ID: filtered, not malformed
    "(1.0) can0 555#0G",  # bad data on a filtered ID: filtered
    "garbage",
    "(1700000000.001300)  can0  100#0102030405060708",  # two spaces
    "(1700000000.001400)\tcan0\t101#0102030405060708",  # tabs
    "(1700000000.001500) can0 0x1#00",  # int('0x1', 16) is valid
    "(1.5) can0 100#0102030405060708",  # short timestamp
    "(17e8) can0 100#0102030405060708",  # exponent
    "(1700000000.001600) can0 100#01020304050607080910",  # 10 bytes, classic syntax
    "(1700000000.001700) can0 100#0102030405060708 extra",
    "(1700000000.001800) can0 110#0102",  # wrong length for the decoder
    "(1700000000.001900) can0 100#0102030405060708 ä",  # non-ASCII
    "(1700000000.002100) can0 100#0102030405060708 R",  # python-can's direction field
    "(1700000000.002200) can0 101#0102030405060708 T",
    " (1700000000.002300)  can0  100   [8]  01 02 03 04 05 06 07 08",  # plain candump -ta output
    " (1700000000.002400)  can0  1ABCDEF0   [2]  01 02",
    " (1700000000.002500)  can0  123   [0]  remote request",
    " (1700000000.002600)  can0  100   [8]  01 02 03",  # too few bytes
    "(1700000000.002700) can0 100#" + "00" * 300,  # overlong: not a frame
    "(1700000000.002800) can0 100#0102030405060708",
    "(9999999999999999.9) can0 100#0102030405060708",  # 17 digits: beyond the exact fast path
    "(0000000000.000001) can0 111#0102030405060708",
    "(1700000000.002000) can0 100#0102030405060708\r",  # CR LF
]
