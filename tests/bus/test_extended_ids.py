"""Extended (29-bit) CAN IDs end to end: the shipped bus layouts moved onto extended IDs replay, run live and
check E2E exactly as on their standard IDs; a standard and an extended ID of the same number stay two messages.

The extended layouts are the packaged DBCs with each message's ID written as ``id | 0x80000000`` (in decimal,
as DBC files mark an extended ID); their logs are the standard layout's logs with each ID written in 8 hex
digits (candump's extended form), the payloads unchanged. (``motoekf simulate --config`` cannot write an
extended layout yet: sim/ride_simulator.py looks messages up by plain frame ID.)
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from pathlib import Path

import can
import pytest

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.frame_decoder import FrameDecoder
from motoekf.cli import main
from motoekf.config import REPO_ROOT, load_config
from motoekf.offline.jit_compiler import numba_missing_reason
from motoekf.service.live_service import AttitudeService, bus_filters
from motoekf.sim.ride_simulator import simulate, write_candump, write_candump_for_config
from synthetic_frames import steady_turn_frames
from test_back_to_back import check_back_to_back

CONFIGS = REPO_ROOT / "config"
EXTENDED_FLAG = 0x80000000  # cantools (and DBC files): an extended ID is id | 0x80000000
DBCS = REPO_ROOT / "dbc"


# --- building the layouts ---------------------------------------------------------------------------------
def moved_dbc_text(text: str, keys: dict[int, int]) -> str:
    """A DBC's text with the messages of the standard IDs in ``keys`` moved to their new DBC IDs (a frame key:
    id | 0x80000000 for an extended one), in every BO_, CM_ BO_/SG_, BA_ ... BO_ and VAL_ line."""
    def move(m: re.Match) -> str:
        number = int(m[2])
        return f"{m[1]} {keys[number]}" if number in keys else m[0]

    return re.sub(r"\b(BO_|SG_|VAL_) (\d+)\b", move, text)


def extended_layout(tmp: Path, config_name: str, dbc_name: str, keys: dict[int, int] | None = None) -> Path:
    """A config beside its DBC in ``tmp``: the shipped one with the messages of ``keys`` moved (default: every
    message to the extended ID of the same number)."""
    text = (DBCS / dbc_name).read_text(encoding="latin-1")  # byte for byte (mm710_abs.dbc has cp1252 units)
    if keys is None:
        keys = {int(n): int(n) | EXTENDED_FLAG for n in re.findall(r"^BO_ (\d+) ", text, flags=re.M)}
    ext_dbc = tmp / dbc_name.replace(".dbc", "_ext.dbc")
    ext_dbc.write_text(moved_dbc_text(text, keys), encoding="latin-1")
    config = tmp / config_name
    original = (CONFIGS / config_name).read_text()
    assert f"dbc: {dbc_name}" in original
    config.write_text(original.replace(f"dbc: {dbc_name}", f"dbc: {ext_dbc.name}"))
    return config


def moved_log(src: Path, dst: Path, keys: dict[int, int]) -> None:
    """A candump -L log with the frames of the standard IDs in ``keys`` on their new keys (8 hex digits when
    extended, as candump writes a 29-bit ID)."""
    out = []
    for line in src.read_text().splitlines(keepends=True):
        head, ident, rest = re.match(r"(\(\S+\) \S+ )([0-9A-Fa-f]+)(#.*\n?)", line).groups()
        key = keys.get(int(ident, 16)) if len(ident) == 3 else None
        if key is not None:
            ident = f"{key & 0x1FFFFFFF:08X}" if key & EXTENDED_FLAG else f"{key:03X}"
        out.append(head + ident + rest)
    dst.write_text("".join(out))


def all_extended(config) -> dict[int, int]:
    """Every message of a standard layout's DBC -> the extended ID of its number."""
    return {m.frame_id: m.frame_id | EXTENDED_FLAG for m in config.db.messages}


