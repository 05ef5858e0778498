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
from motoekf.config import DEFAULT_CONFIG, DEFAULT_DBC, load_config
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
    afterwards is valid again. (On an interface that hands back our own frames, so that the fuzz's is_rx False
    frames on our output IDs are our echoes: socketcan and virtual, as opened, never do.)"""
    config = dataclasses.replace(config, interface="udp_multicast")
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
    text = DEFAULT_CONFIG.read_text().replace("dbc: motoekf.dbc", f"dbc: {config.dbc_path}")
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
    late = results[-100:]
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


# --- issue 12: bad input never costs more than a clear error ------------------------------------

def test_non_finite_timestamps_are_counted_and_dropped_live_and_in_replay(config):
    """inf / nan / -inf (and absurd) receive times: once a ValueError out of wheel_speed that ended
    the service thread. Now counted as BadTimestamps and dropped inside the pipeline, so replay
    gives exactly what the live service gives."""
    from motoekf.attitude_pipeline import AttitudePipeline
    from motoekf.offline.replay import format_row, run_frames

    frames = steady_turn_frames(config.db, 3.0)
    for i, t in zip((400, 401, 402, 403, 800, 801), (math.inf, math.nan, -math.inf, 1e300, -1e11, math.nan),
                    strict=True):
        frames[i].timestamp = t
    results = []
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, len(frames))
    assert service.counters.internal_errors == 0
    assert service.counter_totals()["BadTimestamps"] == 6
    assert service.counter_totals()["FramesReceived"] == len(frames)
    assert results[-1].status & VALID
    replayed = list(run_frames(AttitudePipeline(config),
                               ((m.timestamp, m.arbitration_id, bytes(m.data), False) for m in frames)))
    assert [format_row(r) for r in replayed] == [format_row(r) for r in results]


STAGES = {
    "decode": ("motoekf.bus.frame_decoder", "FrameDecoder", "decode"),
    # the pipeline runs the plain step functions of attitude_pipeline_step.py: the ones that module calls
    "assembly": ("motoekf.attitude_pipeline_step", None, "assembler_add"),
    # the assembler runs the wheel-speed functions itself (not VehicleSpeed.update): the one it calls
    "wheel speed": ("motoekf.bus.sample_assembler", None, "vehicle_update_at"),
    "estimator": ("motoekf.attitude_pipeline_step", None, "bias_filter_step"),
    "paper estimator": ("motoekf.attitude_pipeline_step", None, "paper_filter_step"),
    "encoding": ("motoekf.bus.attitude_frames", "AttitudeFrameEncoder", "encode"),
    "diagnostics encoding": ("motoekf.bus.attitude_frames", "DiagnosticsFrameEncoder", "encode"),
}


@pytest.mark.parametrize("stage", [*STAGES, "send", "status"])
def test_an_exception_from_any_stage_is_counted_and_the_loop_goes_on(config, monkeypatch, caplog, stage):
    """Each stage raising on every call: the loop never raises, logs the kind once, and consumers
    keep hearing 'not valid' (the heartbeat, or the plain frame when the encoder itself fails)."""
    import importlib

    def boom(*args, **kwargs):
        raise RuntimeError(f"injected into {stage}")

    notifier = None
    if stage in STAGES:
        module, cls, name = STAGES[stage]
        target = importlib.import_module(module)
        monkeypatch.setattr(target if cls is None else getattr(target, cls), name, boom)
    elif stage == "status":
        notifier = RecordingNotifier()
        monkeypatch.setattr(notifier, "status", boom)
    frames = steady_turn_frames(config.db, 1.0)
    bus = FakeBus(frames + [None] * 100)
    if stage == "send":  # every other frame fails in an unexpected way
        calls = []
        real_send = bus.send

        def flaky(msg, timeout=None):
            calls.append(msg)
            if len(calls) % 2:
                raise RuntimeError("injected into send")
            real_send(msg)

        bus.send = flaky
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, notifier=notifier)
    with caplog.at_level("ERROR", logger="motoekf"):
        for _ in range(len(frames) + 100):
            service.step()  # must never raise
            clock.now += 0.01 if not bus.items or bus.items[0] is None else 0.0025
    assert not bus.items
    assert service.counters.internal_errors > 0
    errors = [r.getMessage() for r in caplog.records if "internal error" in r.getMessage()]
    assert len(errors) == 1 and "injected" in errors[0], errors  # once per kind (rate-limited after)
    if stage in ("decode", "diagnostics encoding"):
        assert stage.split()[0] in errors[0] or "frame_decoder" in errors[0] or "attitude_frames" in errors[0]
    out = decode_attitude(config, bus.sent)
    late = out[-5:]
    assert len(late) == 5 and all(d["Valid"] == 0 for d in late)  # the not-valid heartbeat goes on
    if stage not in ("encoding",):
        assert all(d["ImuStale"] == 1 for d in late)
    if stage == "status":
        assert out[-1]["ImuStale"] == 1 and service.counters.attitude_sent >= 100


def test_the_fault_log_is_rate_limited(config, caplog):
    service = AttitudeService(config, bus_factory=lambda c: FakeBus(), clock=(clock := FakeClock()))
    with caplog.at_level("ERROR", logger="motoekf"):
        for k in range(1000):
            try:
                raise ValueError(f"number {k}")
            except ValueError as exc:
                service._fault("test", exc)
            clock.now += 0.1  # 100 s in all: the first, then one summary a minute
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2 and "number 0" in messages[0] and "600 more times" in messages[1], messages
    assert service.counters.internal_errors == 1000


def test_a_second_instance_on_the_same_channel_is_noticed(config, caplog):
    """Two services on one python-can virtual channel (receive_own_messages off): each sees the
    other's attitude frames on its own output ID, counts them and says so once, and in STATUS=."""
    channel = f"twins-{time.time_ns()}"
    cfg = dataclasses.replace(config, interface="virtual", channel=channel)
    notifiers = [RecordingNotifier(), RecordingNotifier()]
    services = [AttitudeService(cfg, notifier=n) for n in notifiers]
    bike = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    threads = [threading.Thread(target=s.run, kwargs={"install_signals": False}) for s in services]
    with caplog.at_level("ERROR", logger="motoekf"):
        for t in threads:
            t.start()
        try:
            deadline = time.monotonic() + 10
            while any(s.bus is None for s in services) and time.monotonic() < deadline:
                time.sleep(0.01)
            for m in steady_turn_frames(cfg.db, 1.5):
                bike.send(m)
            time.sleep(0.3)
            deadline = time.monotonic() + 10
            while (min(s.counters.foreign_output_frames for s in services) < 100
                   and time.monotonic() < deadline):
                time.sleep(0.05)
            time.sleep(1.1)  # one more STATUS= each
        finally:
            for s in services:
                s.request_stop()
            for t in threads:
                t.join(10)
            bike.shutdown()
    for s, n in zip(services, notifiers, strict=True):
        assert s.counters.foreign_output_frames >= 100  # the other's attitude frames and heartbeats
        assert s.counters.foreign_output_frames <= s.counters.attitude_sent * 2 + 50
        assert s.counter_totals()["ForeignOutputFrames"] == s.counters.foreign_output_frames
        assert any("FOREIGN" in f for f in n.sent if f.startswith("STATUS="))
    logged = [r for r in caplog.records if "another sender" in r.getMessage()]
    assert len(logged) == 2  # once per instance


