"""The live service over a real SocketCAN bus (vcan0), between separate processes.

Marked ``vcan``: run them with ``bash .ci/vcan-tests`` (inside a VM where the kernel has no vcan:
docs/vcan-vm.md). Elsewhere they skip, naming what is missing. The VM is 20-50x slower than real hardware:
nothing here asserts a timing; durations are printed (``-rA`` / ``-s``) and only generous bounds are asserted.
"""

from __future__ import annotations

import csv
import math
import subprocess
import time
from pathlib import Path

import pytest

from vcan_support import (
    MOTOEKF,
    REPO,
    STATUS_NAMES,
    VCAN,
    Candump,
    LoopSender,
    Service,
    cantools_decode,
    diag_frames,
    is_heartbeat_like,
    missing_vcan,
    read_log_frames,
    rms,
    run,
    trim_log,
    wait_for,
)

pytestmark = pytest.mark.vcan

CONFIG = REPO / "config" / "motoekf.yaml"
DBC = REPO / "dbc" / "motoekf.dbc"
MM710_CONFIG = REPO / "config" / "mm710_abs.yaml"
MM710_DBC = REPO / "dbc" / "mm710_abs.dbc"
INPUT_IDS = frozenset({0x100, 0x101, 0x110, 0x111})
MM710_INPUT_IDS = frozenset({0x174, 0x178, 0x17C, 0x1A0})
MM510_CONFIG = REPO / "config" / "mm510_abs.yaml"
MM510_INPUT_IDS = frozenset({0x070, 0x080, 0x576, 0x343})
ATTITUDE_ID, DIAG_ID = 0x300, 0x301
# the simulated rides start with ~14 s of straight road; a window from 11 s has 3 s to converge, then slalom
WINDOW = (11.0, 19.0)
RESUME_BOUND_S = 60.0  # "within 2 s" on real hardware; the emulated VM is 20-50x slower


def need(**kwargs) -> None:
    reason = missing_vcan(**kwargs)
    if reason:
        pytest.skip(reason)


@pytest.fixture(scope="module")
def ride(tmp_path_factory) -> Path:
    """A 20 s simulated slalom ride in the motoekf bus layout (candump -L on can0, plus truth CSV)."""
    need()
    d = tmp_path_factory.mktemp("ride")
    log = d / "slalom.log"
    run([*MOTOEKF, "simulate", "--scenario", "slalom", "--duration", "20", "--seed", "3", "--out", str(log)])
    return log


def attitude_signals(decoded, name="MOTOEKF_ATTITUDE"):
    return [d.signals for d in decoded if d.name == name]


def wait_frames_received(dump: Candump, db, service: Service, expected: int, timeout: float = 360.0) -> dict:
    """Wait for a diagnostics frame counting at least `expected` received frames; returns it. (360 s: in the
    emulated VM the MM7.10 replay once took longer than 240 s, and passed on the rerun.)"""
    def enough():
        diags = diag_frames(db, dump.frames())
        return diags[-1] if diags and diags[-1]["FramesReceived"] >= expected else None

    return wait_for(enough, timeout, f"a MOTOEKF_DIAG frame with FramesReceived >= {expected}", interval=1.0,
                    alive=service.problem)


def quantised_replay(csv_path: Path, encoder, db) -> list[dict[str, float]]:
    """Replay CSV rows -> the attitude frame the service would send for them, decoded (DBC resolution),
    each with its step's index as ``_step``. Paced as the service paces them (encoder.due, on the trigger
    times the service saw): in the emulated VM the kernel timestamps come in bunches, and the service
    holds back a frame of a bunch beyond its rate bound; the replay of the recording holds back the same."""
    from motoekf.attitude_pipeline import AttitudeResult

    msg = db.get_message_by_frame_id(encoder.frame_id)
    out = []
    with open(csv_path, newline="") as f:
        for step, row in enumerate(csv.DictReader(f)):
            if not encoder.due(float(row["t"])):
                continue
            r = AttitudeResult(float(row["t"]), math.radians(float(row["roll_deg"])),
                               math.radians(float(row["pitch_deg"])), math.radians(float(row["roll_std_deg"])),
                               math.radians(float(row["pitch_std_deg"])), float(row["speed_mps"]),
                               float(row["accel_mps2"]), math.radians(float(row["baseline_roll_deg"])),
                               int(row["status"]), float(row["nis"]))
            out.append(dict(msg.decode(encoder.encode(r), decode_choices=False), _step=step))
    return out


