"""The live service on fake and python-can `virtual` buses: outputs, bad input, dropouts, bus trouble."""

from __future__ import annotations

import dataclasses
import errno
import math
import random
import socket
import threading
import time

import can
import pytest

from motoekf.attitude_pipeline import IMU_STALE, SPEED_STALE, VALID
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.service.live_service import AttitudeService, bus_filters
from motoekf.service.sd_notify import SystemdNotifier
from synthetic_frames import steady_turn_frames


@pytest.fixture(scope="module")
def config():
    return dataclasses.replace(load_config(DEFAULT_CONFIG), settle_s=1.0)


class FakeBus:
    """Scripted bus: recv pops messages (None = timeout, exception = raised); send records."""

    def __init__(self, items=(), send_error: Exception | None = None):
        self.items = list(items)
        self.sent: list[can.Message] = []
        self.send_error = send_error
        self.closed = False

    def recv(self, timeout=None):
        if not self.items:
            return None
        item = self.items.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item

    def send(self, msg, timeout=None):
        if self.send_error is not None:
            raise self.send_error
        self.sent.append(msg)

    def shutdown(self):
        self.closed = True


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def decode_attitude(config, msgs):
    m = config.db.get_message_by_name("MOTOEKF_ATTITUDE")
    return [m.decode(x.data, decode_choices=False) for x in msgs if x.arbitration_id == m.frame_id]


def drive(service, clock, n_steps, dt=0.001):
    for _ in range(n_steps):
        service.step()
        clock.now += dt


def reload_now(service, clock):
    """SIGHUP, then wait for the worker thread and take one more step, which swaps the result in."""
    service.request_reload()
    drive(service, clock, 1)
    service.wait_for_reload(60)
    drive(service, clock, 1)


def test_steady_turn_gives_valid_attitude_frames(config):
    frames = steady_turn_frames(config.db, 4.0, roll_deg=30.0)
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    drive(service, clock, len(frames))
    out = decode_attitude(config, bus.sent)
    assert len(out) == 400  # one per trigger frame
    assert [d["AttitudeCounter"] for d in out[:300]] == [k % 256 for k in range(300)]
    last = out[-1]
    assert last["Valid"] == 1 and last["ImuStale"] == 0 and last["SpeedStale"] == 0
    assert last["Roll"] == pytest.approx(30.0, abs=1.0)  # experimental preset: 29.4 after 4 s
    assert out[10]["Valid"] == 0 and out[10]["Converging"] == 1  # settling after start


@pytest.mark.parametrize("dropped,bit", [({"IMU_GYRO"}, IMU_STALE), ({"WHEEL_FRONT", "WHEEL_REAR"}, SPEED_STALE)])
def test_dropout_sets_status_and_recovers(config, dropped, bit):
    frames = steady_turn_frames(config.db, 6.0, drop=frozenset(dropped), drop_from=3.0, drop_until=3.5)
    results = []
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, len(frames))
    during = [r for r in results if 3.1 <= r.t - 1000.0 < 3.5]
    before = [r for r in results if 2.5 <= r.t - 1000.0 < 3.0]
    after = [r for r in results if r.t - 1000.0 >= 5.0]
    assert during and all(r.status & bit and not r.status & VALID for r in during)
    assert all(r.status & VALID for r in before)
    assert after and all(r.status & VALID and not r.status & bit for r in after)
    assert service.pipeline.stats.stale_events == 1