def test_one_instance_alone_counts_no_foreign_frames(config):
    """On an interface that echoes our frames without is_rx=False (udp_multicast does: socketcan and virtual, as
    the service opens them, never hand our frames back), every echo is told from a foreign frame."""
    config = dataclasses.replace(config, interface="udp_multicast")
    frames = steady_turn_frames(config.db, 1.0)
    echo = []
    bus = FakeBus(frames)
    real_send = bus.send

    def send_and_echo(msg, timeout=None):  # an interface that echoes our frames without is_rx=False
        real_send(msg)
        echo.append(can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=False))

    bus.send = send_and_echo
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    while bus.items:
        service.step()
        bus.items[:0] = echo  # echoed frames arrive before the next input frame
        echo.clear()
        clock.now += 0.0025
    assert service.counters.attitude_sent >= 100 and service.counters.foreign_output_frames == 0


@pytest.mark.parametrize("exc,cannot_work", [
    (can.CanInterfaceNotImplementedError("Cannot import module can.interfaces.gs_usb"), True),
    (ImportError("Please install python-ics"), True),
    (NameError("name 'canGetNumberOfChannels' is not defined"), True),
    (OSError("pcanbasic library not found."), True),
    (OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol"), True),
    (TypeError("unexpected keyword argument 'bitrat'"), True),
    (ValueError("channel must be an integer"), True),
    (OSError(errno.ENODEV, "No such device"), False),
    (OSError(errno.ENETDOWN, "Network is down"), False),
    (can.CanInitializationError("PCAN_ERROR_ILLHW: hardware not present"), False),
    (can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN), False),
    (OSError("could not open port /dev/ttyACM0: [Errno 2] No such file or directory"), False),
])
def test_which_bus_open_failures_are_configuration_errors(exc, cannot_work):
    from motoekf.service.live_service import interface_cannot_work

    assert interface_cannot_work(exc) is cannot_work