@pytest.fixture(scope="module")
def default_layouts(tmp_path_factory):
    """(standard config, its log; extended config, its log) of a 20 s urban ride on the motoekf bus."""
    tmp = tmp_path_factory.mktemp("ext")
    (tmp / "std").mkdir()
    (tmp / "ext").mkdir()
    std_config = CONFIGS / "motoekf.yaml"
    std_log, ext_log = tmp / "std" / "ride.log", tmp / "ext" / "ride.log"
    write_candump(simulate("urban", duration_s=20.0, seed=4), std_log)
    ext_config = extended_layout(tmp / "ext", "motoekf.yaml", "motoekf.dbc")
    moved_log(std_log, ext_log, all_extended(load_config(std_config)))
    return std_config, std_log, ext_config, ext_log


def replay_csv(log: Path, config: Path, *options: str) -> str:
    out = log.with_suffix(".csv")
    assert main(["replay", str(log), "--config", str(config), "--out", str(out), *options]) == 0
    return out.read_text()


# --- replay -------------------------------------------------------------------------------------------------
def test_the_extended_layout_is_extended_and_otherwise_the_same(default_layouts):
    std_config, _, ext_config, ext_log = default_layouts
    std, ext = load_config(std_config), load_config(ext_config)
    for m in std.db.messages:
        e = ext.db.get_message_by_name(m.name)
        assert e.is_extended_frame and not m.is_extended_frame and e.frame_id == m.frame_id
        assert [(s.name, s.start, s.length, s.scale, s.offset, s.minimum, s.maximum) for s in e.signals] == \
            [(s.name, s.start, s.length, s.scale, s.offset, s.minimum, s.maximum) for s in m.signals]
    assert " 00000101#" in ext_log.read_text() and " 101#" not in ext_log.read_text()


@pytest.mark.parametrize("engine", ["python", pytest.param("numba", marks=pytest.mark.numba), "streaming"])
def test_replay_on_extended_ids_writes_the_standard_layouts_csv(default_layouts, engine):
    """The batch path (candump text parsed in bulk; the compiled kernel) and the streaming path (--frames-out)
    give, row for row, the CSV of the same ride on standard IDs; the frames written beside are extended."""
    if engine == "numba" and numba_missing_reason():
        pytest.skip(numba_missing_reason())
    std_config, std_log, ext_config, ext_log = default_layouts
    options = {"python": ["--engine", "python"], "numba": ["--engine", "numba"]}.get(engine, [])
    if engine == "streaming":
        std_out, ext_out = std_log.with_suffix(".out.log"), ext_log.with_suffix(".out.log")
        options_std, options_ext = ["--frames-out", str(std_out)], ["--frames-out", str(ext_out)]
    else:
        options_std = options_ext = options
    std_csv = replay_csv(std_log, std_config, *options_std)
    ext_csv = replay_csv(ext_log, ext_config, *options_ext)
    assert ext_csv == std_csv and ext_csv.count("\n") == 2002
    valid = [int(row.split(",")[7]) & 1 for row in ext_csv.splitlines()[1:]]
    assert sum(valid) > 0.7 * len(valid)
    if engine == "streaming":  # the same frames beside the log's, ours (attitude, diagnostics) on extended IDs too
        moved = std_out.with_suffix(".moved.log")
        moved_log(std_out, moved, all_extended(load_config(std_config)))
        text = ext_out.read_text()
        assert text == moved.read_text() and text.count(" 00000300#") == 2001 and " 300#" not in text
        assert text.count(" 00000301#") >= 19


def test_python_can_logs_carry_the_extended_flag(default_layouts, tmp_path):
    """.blf and .asc logs of the extended ride replay to the CSV of the standard ride's."""
    from motoekf.bus.can_log import read_log

    std_config, std_log, ext_config, ext_log = default_layouts
    for suffix in (".blf", ".asc"):
        csv = {}
        for name, log, config in (("std", std_log, std_config), ("ext", ext_log, ext_config)):
            path = tmp_path / f"{name}{suffix}"
            with can.Logger(str(path)) as writer:
                for t, arb, data, ext in read_log(log):
                    writer.on_message_received(can.Message(timestamp=t, arbitration_id=arb, data=data,
                                                           is_extended_id=ext, channel=0))
            csv[name] = replay_csv(path, config)
        assert csv["ext"] == csv["std"] and csv["ext"].count("\n") == 2002, suffix