def read_csv_column(path: Path, name: str) -> list[float]:
    with open(path, newline="") as f:
        return [float(row[name]) for row in csv.DictReader(f)]


TOLERANCE = {"Roll": 0.01, "Pitch": 0.01, "RollStd": 0.02, "PitchStd": 0.02}  # one step of the DBC scale


def pair_with_replay(live: list[dict], expected: list[dict]) -> tuple[list[dict], str]:
    """Pair the service's attitude frames with the replayed steps, in order.

    The k-th non-heartbeat attitude frame answers the k-th trigger frame. Heartbeats ('not valid, IMU
    stale', sent when no trigger came for 0.1 s) are skipped; every other frame must equal its replayed
    step: status bits exactly, values to one step of the DBC scale (kernel timestamps reach the service
    in ns, candump -L records us, so a value may round the other way at a boundary). Returns the
    answers and a summary line."""
    k = heartbeats = exact = 0
    worst = dict.fromkeys(TOLERANCE, 0.0)
    answers = []
    for i, s in enumerate(live):
        e = expected[k] if k < len(expected) else None
        if e is not None and all(s[n] == e[n] for n in STATUS_NAMES) \
                and all(abs(s[n] - e[n]) <= TOLERANCE[n] + 1e-9 for n in TOLERANCE):
            exact += all(s[n] == e[n] for n in TOLERANCE)
            for n in TOLERANCE:
                worst[n] = max(worst[n], abs(s[n] - e[n]))
            answers.append(dict(s, _step=e["_step"]))
            k += 1
        elif is_heartbeat_like(s):
            heartbeats += 1
        else:
            pytest.fail(f"attitude frame {i} (answer to trigger {k}) differs from the replay of the recording:\n"
                        f"  service {s}\n  replay  {e}")
    assert k == len(expected), f"only {k} of {len(expected)} replayed steps found among the service's frames"
    return answers, (f"{len(live)} attitude frames: {k} answers to triggers ({exact} bit-exact, max |diff| "
                     + ", ".join(f"{n} {v:.3f}" for n, v in worst.items()) + f" deg), {heartbeats} heartbeats")


def play_through_service(tmp: Path, log: Path, config: Path, db, input_ids, label: str) -> dict:
    """Service up, candump vcan0 recording, canplayer LOG, wait until the service has taken every input
    frame, SIGTERM (exit 0). Returns paths and numbers."""
    n_inputs = sum(1 for fr in read_log_frames(log) if fr.arb in input_ids and not fr.extended)
    service = Service(tmp, config)
    dump = None
    try:
        t_ready = service.wait_ready()
        dump = Candump(tmp / f"{label}.recorded.log")
        t_dump = dump.wait_ready()
        t0 = time.monotonic()
        run(["canplayer", "-I", str(log), f"{VCAN}=can0"], timeout=600)
        t_play = time.monotonic() - t0
        last_diag = wait_frames_received(dump, db, service, n_inputs)
        t_drain = time.monotonic() - t0 - t_play
        time.sleep(0.5)
        rc = service.stop()
    finally:
        if dump is not None:
            dump.stop()
        service.close()
    print(f"[{label}] service ready after {t_ready:.1f} s, candump after {t_dump:.1f} s, canplayer {t_play:.1f} s "
          f"for a {log.name} of {n_inputs} input frames, service caught up {t_drain:.1f} s later")
    assert rc == 0, f"SIGTERM: the service exited {rc}; stderr:\n{service.stderr()[-3000:]}"
    return {"recorded": dump.path, "n_inputs": n_inputs, "last_diag": last_diag, "stderr": service.stderr()}