def fuzz_frames(config, n: int, seed: int = 1234) -> tuple[list[can.Message], dict[str, int]]:
    """n frames of everything a bus or a replayed log can deliver, and how many of each trap went in.

    Good steady-turn cycles, random payloads (bursts on one input ID, single frames on any ID,
    wrong lengths, extended, remote and error frames), timestamps that are non-finite, absurd,
    slightly or far backwards, and frames on our own output IDs (foreign, or our own echo).
    """
    rnd = random.Random(seed)
    good = steady_turn_frames(config.db, 2.0)
    inputs, outputs = config.input_ids, config.output_ids
    bad_times = (math.inf, -math.inf, math.nan, 1e300, -1e12, 2e10)
    msgs: list[can.Message] = []
    expect = {"bad_timestamps": 0, "foreign": 0, "own_echo": 0}
    t = 1000.0
    k = 0
    while len(msgs) < n:
        t += 0.0025
        r = rnd.random()
        if r < 0.002:  # a burst of random payloads on one input ID
            fid = rnd.choice(inputs)
            for _ in range(rnd.randrange(20, 400)):
                t += 0.0002
                msgs.append(can.Message(timestamp=t, arbitration_id=fid, is_extended_id=False,
                                        data=rnd.randbytes(8 if rnd.random() < 0.9 else rnd.randrange(9))))
            continue
        if r < 0.45:
            m = good[k % len(good)]
            k += 1
            m = can.Message(timestamp=t, arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False)
        elif r < 0.47:  # our own output IDs: another sender, or our own frame echoed back
            echo = rnd.random() < 0.3
            m = can.Message(timestamp=t, arbitration_id=rnd.choice(outputs), data=rnd.randbytes(8),
                            is_extended_id=False, is_rx=not echo)
            expect["own_echo" if echo else "foreign"] += 1
        else:
            ext = rnd.random() < 0.05
            fid = rnd.randrange(1 << 29) if ext else (rnd.choice(inputs) if r < 0.8 else rnd.randrange(0x800))
            if not ext and fid in outputs:
                fid = inputs[0]
            m = can.Message(timestamp=t, arbitration_id=fid, is_extended_id=ext,
                            data=rnd.randbytes(8 if rnd.random() < 0.6 else rnd.randrange(9)),
                            is_remote_frame=rnd.random() < 0.01, is_error_frame=rnd.random() < 0.005)
        q = rnd.random()
        if m.arbitration_id in outputs and not m.is_extended_id:
            pass  # the service sorts these out before the pipeline looks at the time
        elif q < 0.01 and not (m.is_remote_frame or m.is_error_frame):
            m.timestamp = rnd.choice(bad_times)
            expect["bad_timestamps"] += 1
        elif q < 0.03:
            m.timestamp = t - rnd.uniform(0.0, 0.5)  # a little out of order
        elif q < 0.0305:
            t -= rnd.uniform(1.5, 60.0)  # the host clock stepped back
            m.timestamp = t
        msgs.append(m)
    return msgs, expect


@pytest.mark.slow
def test_fuzz_hundred_thousand_frames_of_everything(config):
    """1e5+ frames of every kind of bad input: nothing escapes (not even into the loop's guard),
    nothing non-finite is sent, every frame is counted in exactly one outcome, and a clean ride
    afterwards is valid again."""
    msgs, expect = fuzz_frames(config, 100_000)
    tail = steady_turn_frames(config.db, 3.0, t0=msgs[-1].timestamp + 10.0)
    results = []
    bus = FakeBus(msgs + tail)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, len(msgs) + len(tail), dt=0.0025)
    assert not bus.items
    assert service.counters.internal_errors == 0
    totals = service.counter_totals()
    c = service.pipeline.decoder.counters
    assert totals["FramesReceived"] == len(msgs) + len(tail)
    assert totals["FramesReceived"] == (c.ignored + c.decoded + c.decode_errors + totals["BadTimestamps"]
                                        + totals["ForeignOutputFrames"])
    assert totals["BadTimestamps"] == expect["bad_timestamps"] > 500
    assert totals["ForeignOutputFrames"] == expect["foreign"] > 500
    assert c.decode_errors > 10_000 and c.decoded > 40_000
    assert service.pipeline.stats.clock_steps > 10
    out = decode_attitude(config, bus.sent)
    assert len(out) > 10_000
    for d in out:
        assert all(math.isfinite(v) for v in d.values())
    for r in results:
        assert math.isfinite(r.t)
    assert out[-1]["Valid"] == 1 and abs(out[-1]["Roll"] - 30.0) < 3.0  # a clean ride afterwards: valid again
    for name in config.diagnostics_messages:
        m = config.db.get_message_by_name(name)
        diags = [m.decode(x.data) for x in bus.sent if x.arbitration_id == m.frame_id]
        assert len(diags) >= 200  # 1 Hz of a 300 s fake clock (0.0025 s a step)
    inputs_checks = config.db.get_message_by_name("MOTOEKF_INPUT_CHECKS")
    last = inputs_checks.decode([x for x in bus.sent if x.arbitration_id == inputs_checks.frame_id][-1].data)
    assert last["BadTimestamps"] == min(expect["bad_timestamps"], 255)