def test_calibrate_reads_extended_ids(default_layouts, capsys):
    """`motoekf calibrate` goes through the pipeline's frame entry: the same answer on either layout."""
    std_config, std_log, ext_config, ext_log = default_layouts
    said = []
    for log, config in ((std_log, std_config), (ext_log, ext_config)):
        rc = main(["calibrate", str(log), "--config", str(config)])
        out = capsys.readouterr()
        said.append((rc, out.out.replace(str(log.parent), "DIR"), out.err.replace(str(log.parent), "DIR")))
    assert said[0] == said[1]
    assert "KeyError" not in said[1][2]


# --- a standard and an extended ID of the same number -----------------------------------------------------
@pytest.fixture(scope="module")
def mixed(tmp_path_factory, default_layouts):
    """IMU_ACCEL (the trigger) moved to the extended ID 0x100, beside IMU_GYRO on the standard 0x100."""
    tmp = tmp_path_factory.mktemp("mixed")
    keys = {0x101: 0x100 | EXTENDED_FLAG}
    config = extended_layout(tmp, "motoekf.yaml", "motoekf.dbc", keys)
    log = tmp / "ride.log"
    moved_log(default_layouts[1], log, keys)
    return config, log


def test_standard_and_extended_0x100_decode_to_their_own_messages(mixed, default_layouts):
    config = load_config(mixed[0])
    gyro = config.db.get_message_by_frame_id(0x100)
    accel = config.db.get_message_by_frame_id(0x100 | EXTENDED_FLAG)
    assert (gyro.name, accel.name) == ("IMU_GYRO", "IMU_ACCEL")
    dec = FrameDecoder(config)
    assert dec.keys(0x100) == ("gyro_x", "gyro_y", "gyro_z")
    assert dec.keys(0x100 | EXTENDED_FLAG) == ("accel_x", "accel_y", "accel_z")
    g = gyro.encode({"GyroX": 10.0, "GyroY": -20.0, "GyroZ": 30.0, "GyroCounter": 1})
    a = accel.encode({"AccelX": 1.0, "AccelY": -2.0, "AccelZ": 9.5, "AccelCounter": 1})
    assert dec.decode(0x100, g) == pytest.approx((0.17453292519943295, -0.3490658503988659, 0.5235987755982988))
    assert dec.decode(0x100, a, is_extended=True) == pytest.approx((1.0, -2.0, 9.5))
    assert dec.decode(0x100 | EXTENDED_FLAG, a) == pytest.approx((1.0, -2.0, 9.5))  # a frame key: the same
    assert dec.decode(0x101, a) is None and dec.decode(0x100, g, is_extended=True) is not None
    filters = {(f["can_id"], f["extended"]): f["can_mask"] for f in bus_filters(config)}
    assert filters[(0x100, False)] == 0x7FF and filters[(0x100, True)] == 0x1FFFFFFF and (0x101, False) not in filters
    pipeline = AttitudePipeline(config)
    assert pipeline.assembler.trigger_id == 0x100 | EXTENDED_FLAG
    assert pipeline.process(1.0, 0x100, g) is None  # the gyro frame does not trigger a step
    assert pipeline.process(1.001, 0x100, a, True) is not None


def test_mixed_layout_replays_like_the_standard_one(mixed, default_layouts):
    config, log = mixed
    std_config, std_log = default_layouts[:2]
    assert " 00000100#" in log.read_text() and " 100#" in log.read_text()
    for engine in ("python", "numba"):
        if engine == "numba" and numba_missing_reason():
            continue
        assert replay_csv(log, config, "--engine", engine) == replay_csv(std_log, std_config, "--engine", engine)