def test_diagnostics_messages_are_all_sent_from_one_counters_dict(config):
    assert config.diagnostics_messages == ("MOTOEKF_DIAG", "MOTOEKF_INPUT_CHECKS", "MOTOEKF_BUS_CHECKS")
    frames = steady_turn_frames(config.db, 2.5)
    frames[50].timestamp = math.nan
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock)
    drive(service, clock, len(frames), dt=0.0025)
    clock.now += 1.0
    service.step()  # one more period: the last diagnostics have seen every frame
    by_id = {}
    for m in bus.sent:
        by_id.setdefault(m.arbitration_id, []).append(m)
    assert [len(by_id.get(i, [])) for i in (0x301, 0x302, 0x303)] == [3, 3, 3]  # 3.5 s of fake clock at 1 Hz
    diag = config.db.decode_message(0x301, by_id[0x301][-1].data)
    checks = config.db.decode_message(0x302, by_id[0x302][-1].data)
    bus_checks = config.db.decode_message(0x303, by_id[0x303][-1].data)
    assert diag["FramesReceived"] == len(frames) and checks["BadTimestamps"] == 1
    assert bus_checks["ForeignOutputFrames"] == 0 and checks["ImuFrozen"] == 0
    assert service.counters.diagnostics_sent == 9


def config_file(tmp_path, dbc=None, settle_s=1.0, preset="experimental"):
    text = DEFAULT_CONFIG.read_text().replace("dbc: motoekf.dbc", f"dbc: {dbc or DEFAULT_DBC}")
    text = text.replace("settle_s: 3.0", f"settle_s: {settle_s}").replace("preset: experimental", f"preset: {preset}")
    path = tmp_path / "reload.yaml"
    path.write_text(text)
    return path


def test_reload_with_unchanged_estimator_settings_keeps_valid_without_a_gap(tmp_path):
    """SIGHUP mid-ride with the same estimator settings: the new pipeline takes over the EKF, the
    baseline, the gyro bias and the assembler, so every attitude frame after it stays Valid, one per
    trigger, and the counters run on (not restarted, not counted twice)."""
    path = config_file(tmp_path)
    cfg = load_config(path)
    frames = steady_turn_frames(cfg.db, 5.0)
    results = []
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(cfg, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, 1200, dt=0.0025)  # 3 s
    old = service.pipeline
    assert results[-1].status & VALID and old.gyro_bias is not None
    path.write_text(path.read_text().replace("diagnostics_period_s: 1.0", "diagnostics_period_s: 0.5"))
    reload_now(service, clock)
    assert service.counters.reloads == 1 and service.pipeline is not old
    assert service.config.diagnostics_period_s == 0.5
    for name in ("ekf", "baseline", "gyro_bias", "assembler"):
        assert getattr(service.pipeline, name) is getattr(old, name), name
    while bus.items:
        drive(service, clock, 1, dt=0.0025)
    assert len(results) == 500  # one per trigger frame, none lost to the reload
    first_valid = next(i for i, r in enumerate(results) if r.status & VALID)
    assert all(r.status & VALID for r in results[first_valid:])
    totals = service.counter_totals()
    assert totals["FramesReceived"] == len(frames) and totals["Resets"] == 0
    assert service.attitude_encoder.counter == 500 % 256