# --- 1 ---------------------------------------------------------------------------------------------
def test_replay_of_the_recorded_bus_equals_the_live_service(ride, tmp_path):
    """Simulated ride -> canplayer -> vcan0 -> `motoekf run`; candump records both directions. The
    attitude frames decode with the cantools CLI, and `motoekf replay` of the recording (the input frames
    with the kernel receive timestamps the service saw) gives the same frames to the DBC's resolution."""
    import cantools

    from motoekf.bus.attitude_frames import AttitudeFrameEncoder

    log = tmp_path / "window.log"
    trim_log(ride, log, *WINDOW)
    n_triggers = sum(1 for fr in read_log_frames(log) if fr.arb == 0x101)
    db = cantools.database.load_file(str(DBC))
    res = play_through_service(tmp_path, log, CONFIG, db, INPUT_IDS, "replay")
    recorded = res["recorded"]

    decoded = cantools_decode(DBC, recorded)
    live = attitude_signals(decoded)
    assert live, "cantools decode printed no MOTOEKF_ATTITUDE line for the recording"
    assert all("Roll" in s and "Pitch" in s for s in live)
    assert sum(1 for fr in read_log_frames(recorded) if fr.arb == 0x101) == n_triggers, \
        "candump did not record every trigger frame that canplayer sent"

    rec_csv, orig_csv = tmp_path / "recorded.csv", tmp_path / "original.csv"
    run([*MOTOEKF, "replay", str(recorded), "--config", str(CONFIG), "--out", str(rec_csv)])
    run([*MOTOEKF, "replay", str(log), "--config", str(CONFIG), "--out", str(orig_csv)])
    encoder = AttitudeFrameEncoder(db, "MOTOEKF_ATTITUDE")
    expected = quantised_replay(rec_csv, encoder, db)
    assert len(expected) + encoder.pacer.suppressed == n_triggers

    answers, stats = pair_with_replay(live, expected)
    print(f"[replay] {stats}; {encoder.pacer.suppressed} steps held back by the rate bound (bunched timestamps)")
    assert len(answers) == len(expected) >= 0.9 * n_triggers

    diag = res["last_diag"]
    assert diag["FramesReceived"] == res["n_inputs"] and diag["DecodeErrors"] == 0, diag

    # the recording against the original log: same frames, kernel timestamps instead of simulated ones
    roll_rec, roll_orig = read_csv_column(rec_csv, "roll_deg"), read_csv_column(orig_csv, "roll_deg")
    pitch_rec, pitch_orig = read_csv_column(rec_csv, "pitch_deg"), read_csv_column(orig_csv, "pitch_deg")
    assert len(roll_rec) == len(roll_orig)
    d_roll = rms([a - b for a, b in zip(roll_rec, roll_orig, strict=True)])
    d_pitch = rms([a - b for a, b in zip(pitch_rec, pitch_orig, strict=True)])
    max_roll = max(abs(a - b) for a, b in zip(roll_rec, roll_orig, strict=True))
    print(f"[replay] recorded vs original log: roll RMS diff {d_roll:.4f} deg (max {max_roll:.4f}), "
          f"pitch RMS diff {d_pitch:.4f} deg over {len(roll_rec)} steps")
    assert d_roll < 0.5 and d_pitch < 0.5


# --- 2 ---------------------------------------------------------------------------------------------
def _count(text: str, needle: str) -> int:
    return sum(needle in line for line in text.splitlines())


def _fresh_attitude_after(dump: Candump, offset: int) -> bool:
    """An attitude frame answering a trigger (ImuStale = 0) recorded after byte `offset` of the file."""
    with open(dump.path, "rb") as f:
        f.seek(offset)
        for raw in f:
            line = raw.decode("ascii", "replace")
            if f" {ATTITUDE_ID:03X}#" in line:
                data = line.split("#", 1)[1].strip()
                if len(data) >= 14 and not int(data[12:14], 16) & 0x02:
                    return True
    return False