def test_link_down_is_survived_and_logged_once(config, caplog):
    frames = steady_turn_frames(config.db, 1.0)
    down = can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
    buses = [FakeBus(frames[:100] + [down]), FakeBus([down]), FakeBus(frames[100:])]
    opened = []

    def factory(c):
        if len(opened) == 1:
            opened.append("fail")
            raise OSError(errno.ENODEV, "No such device")
        bus = buses.pop(0)
        opened.append(bus)
        return bus

    clock = FakeClock()
    service = AttitudeService(config, bus_factory=factory, clock=clock)
    service.backoff_initial_s = 0.0
    with caplog.at_level("INFO", logger="motoekf"):
        drive(service, clock, 400)
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "ENETDOWN" in warnings[0].getMessage()
    assert any("bus back" in r.getMessage() for r in caplog.records)
    assert service.counters.reconnects >= 1
    sent = sum(len(b.sent) for b in opened if isinstance(b, FakeBus))
    assert sent >= 90  # published before and after the episode


def test_transmit_buffer_full_is_counted_not_fatal(config, caplog):
    frames = steady_turn_frames(config.db, 0.5)
    bus = FakeBus(frames, send_error=can.CanOperationError("Transmit buffer full"))
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    with caplog.at_level("WARNING", logger="motoekf"):
        drive(service, clock, len(frames))
    assert service.counters.tx_errors >= 50
    assert len([r for r in caplog.records if "cannot transmit" in r.getMessage()]) == 1
    assert service.pipeline.stats.samples == 50


def test_heartbeat_says_not_valid_when_trigger_stops(config):
    frames = steady_turn_frames(config.db, 2.0)
    bus = FakeBus(frames + [None] * 50)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    drive(service, clock, len(frames) + 50, dt=0.01)
    out = decode_attitude(config, bus.sent)
    assert service.counters.heartbeats_sent >= 3
    assert out[-1]["Valid"] == 0 and out[-1]["ImuStale"] == 1


def test_reload_keeps_old_config_when_new_one_is_bad(tmp_path, config, caplog):
    path = tmp_path / "c.yaml"
    text = DEFAULT_CONFIG.read_text().replace("../dbc/motoekf.dbc", str(config.dbc_path))
    path.write_text(text)
    cfg = load_config(path)
    bus = FakeBus([None] * 10)
    clock = FakeClock()
    service = AttitudeService(cfg, bus_factory=lambda c: bus, clock=clock)
    path.write_text(text.replace("preset: experimental", "preset: simulation"))
    reload_now(service, clock)
    assert service.config.ekf.q == 1e-3 and service.counters.reloads == 1
    path.write_text(text.replace("preset: experimental", "preset: nonsense"))
    with caplog.at_level("ERROR", logger="motoekf"):
        reload_now(service, clock)
    assert service.config.ekf.q == 1e-3 and service.counters.reloads_refused == 1
    assert any("estimator.preset" in r.getMessage() for r in caplog.records)


def test_sd_notify_messages_reach_a_stub_socket(tmp_path, config):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    notifier = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert notifier.watchdog_interval_s == pytest.approx(0.1)
    frames = steady_turn_frames(config.db, 0.3)
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, notifier=notifier)
    drive(service, clock, len(frames), dt=0.005)
    service.request_stop()
    service.run(install_signals=False)
    got = []
    sock.settimeout(0.2)
    try:
        while True:
            got.append(sock.recv(4096).decode())
    except TimeoutError:
        pass
    sock.close()
    assert got[0].startswith("READY=1")
    assert any(m.startswith("STATUS=") for m in got)
    assert sum(m == "WATCHDOG=1" for m in got) >= 5
    assert got[-1] == "STOPPING=1"


def test_abstract_notify_socket_and_no_socket():
    assert not SystemdNotifier({}).notify("READY=1")
    name = f"motoekf-test-{time.time_ns()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(1.0)
    assert SystemdNotifier({"NOTIFY_SOCKET": "@" + name}).notify("READY=1")
    assert sock.recv(100) == b"READY=1"
    sock.close()


def test_filters_are_the_input_ids_and_our_output_ids(config):
    assert [f["can_id"] for f in bus_filters(config)] == [0x100, 0x101, 0x110, 0x111, 0x300, 0x301, 0x302, 0x303]
    assert all(f["can_mask"] == 0x7FF and not f["extended"] for f in bus_filters(config))