def test_reload_with_new_estimator_settings_starts_the_filter_afresh(tmp_path):
    path = config_file(tmp_path)
    cfg = load_config(path)
    frames = steady_turn_frames(cfg.db, 3.0)
    results = []
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(cfg, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, 800, dt=0.0025)
    old = service.pipeline
    # the paper's filter with another preset drives the outputs now
    path.write_text(path.read_text().replace("preset: experimental", "preset: simulation\n  model: paper"))
    reload_now(service, clock)
    assert service.pipeline.ekf is not old.ekf and service.pipeline.baseline is not old.baseline
    assert service.pipeline.bias_ekf is old.bias_ekf  # its settings did not change: it goes on
    assert service.pipeline.gyro_bias is old.gyro_bias and service.pipeline.assembler is old.assembler
    drive(service, clock, 10, dt=0.0025)
    assert not results[-1].status & VALID  # converging again with the new filter
    assert service.counter_totals()["FramesReceived"] == 812


@pytest.mark.slow
def test_reload_of_a_2000_message_dbc_does_not_stop_attitude_frames(tmp_path):
    """The reload builds the new pipeline (seconds to load a DBC near the 2048-message limit) in a worker
    thread; the loop
    keeps sending one attitude frame per trigger meanwhile. Measured here (2 cores, load average 7):
    the longest gap between attitude frames during the reload was 0.16-0.20 s (0.01 s nominal; the
    OS preempts the worker while it holds the GIL), 0.37 s before gc.freeze, 4.1 s when the reload
    ran in the loop. The bound is generous for a busy CI host."""
    from big_dbc import write_big_dbc

    channel = f"reload-{time.time_ns()}"
    path = config_file(tmp_path)
    path.write_text(path.read_text().replace("interface: socketcan", "interface: virtual")
                    .replace("channel: can0", f"channel: {channel}"))
    service = AttitudeService(load_config(path))
    big = write_big_dbc(tmp_path / "big.dbc", 2000)  # near the limit (config/source_files.SIZE_LIMITS)
    path.write_text(path.read_text().replace(f"dbc: {DEFAULT_DBC}", f"dbc: {big}"))
    bike = can.Bus(interface="virtual", channel=channel)
    frames = steady_turn_frames(service.config.db, 60.0)
    stop = threading.Event()
    received: list[tuple[float, can.Message]] = []

    def feed():  # the bike at 100 Hz in real time, until told to stop
        start = time.monotonic()
        for k in range(0, len(frames), 4):
            if stop.is_set():
                return
            delay = start + k / 400 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for m in frames[k:k + 4]:
                bike.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))

    def listen():
        while not stop.is_set():
            m = bike.recv(0.05)
            if m is not None and m.arbitration_id == 0x300:
                received.append((time.monotonic(), m))

    threads = [threading.Thread(target=service.run, kwargs={"install_signals": False}),
               threading.Thread(target=feed), threading.Thread(target=listen)]
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 20
        while len(received) < 150 and time.monotonic() < deadline:  # 1.5 s of frames: settled (settle_s 1)
            time.sleep(0.01)
        old_ekf = service.pipeline.ekf
        t_reload = time.monotonic()
        service.request_reload()
        deadline = time.monotonic() + 60
        while service.counters.reloads + service.counters.reloads_refused == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        t_done = time.monotonic()
        time.sleep(0.3)
    finally:
        stop.set()
        service.request_stop()
        for t in threads:
            t.join(20)
        bike.shutdown()
    assert service.counters.reloads == 1 and len(service.config.db.messages) == 2009
    assert service.pipeline.ekf is old_ekf
    assert t_done - t_reload > 0.3  # the DBC took its time to load (0.6-1.4 s on the 2-core machine)...
    times = [t for t, _ in received if t_reload - 0.1 <= t <= t_done + 0.2]
    assert len(times) >= 50 * (t_done - t_reload)  # ...and the attitude frames went on meanwhile
    gap = max(b - a for a, b in zip(times, times[1:]))  # noqa: B905
    print(f"reload took {t_done - t_reload:.2f} s; longest gap between attitude frames {gap * 1000:.0f} ms")
    assert gap < 0.5