def test_a_reload_onto_extended_ids_starts_the_inputs_afresh(default_layouts):
    """The same input messages moved to extended IDs: the assembler's state is not taken over (its action table
    is by frame key), the filters' state is."""
    std_config, std_log, ext_config, _ = default_layouts
    old, new = AttitudePipeline(load_config(std_config)), AttitudePipeline(load_config(ext_config))
    taken = new.adopt_state(old)
    assert "assembler" not in taken and "bias_ekf" in taken
    msg = new.config.db.get_message_by_name("IMU_ACCEL")
    data = msg.encode({"AccelX": 0.0, "AccelY": 0.0, "AccelZ": 9.8, "AccelCounter": 0})
    assert new.process(1.0, msg.frame_id, data, True) is not None


# --- live ---------------------------------------------------------------------------------------------------
FOREIGN = b"\xee" * 8  # the payload of the frames another sender puts on our output IDs


def run_service(config, send: list[can.Message], wait_for_samples: int) -> tuple[AttitudeService, list[can.Message]]:
    """The service on a python-can virtual bus (diagnostics every 0.05 s): ``send`` played in from another bus
    object; what the service sent (frames on 0x300 and up, less the FOREIGN ones)."""
    channel = f"ext-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel, bus_options={}, diagnostics_period_s=0.05)
    service = AttitudeService(cfg)
    thread = threading.Thread(target=service.run, kwargs={"install_signals": False})
    thread.start()
    bike = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        deadline = time.monotonic() + 10
        while service.bus is None and time.monotonic() < deadline:
            time.sleep(0.005)
        for m in send:
            bike.send(m)
        deadline = time.monotonic() + 30
        while service.pipeline.stats.samples < wait_for_samples and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        service.request_stop()
        thread.join(10)
    got = []
    while (m := listener.recv(0.05)) is not None:
        if m.arbitration_id >= 0x300 and bytes(m.data) != FOREIGN:
            got.append(m)
    bike.shutdown()
    listener.shutdown()
    assert not thread.is_alive()
    return service, got


def test_live_service_takes_and_sends_extended_frames_on_a_virtual_bus(default_layouts):
    """Extended input frames in, extended attitude and diagnostics frames out; the same numbers on standard IDs
    (and on our own output IDs) are other messages: the bus filters keep them from the service."""
    config = load_config(default_layouts[2])
    std_db = load_config(default_layouts[0]).db
    ride = steady_turn_frames(std_db, 1.0)
    send = []
    for m in ride:
        send.append(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data,
                                is_extended_id=True))
        send.append(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data,
                                is_extended_id=False))  # not an input of this layout
    send.append(can.Message(timestamp=1002.0, arbitration_id=0x300, data=FOREIGN, is_extended_id=False))
    send.append(can.Message(timestamp=1002.0, arbitration_id=0x300, data=FOREIGN, is_extended_id=True))
    service, got = run_service(config, send, 100)
    attitude = [m for m in got if m.arbitration_id == 0x300]
    msg = config.db.get_message_by_name("MOTOEKF_ATTITUDE")
    answers = [m for m in attitude if not msg.decode(m.data, decode_choices=False)["ImuStale"]]
    assert len(answers) == 100 and all(m.is_extended_id for m in attitude)
    assert [m.data[7] for m in answers] == list(range(100))  # AttitudeCounter: one frame per step, in order
    diagnostics = [m for m in got if m.arbitration_id == 0x301]
    assert diagnostics and all(m.is_extended_id for m in got)
    c = service.pipeline.decoder.counters
    assert c.decoded == len(ride) and c.ignored == 0  # the standard copies never reached the decoder
    assert service.counters.foreign_output_frames == 1  # only the extended 0x300: ours