def test_virtual_bus_service_in_a_thread(config):
    """The real python-can virtual interface: frames from another bus object, replies on the bus."""
    channel = f"motoekf-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel)
    bike = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    service = AttitudeService(cfg)
    thread = threading.Thread(target=service.run, kwargs={"install_signals": False})
    thread.start()
    try:
        deadline = time.monotonic() + 5
        while service.bus is None and time.monotonic() < deadline:
            time.sleep(0.01)
        frames = steady_turn_frames(cfg.db, 1.0)
        for m in frames:
            bike.send(m)
        bike.send(can.Message(arbitration_id=0x7AB, data=b"\x01"))  # filtered out
        received = []
        deadline = time.monotonic() + 5
        while len(received) < 100 and time.monotonic() < deadline:
            m = bike.recv(0.1)
            if m is not None and m.arbitration_id == 0x300:
                received.append(m)
    finally:
        service.request_stop()
        thread.join(5)
        bike.shutdown()
    assert len(received) == 100
    assert service.pipeline.decoder.counters.ignored == 0  # 0x7AB never reached the decoder
    assert not thread.is_alive()


def test_bus_is_opened_without_python_can_config_files_or_environment(config, monkeypatch, tmp_path):
    """python-can would merge CAN_CONFIG / ~/.canrc into the bus arguments; motoekf must not."""
    from motoekf.service.live_service import open_bus

    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / ".canrc").write_text("[default]\nreceive_own_messages = True\n")
    cfg = dataclasses.replace(config, interface="virtual", channel=f"env-{time.time_ns()}", bus_options={})
    bus = open_bus(cfg)
    try:
        assert bus.receive_own_messages is False
    finally:
        bus.shutdown()


class RecordingNotifier(SystemdNotifier):
    def __init__(self):
        super().__init__({})
        self.sent: list[str] = []

    def notify(self, *fields):
        self.sent.extend(fields)
        return True


def test_host_clock_stepped_back_restarts_the_estimator(config):
    """An NTP/RTC step of -30 s: the pipeline starts afresh instead of rejecting every sample."""
    before = steady_turn_frames(config.db, 3.0, t0=1000.0)
    after = steady_turn_frames(config.db, 3.0, t0=970.0)
    results = []
    bus = FakeBus(before + after)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, len(before) + len(after))
    assert service.pipeline.stats.clock_steps == 1
    late = [r for r in results[-100:]]
    assert all(r.status & VALID for r in late)  # settled again (settle_s = 1 s in this fixture)
    assert service.pipeline.stats.rejected_samples == 0
    assert abs(math.degrees(late[-1].roll) - 30.0) < 3.0


def test_heartbeats_continue_after_a_reconnect_with_the_imu_silent(config):
    down = can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
    buses = [FakeBus(steady_turn_frames(config.db, 0.5) + [down]), FakeBus([None] * 100)]
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: buses.pop(0), clock=clock)
    service.backoff_initial_s = 0.0
    drive(service, clock, 200 + 1 + 60, dt=0.01)
    assert service.counters.heartbeats_sent >= 5  # said 'not valid, IMU stale' while the IMU was silent


def test_ready_is_sent_even_when_the_bus_is_not_there_at_start(config):
    notifier = RecordingNotifier()
    clock = FakeClock()

    def missing(c):
        raise OSError(errno.ENODEV, "No such device")

    service = AttitudeService(config, bus_factory=missing, clock=clock, notifier=notifier)
    service.backoff_initial_s = 0.0
    drive(service, clock, 5)
    assert "READY=1" in notifier.sent
    assert any(f.startswith("STATUS=") and "bus down" in f for f in notifier.sent)


def test_bus_settings_python_can_refuses_stop_the_service_with_78(config):
    def bad(c):
        raise TypeError("__init__() got an unexpected keyword argument 'bitrat'")

    service = AttitudeService(config, bus_factory=bad, clock=FakeClock())
    assert service.run(install_signals=False) == 78


def test_backoff_grows_when_the_bus_opens_but_fails_at_once(config):
    down = can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: FakeBus([down]), clock=clock)
    slept = []
    service._sleep = slept.append
    drive(service, clock, 10)
    assert slept[:6] == [0.05, 0.1, 0.2, 0.4, 0.8, 1.0]


def test_reload_failing_in_an_unexpected_way_keeps_the_running_config(config, monkeypatch, caplog):
    import motoekf.service.live_service as ls

    bus = FakeBus([None] * 10)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    before = service.pipeline
    monkeypatch.setattr(ls, "load_config", lambda path: config)
    monkeypatch.setattr(ls, "AttitudePipeline", lambda c: (_ for _ in ()).throw(RuntimeError("boom")))
    with caplog.at_level("ERROR", logger="motoekf"):
        reload_now(service, clock)
    assert service.pipeline is before and service.counters.reloads_refused == 1
    assert any("boom" in r.getMessage() for r in caplog.records)