def test_link_trouble_is_survived_logged_once_and_publishing_resumes(ride, tmp_path):
    """Link down/up, then interface deleted and re-added, while frames flow: the service stays up, logs
    one 'bus trouble' and one 'bus back' per episode and publishes attitude frames again after each."""
    need(root=True)
    log = tmp_path / "loop.log"
    trim_log(ride, log, 11.0, 13.0)
    frames = [fr for fr in read_log_frames(log) if fr.arb in INPUT_IDS]
    service = Service(tmp_path, CONFIG)
    dump = None
    sender = LoopSender(frames)
    resume: dict[str, float] = {}
    try:
        t_ready = service.wait_ready()
        # bound to every CAN interface, so the recording survives vcan0 going away and coming back
        dump = Candump(tmp_path / "link.recorded.log", iface="any")
        dump.wait_ready()
        sender.start()
        wait_for(lambda: _fresh_attitude_after(dump, 0), 120, "attitude frames before any trouble",
                 alive=service.problem)
        episodes = [
            ("link down/up", [["ip", "link", "set", VCAN, "down"]], [["ip", "link", "set", VCAN, "up"]]),
            ("interface deleted/re-added", [["ip", "link", "del", VCAN]],
             [["ip", "link", "add", "dev", VCAN, "type", "vcan"], ["ip", "link", "set", "up", VCAN]]),
        ]
        for n, (name, break_cmds, fix_cmds) in enumerate(episodes, 1):
            for cmd in break_cmds:
                run(cmd, timeout=60)
            wait_for(lambda n=n: _count(service.stderr(), "bus trouble") >= n, 120,
                     f"the service to log bus trouble for '{name}'", alive=service.problem)
            time.sleep(1.0)  # some backoff rounds while the bus is broken
            offset = dump.path.stat().st_size
            t_fix = time.monotonic()
            for cmd in fix_cmds:
                run(cmd, timeout=60)
            wait_for(lambda offset=offset: _fresh_attitude_after(dump, offset), RESUME_BOUND_S,
                     f"attitude frames after '{name}'", interval=0.1, alive=service.problem)
            resume[name] = time.monotonic() - t_fix
            wait_for(lambda n=n: _count(service.stderr(), "bus back after") >= n, 60,
                     f"'bus back after' for '{name}'", alive=service.problem)
        time.sleep(1.0)
        assert service.proc.poll() is None, service.problem()
        rc = service.stop()
    finally:
        sender.stop()
        if dump is not None:
            dump.stop()
        service.close()
        if missing_vcan(tools=()):  # leave vcan0 up for whatever runs next
            subprocess.run(["ip", "link", "add", "dev", VCAN, "type", "vcan"], check=False, capture_output=True)
            subprocess.run(["ip", "link", "set", "up", VCAN], check=False, capture_output=True)
    err = service.stderr()
    trouble = [ln for ln in err.splitlines() if "bus trouble" in ln]
    back = [ln for ln in err.splitlines() if "bus back after" in ln]
    print(f"[link] service ready after {t_ready:.1f} s; resumed publishing "
          + ", ".join(f"{k} {v:.1f} s after the fix" for k, v in resume.items())
          + f" (VM time; bound {RESUME_BOUND_S:.0f} s); sender: {sender.sent} sent, {sender.errors} failed sends, "
          f"{sender.reopens} socket opens")
    print("[link] service log:\n  " + "\n  ".join(trouble + back))
    assert rc == 0, f"SIGTERM: the service exited {rc}; stderr:\n{err[-3000:]}"
    assert len(trouble) == 2, f"expected one 'bus trouble' per episode:\n{err}"
    assert len(back) == 2, f"expected one 'bus back' per episode:\n{err}"


# --- 3 ---------------------------------------------------------------------------------------------
NOISE = [  # (cangen arguments): IDs the kernel filters must drop, some next to the input IDs
    ["-I", "7A5", "-n", "200", "-g", "1"],
    ["-I", "102", "-n", "100", "-g", "2"],
    ["-I", "180", "-n", "100", "-g", "2"],  # 0x100 with another bit set
    ["-I", "011", "-n", "100", "-g", "2"],  # 0x111 without its top bit
    ["-e", "-I", "00000100", "-n", "100", "-g", "2"],  # the number of IMU_GYRO, but a 29-bit ID
    ["-e", "-I", "00000101", "-n", "100", "-g", "2"],
]


def test_kernel_filters_keep_other_ids_from_the_decoder(ride, tmp_path):
    """Many frames on other IDs cross vcan0 while input frames are played; the service's last diagnostics
    frame counts exactly the input frames (FramesReceived) and no decode error."""
    import cantools

    need(tools=("candump", "canplayer", "cansend", "cangen"))
    log = tmp_path / "short.log"
    trim_log(ride, log, 11.0, 13.0)
    sent = read_log_frames(log)
    n_inputs = sum(1 for fr in sent if fr.arb in INPUT_IDS)
    db = cantools.database.load_file(str(DBC))
    service = Service(tmp_path, CONFIG)
    dump = None
    try:
        service.wait_ready()
        dump = Candump(tmp_path / "filters.recorded.log")
        dump.wait_ready()
        procs = [subprocess.Popen(["cangen", VCAN, *args], stderr=subprocess.PIPE) for args in NOISE]
        run(["canplayer", "-I", str(log), f"{VCAN}=can0"], timeout=600)
        for p in procs:
            p.wait(300)
            assert p.returncode == 0, p.stderr.read().decode(errors="replace")
            p.stderr.close()
        wait_frames_received(dump, db, service, n_inputs)
        # one more diagnostics frame: anything that slipped through late would show there
        n_diag = len(diag_frames(db, dump.frames()))
        wait_for(lambda: len(diag_frames(db, dump.frames())) > n_diag, 120, "one more MOTOEKF_DIAG frame",
                 alive=service.problem)
        rc = service.stop()
    finally:
        if dump is not None:
            dump.stop()
        service.close()
    assert rc == 0, f"SIGTERM: the service exited {rc}; stderr:\n{service.stderr()[-3000:]}"
    recorded = dump.frames()
    others = [fr for fr in recorded if (fr.arb not in INPUT_IDS or fr.extended)
              and fr.arb not in (ATTITUDE_ID, DIAG_ID, 0x7F0)]
    inputs_seen = sum(1 for fr in recorded if fr.arb in INPUT_IDS and not fr.extended)
    last = diag_frames(db, recorded)[-1]
    print(f"[filters] {inputs_seen} input frames and {len(others)} frames on other IDs crossed {VCAN}; "
          f"last MOTOEKF_DIAG: {last}")
    assert inputs_seen == n_inputs
    assert len(others) >= 700 + (len(sent) - n_inputs)
    assert last["FramesReceived"] == n_inputs, f"the decoder saw {last['FramesReceived']}, {n_inputs} were inputs"
    assert last["DecodeErrors"] == 0