def test_e2e_on_extended_ids_live_and_replayed(tmp_path):
    """The MM7.10 layout (CRC, alive counter, status on the three IMU frames) moved to extended IDs: a ride with
    corrupted, lost and duplicated IMU frames gives the standard layout's CSV and E2E counts, and the live
    service on a virtual bus sends exactly the replay's attitude frames."""
    std_config = CONFIGS / "mm710_abs.yaml"
    std = load_config(std_config)
    clean, std_log, ext_log = tmp_path / "clean.log", tmp_path / "std.log", tmp_path / "ext.log"
    write_candump_for_config(simulate("circuit", duration_s=25.0, seed=4), clean, std)
    imu = {r.frame_id for r in std.imu.values()}
    lines = clean.read_text().splitlines(keepends=True)
    t0 = float(lines[0].split()[0][1:-1])
    faulty = []
    for line in lines:
        stamp, iface, frame = line.split()
        ident, _, data = frame.partition("#")
        dt = float(stamp[1:-1]) - t0
        if int(ident, 16) in imu and 15.0 <= dt < 15.01:
            continue  # lost
        if int(ident, 16) in imu and 16.0 <= dt < 16.05:
            data = data[:6] + f"{int(data[6:8], 16) ^ 0x40:02X}" + data[8:]  # a bit of byte 3 flipped: bad CRC
        faulty.append(f"{stamp} {iface} {ident}#{data}\n")
        if int(ident, 16) in imu and 17.0 <= dt < 17.01:
            faulty.append(faulty[-1])  # duplicated
    std_log.write_text("".join(faulty))
    ext_config = extended_layout(tmp_path, "mm710_abs.yaml", "mm710_abs.dbc")
    moved_log(std_log, ext_log, all_extended(std))
    for engine in ("python", "numba"):
        if engine == "numba" and numba_missing_reason():
            continue
        assert replay_csv(ext_log, ext_config, "--engine", engine) == replay_csv(std_log, std_config, "--engine",
                                                                                 engine)
    live, replay, std_replay = {}, {}, {}
    config = load_config(ext_config)
    check_back_to_back(config, ext_log, live, replay)
    keys = ("E2eCounterErrors", "E2eCrcErrors", "E2eStatusErrors", "FramesReceived")
    pipeline = AttitudePipeline(std)
    from motoekf.bus.can_log import read_log

    for f in read_log(std_log):
        pipeline.process(*f)
    std_replay = pipeline.counters()
    assert {k: live[k] for k in keys} == {k: replay[k] for k in keys} == {k: std_replay[k] for k in keys}
    assert replay["E2eCrcErrors"] >= 10 and replay["E2eCounterErrors"] >= 2


class RecordingBus:
    """Takes what the service sends; receives nothing (the test hands frames to handle_message itself)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append(msg)

    def recv(self, timeout=None):
        return None

    def shutdown(self) -> None:
        pass


def test_our_own_extended_frames_echoed_back_are_not_foreign(default_layouts):
    """An interface that echoes what we sent (without is_rx=False; udp_multicast does, socketcan and virtual as
    the service opens them never hand our frames back): recognised as ours by ID, kind and payload."""
    config = dataclasses.replace(load_config(default_layouts[2]), interface="udp_multicast")
    bus = RecordingBus()
    service = AttitudeService(config, bus_factory=lambda c: bus)
    service.bus = bus
    for m in steady_turn_frames(load_config(default_layouts[0]).db, 0.1):
        service.handle_message(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data,
                                           is_extended_id=True))
    ours = bus.sent[-1]
    assert ours.arbitration_id == 0x300 and ours.is_extended_id and len(bus.sent) == 10
    ignored = service.pipeline.decoder.counters.ignored
    service.handle_message(can.Message(arbitration_id=0x300, data=ours.data, is_extended_id=True))  # our echo
    assert service.counters.foreign_output_frames == 0
    assert service.pipeline.decoder.counters.ignored == ignored + 1
    service.handle_message(can.Message(arbitration_id=0x300, data=ours.data, is_extended_id=False))  # not ours
    assert service.counters.foreign_output_frames == 0  # a standard 0x300 is another message (no input either)
    other = bytes([ours.data[0] ^ 1]) + bytes(ours.data[1:])
    service.handle_message(can.Message(arbitration_id=0x300, data=other, is_extended_id=True))
    assert service.counters.foreign_output_frames == 1
