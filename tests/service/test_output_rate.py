"""The attitude output is rate-bounded: on average at most one frame per half the attitude message's cycle time,
two at once (bus time), so a babbling trigger does not make the service babble, while a jittered 100 Hz ride (late
frames included) is answered step for step."""

from __future__ import annotations

import dataclasses
import math
import random
import threading
import time

import can
import pytest

from motoekf.bus.attitude_frames import (
    ATTITUDE_BURST,
    DEFAULT_ATTITUDE_CYCLE_S,
    MIN_PERIOD_FACTOR,
    AttitudeFrameEncoder,
    OutputPacer,
    attitude_cycle_s,
)
from motoekf.config import DEFAULT_CONFIG, DEFAULT_DBC, ConfigError, load_config
from motoekf.service.live_service import AttitudeService
from synthetic_frames import steady_turn_frames

CYCLE_ATTRIBUTE = '''BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 768 {ms};
'''


@pytest.fixture(scope="module")
def config():
    return dataclasses.replace(load_config(DEFAULT_CONFIG), settle_s=1.0)


def with_cycle_time(tmp_path, ms: int):
    """The default config on a copy of its DBC whose MOTOEKF_ATTITUDE has GenMsgCycleTime ``ms``."""
    dbc = tmp_path / "cycle.dbc"
    dbc.write_text(DEFAULT_DBC.read_text() + "\n" + CYCLE_ATTRIBUTE.format(ms=ms))
    path = tmp_path / "cycle.yaml"
    path.write_text(DEFAULT_CONFIG.read_text().replace("dbc: motoekf.dbc", f"dbc: {dbc.name}"))
    return load_config(path)


def flood(db, t0: float, n: int, seconds: float) -> list[can.Message]:
    """n IMU_ACCEL (trigger) frames evenly within ``seconds`` of frame time from t0: a babbling IMU."""
    accel = db.get_message_by_name("IMU_ACCEL")
    data = accel.encode({"AccelX": 0.1, "AccelY": 4.9, "AccelZ": 8.5, "AccelCounter": 3})
    return [can.Message(timestamp=t0 + seconds * k / n, arbitration_id=accel.frame_id, data=data,
                        is_extended_id=False) for k in range(n)]


def serve_on_virtual_bus(config, frames: list[can.Message]) -> tuple[AttitudeService, list[can.Message]]:
    """The service in a thread on a python-can virtual bus; ``frames`` sent in with their own timestamps (bus
    time); returns the service and the attitude frames it sent."""
    channel = f"rate-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel, bus_options={})
    service = AttitudeService(cfg)
    thread = threading.Thread(target=service.run, kwargs={"install_signals": False})
    thread.start()
    bike = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel)
    n_triggers = sum(m.arbitration_id == config.trigger_id for m in frames)
    try:
        deadline = time.monotonic() + 10
        while service.bus is None and time.monotonic() < deadline:
            time.sleep(0.005)
        for m in frames:
            bike.send(m)
        deadline = time.monotonic() + 60
        while service.pipeline.stats.samples < n_triggers and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        service.request_stop()
        thread.join(10)
    got = []
    while (m := listener.recv(0.05)) is not None:
        if m.arbitration_id == config.db.get_message_by_name(config.attitude_message).frame_id:
            got.append(m)
    bike.shutdown()
    listener.shutdown()
    assert service.pipeline.stats.samples == n_triggers
    return service, got


def test_a_babbling_trigger_is_answered_at_most_once_per_half_cycle(config):
    """1 s of a normal ride, 5000 trigger frames within 0.5 s, 1 s of normal ride: the flood gets at most
    0.5 s / 5 ms + 2 (the burst) attitude frames, the ride around it one per step; the rest is counted."""
    ride = steady_turn_frames(config.db, 1.0, t0=1000.0)
    babble = flood(config.db, 1001.0, 5000, 0.5)
    after = steady_turn_frames(config.db, 1.0, t0=1001.51)
    service, got = serve_on_virtual_bus(config, ride + babble + after)
    c = service.counters
    min_period = MIN_PERIOD_FACTOR * DEFAULT_ATTITUDE_CYCLE_S
    bound = (babble[-1].timestamp - babble[0].timestamp) / min_period + ATTITUDE_BURST
    assert ATTITUDE_BURST == 2
    steps_sent = c.attitude_sent - c.heartbeats_sent
    flood_sent = steps_sent - 200  # both normal seconds: one frame per step (below)
    assert 0.9 * bound <= flood_sent <= bound
    assert c.attitude_suppressed == 5000 - flood_sent == service.counter_totals()["AttitudeSuppressed"]
    assert len(got) == c.attitude_sent  # what it counted as sent reached the bus
    counters = [m.data[7] for m in got]  # AttitudeCounter: +1 per frame sent, none skipped for held-back steps
    assert counters == [k % 256 for k in range(len(got))]
    assert "attitude frames held back" in service.status_line()