def test_receive_buffer_is_enlarged_where_the_bus_is_a_socket():
    import socket

    from motoekf.service.live_service import enlarge_receive_buffer

    class SocketBus:  # a socket stands in for SocketCAN's (the kernel here has no AF_CAN)
        def __init__(self) -> None:
            self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    bus = SocketBus()
    try:
        before = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = enlarge_receive_buffer(bus, 4 * 1024 * 1024)
        assert granted > before  # root here: SO_RCVBUFFORCE; else capped at net.core.rmem_max
    finally:
        bus.socket.close()
    assert enlarge_receive_buffer(object()) == 0  # virtual and other interfaces: nothing to do


def test_a_lone_frame_stamped_years_off_is_an_outlier_not_a_restart(config):
    """Live: one frame every second stamped 10 years back or ahead was a clock step each (165 restarts and
    no valid frame in the attack round); now each is dropped and counted, and the output stays valid."""
    frames = steady_turn_frames(config.db, 6.0, t0=1000.0)
    for k, i in enumerate(range(150, len(frames), 500)):
        frames[i].timestamp += 3e8 if k % 2 else -3e8
    results = []
    bus = FakeBus(frames)
    clock = FakeClock()
    service = AttitudeService(config, bus_factory=lambda c: bus, clock=clock, on_result=results.append)
    drive(service, clock, len(frames))
    stats = service.pipeline.stats
    assert stats.clock_steps == 0 and stats.outlier_times == len(range(150, len(frames), 500)) >= 4
    assert all(r.status & VALID for r in results[-100:])


@pytest.mark.parametrize("name", ["typo", "SocketCAN", "virtual "])
def test_run_refuses_an_unknown_interface_override_in_one_line(capsys, name):
    """`run --interface typo`: a usage error naming python-can's interfaces, not "its driver is missing"."""
    from motoekf.cli import main

    assert main(["run", "--interface", name, "--channel", "x"]) == 64
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown python-can interface" in err and "socketcan" in err, err


@pytest.mark.parametrize("interface,foreign", [("socketcan", 3), ("virtual", 3), ("udp_multicast", 0)])
def test_a_frame_sent_from_this_host_on_our_output_id_is_foreign_where_our_own_never_come_back(
        config, interface, foreign):
    """python-can's socketcan marks every frame sent from this host is_rx False, another process's too (a second
    motoekf on the logger PC, canplayer); the service opens it without receive_own_messages, so none of those is
    ours: all counted as foreign. Where echoes of ours do come (udp_multicast), is_rx False still means ours."""
    cfg = dataclasses.replace(config, interface=interface)
    frames = steady_turn_frames(cfg.db, 0.5)
    twin = [can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False, is_rx=False) for _ in range(3)]
    bus = FakeBus(frames[:40] + twin + frames[40:])
    clock = FakeClock()
    service = AttitudeService(cfg, bus_factory=lambda c: bus, clock=clock)
    drive(service, clock, len(bus.items), dt=0.0025)
    assert service.counters.foreign_output_frames == foreign