# --- 4 ---------------------------------------------------------------------------------------------
# the vendor layouts: (config, DBC with its MOTOEKF_* output frames, input IDs, trigger ID, share of the settled
# half valid at least, roll RMSE bound in deg). The MM5.10 (no pitch-rate gyro) is valid less: its output is not
# valid for 1 s after each fast dV/dt change; replayed here, the window's settled half is 69 % valid, 0.72 deg
LAYOUTS = {
    "mm710": (MM710_CONFIG, MM710_DBC, MM710_INPUT_IDS, 0x17C, 0.9, 6.0),
    "mm510": (MM510_CONFIG, DBC, MM510_INPUT_IDS, 0x576, 0.5, 6.0),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_vendor_bus_layout_on_vcan(layout, tmp_path):
    """A vendor config (MM7.10-style: IMU 0x174/0x178/0x17C, ABS 0x1A0, trigger 0x17C; cantools' MM5.10 + ABS:
    IMU 0x070/0x080/0x576, ABS 0x343, trigger 0x576): a ride simulated in that layout, played onto vcan0 through
    `motoekf run --config ...`, gives attitude frames that decode with its DBC, equal the replay of the recorded
    bus, become valid after settling and follow the truth's roll."""
    import cantools

    from motoekf.bus.attitude_frames import AttitudeFrameEncoder

    need()
    config, dbc, input_ids, trigger, min_valid, max_rmse = LAYOUTS[layout]
    full = tmp_path / f"{layout}.log"
    run([*MOTOEKF, "simulate", "--config", str(config), "--scenario", "slalom", "--duration", "20",
         "--seed", "3", "--out", str(full)])
    log = tmp_path / f"{layout}.window.log"
    trim_log(full, log, *WINDOW)
    t_triggers = [fr.t for fr in read_log_frames(log) if fr.arb == trigger]
    truth = {}
    with open(full.with_suffix(".truth.csv"), newline="") as f:
        for row in csv.DictReader(f):
            truth[round(float(row["t"]), 6)] = float(row["roll_deg"])
    truth_roll = [truth[round(t, 6)] for t in t_triggers]
    db = cantools.database.load_file(str(dbc))
    res = play_through_service(tmp_path, log, config, db, input_ids, layout)

    live = attitude_signals(cantools_decode(dbc, res["recorded"]))
    assert live, "cantools decode printed no MOTOEKF_ATTITUDE line"
    rec_csv = tmp_path / "recorded.csv"
    run([*MOTOEKF, "replay", str(res["recorded"]), "--config", str(config), "--out", str(rec_csv)])
    encoder = AttitudeFrameEncoder(db, "MOTOEKF_ATTITUDE")
    expected = quantised_replay(rec_csv, encoder, db)
    assert len(expected) + encoder.pacer.suppressed == len(t_triggers)
    answers, stats = pair_with_replay(live, expected)
    print(f"[{layout}] {stats}")
    settled = range(int(len(answers) * 0.5), len(answers))  # 4 s in: past the 3 s settling
    valid = [i for i in settled if answers[i]["Valid"] == 1]
    err = [answers[i]["Roll"] - truth_roll[answers[i]["_step"]] for i in valid]
    rmse = rms(err)
    print(f"[{layout}] settled half: {len(valid)}/{len(settled)} "
          f"valid; roll RMSE vs truth {rmse:.2f} deg (truth roll up to {max(map(abs, truth_roll)):.0f} deg); "
          f"last diag {res['last_diag']}")
    assert len(valid) >= min_valid * len(settled)
    assert max(abs(truth_roll[i]) for i in settled) > 20, "the window has no lean to follow"
    assert rmse < max_rmse
    assert res["last_diag"]["FramesReceived"] == res["n_inputs"] and res["last_diag"]["DecodeErrors"] == 0


# --- 5 ---------------------------------------------------------------------------------------------
def test_extended_ids_on_vcan(ride, tmp_path):
    """The motoekf layout on extended (29-bit) IDs (tests/bus/test_extended_ids.py builds it): the kernel filters
    let the extended input frames through, and every trigger is answered by an extended attitude frame."""
    import cantools

    from bus.test_extended_ids import EXTENDED_FLAG, all_extended, extended_layout, moved_log
    from motoekf.config import load_config

    window, log = tmp_path / "window.log", tmp_path / "ext.log"
    trim_log(ride, window, *WINDOW)
    moved_log(window, log, all_extended(load_config(CONFIG)))
    config = extended_layout(tmp_path, "motoekf.yaml", "motoekf.dbc")
    db = cantools.database.load_file(str(tmp_path / "motoekf_ext.dbc"))
    attitude = db.get_message_by_frame_id(ATTITUDE_ID | EXTENDED_FLAG)
    sent = read_log_frames(log)
    n_triggers = sum(1 for fr in sent if fr.arb == 0x101 and fr.extended)

    def answers(frames):
        return [fr for fr in frames if fr.arb == ATTITUDE_ID and fr.extended
                and not attitude.decode(fr.data, decode_choices=False)["ImuStale"]]

    service = Service(tmp_path, config)
    dump = None
    try:
        service.wait_ready()
        dump = Candump(tmp_path / "ext.recorded.log")
        dump.wait_ready()
        run(["canplayer", "-I", str(log), f"{VCAN}=can0"], timeout=600)
        wait_for(lambda: len(answers(dump.frames())) >= n_triggers, 360, f"{n_triggers} extended attitude frames",
                 interval=1.0, alive=service.problem)
        rc = service.stop()
    finally:
        if dump is not None:
            dump.stop()
        service.close()
    recorded = dump.frames()
    print(f"[extended] {n_triggers} triggers, {len(answers(recorded))} extended answers")
    assert rc == 0, f"SIGTERM: the service exited {rc}; stderr:\n{service.stderr()[-3000:]}"
    assert n_triggers > 500 and len(answers(recorded)) == n_triggers
    assert not [fr for fr in recorded if fr.arb in (ATTITUDE_ID, DIAG_ID) and not fr.extended]


# --- 6 ---------------------------------------------------------------------------------------------
def test_a_second_motoekf_on_the_same_pc_is_noticed_on_vcan(ride, tmp_path):
    """Two `motoekf run` on vcan0 answer the same input frames: each sees the other's attitude frames on its own
    output ID, which python-can's socketcan marks is_rx False (sent from this host) like an echo of its own would
    be, and says so once (the error line, STATUS=FOREIGN)."""
    need()
    log = tmp_path / "window.log"
    trim_log(ride, log, *WINDOW)
    n_triggers = sum(1 for fr in read_log_frames(log) if fr.arb == 0x101)
    dirs = [tmp_path / "a", tmp_path / "b"]
    for d in dirs:
        d.mkdir()
    services = [Service(d, CONFIG) for d in dirs]
    dump = None
    try:
        for s in services:
            s.wait_ready()
        dump = Candump(tmp_path / "twins.recorded.log")
        dump.wait_ready()
        run(["canplayer", "-I", str(log), f"{VCAN}=can0"], timeout=600)
        answered = lambda: sum(1 for fr in dump.frames() if fr.arb == ATTITUDE_ID) >= 2 * n_triggers  # noqa: E731
        wait_for(answered, 360, f"{2 * n_triggers} attitude frames from the two services", interval=1.0,
                 alive=lambda: services[0].problem() or services[1].problem())
        time.sleep(1.5)  # one more STATUS= each
        codes = [s.stop() for s in services]
    finally:
        if dump is not None:
            dump.stop()
        for s in services:
            s.close()
    print(f"[twins] {n_triggers} triggers, {sum(1 for fr in dump.frames() if fr.arb == ATTITUDE_ID)} attitude frames")
    assert codes == [0, 0]
    for s in services:
        assert s.stderr().count("another sender on our output ID") == 1, s.stderr()[-2000:]
        status = [line for d in s.datagrams for line in d.splitlines() if line.startswith("STATUS=")]
        assert any("FOREIGN" in line for line in status), status[-3:]