def test_a_jittered_100_hz_ride_is_answered_step_for_step(config):
    """Every frame of a 100 Hz ride arriving up to 2.4 ms early or late (just inside a quarter cycle), and one
    trigger in 50 a further 8 ms late (next to the following one): each step sends its attitude frame."""
    rng = random.Random(5)
    frames = steady_turn_frames(config.db, 10.0, t0=1000.0)
    late = 0
    for m in frames:
        m.timestamp += rng.uniform(-0.0024, 0.0024)
        if m.arbitration_id == config.trigger_id and rng.random() < 0.02:
            m.timestamp += 0.008
            late += 1
    frames.sort(key=lambda m: m.timestamp)  # in arrival order, as a bus delivers them
    triggers = [m.timestamp for m in frames if m.arbitration_id == config.trigger_id]
    gaps = [b - a for a, b in zip(triggers, triggers[1:], strict=False)]
    assert late >= 10 and sum(g < 0.005 for g in gaps) >= 5  # the jitter is real: pairs closer than 5 ms
    service, got = serve_on_virtual_bus(config, frames)
    c = service.counters
    assert c.attitude_suppressed == 0 and c.attitude_sent - c.heartbeats_sent == len(triggers) == 1000


def test_the_cycle_time_comes_from_the_dbc_else_the_config(tmp_path, config):
    enc = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals)
    assert enc.cycle_s == DEFAULT_ATTITUDE_CYCLE_S == config.attitude_cycle_s == 0.01
    assert enc.pacer.min_period_s == pytest.approx(0.005)
    assert AttitudeFrameEncoder(config.db, config.attitude_message, cycle_s=0.04).pacer.min_period_s == 0.02
    dbc_cycle = with_cycle_time(tmp_path, 20)
    message = dbc_cycle.db.get_message_by_name("MOTOEKF_ATTITUDE")
    assert attitude_cycle_s(message, 0.04) == 0.02  # the DBC's GenMsgCycleTime wins over the config's
    assert attitude_cycle_s(dbc_cycle.db.get_message_by_name("MOTOEKF_DIAG"), 0.04) == 1.0  # the DBC's 1 Hz
    assert attitude_cycle_s(config.db.get_message_by_name("MOTOEKF_ATTITUDE"), 0.04) == 0.04  # none given
    path = tmp_path / "c.yaml"
    path.write_text(DEFAULT_CONFIG.read_text().replace("  diagnostics_period_s: 1.0",
                                                       "  diagnostics_period_s: 1.0\n  attitude_cycle_s: 0.02")
                    .replace("dbc: motoekf.dbc", f"dbc: {DEFAULT_DBC}"))
    assert load_config(path).attitude_cycle_s == 0.02
    path.write_text(path.read_text().replace("attitude_cycle_s: 0.02", "attitude_cycle_s: 0"))
    with pytest.raises(ConfigError, match=r"outputs.attitude_cycle_s: must be > 0"):
        load_config(path)


def test_the_dbc_cycle_time_bounds_the_service(tmp_path):
    """GenMsgCycleTime 20 ms: a flood gets one frame per 10 ms of bus time."""
    config = with_cycle_time(tmp_path, 20)
    babble = flood(config.db, 1000.0, 2000, 0.5)
    service, got = serve_on_virtual_bus(config, babble)
    c = service.counters
    assert 45 <= c.attitude_sent - c.heartbeats_sent <= 0.5 / 0.01 + ATTITUDE_BURST
    assert c.attitude_suppressed + c.attitude_sent - c.heartbeats_sent == 2000


def test_the_pacer_counts_in_bus_time_and_lets_time_run_back():
    strict = OutputPacer(0.005, burst=1)  # one at a time: at least 5 ms apart
    times = (0.0, 0.001, 0.0049, 0.005, 0.012, 0.0121, 0.008, 0.0095, 0.0131, 0.02, 0.0201)
    sent = [t for t in times if strict.due(t)]
    # 0.008: before the last frame (a log's out-of-order frame, a clock step): it goes and spacing restarts there
    assert sent == [0.0, 0.005, 0.012, 0.008, 0.0131, 0.02] and strict.suppressed == 5
    assert strict.due(math.nan)  # no time at all: not held back
    pacer = OutputPacer(0.005)  # the default: two at once, one per 5 ms on average
    assert [pacer.due(t) for t in (0.0, 0.0001, 0.0002, 0.0049, 0.0051, 0.0099, 0.0101, 0.03, 0.0301, 0.0302)] == \
        [True, True, False, False, True, False, True, True, True, False]
    flood = [k * 1e-4 for k in range(10_000)]  # 1 s at 10 kHz: at most 1 s / 5 ms + 2
    assert sum(map(OutputPacer(0.005).due, flood)) == 201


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


def test_a_reload_in_a_flood_keeps_the_pacing(config):
    """SIGHUP halfway through a flood: the new encoder paces on from the old one's state (no fresh burst)."""
    bus = RecordingBus()
    service = AttitudeService(load_config(DEFAULT_CONFIG), bus_factory=lambda c: bus)
    service.step()  # opens the bus
    babble = flood(config.db, 1000.0, 2000, 0.2)
    for m in babble[:1000]:
        service.handle_message(m)
    service.request_reload()
    service.step()
    service.wait_for_reload(60)
    service.step()
    assert service.counters.reloads == 1
    for m in babble[1000:]:
        service.handle_message(m)
    one_pacer = OutputPacer(MIN_PERIOD_FACTOR * DEFAULT_ATTITUDE_CYCLE_S)
    expected = sum(one_pacer.due(m.timestamp) for m in babble)
    c = service.counters
    assert c.attitude_sent - c.heartbeats_sent == expected <= 0.2 / 0.005 + ATTITUDE_BURST
    assert c.attitude_suppressed == 2000 - expected
