"""Helpers of the vcan tests (tests/test_vcan.py): processes talking over a real SocketCAN bus.

Nothing here measures speed: the tests run inside a software-emulated VM (docs/vcan-vm.md) that is
20-50 times slower than the host, so every wait is a generous timeout and every duration is only printed.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VCAN = "vcan0"
MOTOEKF = [sys.executable, "-m", "motoekf"]
CANTOOLS = [sys.executable, "-m", "cantools"]
START_TIMEOUT_S = 240.0  # the service takes 20-40 s to start in the VM
PROCESS_TIMEOUT_S = 300.0
MARKER_ID = 0x7F0  # a frame no config reads or writes: marks "candump is recording"
VM_HINT = "run .ci/vcan-tests, which uses ../shared/vcan-vm"
CAN_FRAME = struct.Struct("=IB3x8s")
CAN_EFF_FLAG = 0x80000000


# --- can the tests run here? ---------------------------------------------------------------
def missing_vcan(tools: Sequence[str] = ("candump", "canplayer", "cansend"), root: bool = False) -> str | None:
    """Why the vcan tests cannot run here (a skip reason naming what is missing), or None."""
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return f"no SocketCAN: this Python has no socket.AF_CAN ({VM_HINT})"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"no SocketCAN: kernel has no AF_CAN ({exc.strerror}) ({VM_HINT})"
    s.close()
    flags = Path(f"/sys/class/net/{VCAN}/flags")
    if not flags.exists():
        return f"no {VCAN} interface (ip link add dev {VCAN} type vcan && ip link set up {VCAN}; or {VM_HINT})"
    if not int(flags.read_text().strip(), 16) & 0x1:  # IFF_UP
        return f"{VCAN} is down (ip link set up {VCAN})"
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        return f"can-utils missing: {', '.join(missing)} not on PATH (apt-get install can-utils; or {VM_HINT})"
    if root:
        if shutil.which("ip") is None:
            return "iproute2 missing: no 'ip' on PATH"
        if os.geteuid() != 0:
            return f"not root: taking {VCAN} down, deleting and re-adding it needs root ({VM_HINT})"
    return None


def wait_for(predicate: Callable[[], object], timeout: float, what: str, interval: float = 0.2,
             alive: Callable[[], str | None] | None = None) -> object:
    """Poll until predicate() is truthy; AssertionError naming `what` on timeout or when alive() complains."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if alive is not None:
            problem = alive()
            if problem:
                raise AssertionError(f"while waiting for {what}: {problem}")
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def run(cmd: Sequence[str], timeout: float = PROCESS_TIMEOUT_S, **kwargs) -> subprocess.CompletedProcess:
    """Run a command to completion (text output captured); fail with its output if it fails."""
    proc = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout, cwd=kwargs.pop("cwd", REPO),
                          **kwargs)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} exited {proc.returncode}\nstdout: {proc.stdout[-2000:]}"
                             f"\nstderr: {proc.stderr[-2000:]}")
    return proc


# --- candump -L logs -----------------------------------------------------------------------
@dataclass(frozen=True)
class LogFrame:
    t: float
    iface: str
    arb: int
    data: bytes
    extended: bool


def parse_log_line(line: str) -> LogFrame | None:
    parts = line.split()
    if len(parts) != 3 or not parts[0].startswith("(") or "#" not in parts[2]:
        return None
    ident, _, payload = parts[2].partition("#")
    if payload[:1] in ("R", "r", "#"):
        return None
    try:
        return LogFrame(float(parts[0][1:-1]), parts[1], int(ident, 16), bytes.fromhex(payload), len(ident) == 8)
    except ValueError:
        return None


def read_log_frames(path: str | Path) -> list[LogFrame]:
    with open(path, encoding="ascii", errors="replace") as f:
        return [fr for fr in map(parse_log_line, f) if fr is not None]


def trim_log(src: Path, dst: Path, start_s: float, end_s: float) -> int:
    """Copy the lines of a candump -L log whose time since the first frame is in [start_s, end_s)."""
    lines = src.read_text(encoding="ascii").splitlines(keepends=True)
    t0 = float(lines[0].split()[0][1:-1])
    kept = [ln for ln in lines if start_s <= float(ln.split()[0][1:-1]) - t0 < end_s]
    dst.write_text("".join(kept), encoding="ascii")
    return len(kept)


class Candump:
    """`candump -L IFACE > FILE` in the background; ready once a marker frame sent with cansend shows up."""

    def __init__(self, path: Path, iface: str = VCAN, extra: Sequence[str] = ()) -> None:
        self.path = path
        self.iface = iface
        cmd = ["candump", "-L", "-r", str(1 << 22), *extra, iface]
        if shutil.which("stdbuf"):
            cmd = ["stdbuf", "-oL", *cmd]  # line-buffered, so the file can be watched while recording
        self._out = open(path, "wb")  # noqa: SIM115 - closed by stop()
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.PIPE)

    def text(self) -> str:
        return self.path.read_text(encoding="ascii", errors="replace")

    def frames(self) -> list[LogFrame]:
        return read_log_frames(self.path)

    def wait_ready(self, timeout: float = 120.0) -> float:
        t0 = time.monotonic()
        marker = f"{MARKER_ID:03X}#CAFE"

        def seen() -> bool:
            if marker in self.text():
                return True
            subprocess.run(["cansend", VCAN, marker], timeout=60, check=False)
            return marker in self.text()

        wait_for(seen, timeout, f"candump {self.iface} to record a marker frame", interval=1.0,
                 alive=lambda: None if self.proc.poll() is None else f"candump exited {self.proc.returncode}: "
                 f"{self.proc.stderr.read().decode(errors='replace') if self.proc.stderr else ''}")
        return time.monotonic() - t0

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        if self.proc.stderr:
            self.proc.stderr.close()
        self._out.close()


# --- the service under test -------------------------------------------------------------------
class Service:
    """`motoekf run --config CONFIG --channel vcan0` as its own process, with a stub NOTIFY_SOCKET.

    The notify socket is drained by a thread (an unread datagram socket fills up and would block the
    service's sd_notify sends); READY=1 on it means the bus is open with its kernel filters.
    """

    def __init__(self, workdir: Path, config: str | Path, channel: str = VCAN) -> None:
        self.notify_path = workdir / "notify.sock"
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(str(self.notify_path))
        self.notify.settimeout(0.2)
        self.datagrams: list[str] = []
        self._closing = False
        self._drain = threading.Thread(target=self._read_notify, daemon=True)
        self._drain.start()
        self.stderr_path = workdir / "service.stderr"
        self._stderr = open(self.stderr_path, "wb")  # noqa: SIM115 - closed by stop()
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify_path), PYTHONUNBUFFERED="1")
        self.cmd = [*MOTOEKF, "run", "--config", str(config), "--channel", channel]
        self.started = time.monotonic()
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._stderr, env=env, cwd=REPO)

    def _read_notify(self) -> None:
        while not self._closing:
            try:
                data = self.notify.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.datagrams.append(data.decode("utf-8", "replace"))

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def problem(self) -> str | None:
        """Why the service is not fine (it exited), or None."""
        rc = self.proc.poll()
        return None if rc is None else f"the service exited with {rc}; stderr:\n{self.stderr()[-3000:]}"

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> float:
        wait_for(lambda: any("READY=1" in d.splitlines() for d in self.datagrams), timeout,
                 "READY=1 from the service on NOTIFY_SOCKET", alive=self.problem)
        return time.monotonic() - self.started

    def stop(self, timeout: float = 120.0) -> int:
        """SIGTERM; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        finally:
            self.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
        self._closing = True
        self._drain.join(5)
        self.notify.close()
        self._stderr.close()


# --- decoding what the service sent ----------------------------------------------------------
@dataclass
class Decoded:
    t: float
    name: str
    signals: dict[str, float]


def cantools_decode(dbc: str | Path, log_path: Path) -> list[Decoded]:
    """`python -m cantools decode --single-line --no-decode-choices DBC < LOG`, parsed."""
    with open(log_path, "rb") as f:
        proc = subprocess.run([*CANTOOLS, "decode", "--single-line", "--no-decode-choices", str(dbc)], stdin=f,
                              capture_output=True, text=True, timeout=PROCESS_TIMEOUT_S, cwd=REPO)
    assert proc.returncode == 0, f"cantools decode exited {proc.returncode}: {proc.stderr[-2000:]}"
    out = []
    for line in proc.stdout.splitlines():
        head, sep, body = line.partition(" :: ")
        if not sep or "(" not in body or not body.endswith(")"):
            continue
        name, _, sigs = body[:-1].partition("(")
        if not name.startswith("MOTOEKF_"):
            continue  # the input frames are decoded too; only the service's frames are wanted here
        values = {}
        for item in sigs.split(", "):
            key, _, val = item.partition(": ")
            try:
                values[key.strip()] = float(val.split()[0])
            except (IndexError, ValueError):
                raise AssertionError(f"cannot parse cantools decode line {line!r}") from None
        out.append(Decoded(float(head.split()[0][1:-1]), name, values))
    return out


def diag_frames(db, frames: Sequence[LogFrame], frame_id: int = 0x301) -> list[dict[str, float]]:
    """The diagnostics frames of a recording, decoded with the DBC (in order)."""
    msg = db.get_message_by_frame_id(frame_id)
    return [msg.decode(f.data) for f in frames if f.arb == frame_id and not f.extended]


STATUS_NAMES = ("Valid", "ImuStale", "SpeedStale", "Converging", "WheelDisagree", "Standstill", "InputRejected")


def is_heartbeat_like(sig: dict[str, float]) -> bool:
    return sig["ImuStale"] == 1 and sig["Valid"] == 0


def rms(values: Sequence[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


# --- a robust sender for the link-trouble test -------------------------------------------------
class LoopSender(threading.Thread):
    """Sends frames of a log in a loop at the log's pace over a raw CAN socket on vcan0, surviving link
    down/up and delete/re-add: a failed send closes the socket, which is re-opened (re-bound) later."""

    def __init__(self, frames: Sequence[LogFrame], iface: str = VCAN) -> None:
        super().__init__(daemon=True)
        self.frames = list(frames)
        self.iface = iface
        self.stopping = threading.Event()
        self.sent = 0
        self.errors = 0
        self.reopens = 0

    def _open(self) -> socket.socket | None:
        try:
            s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError:
            return None
        try:
            s.bind((self.iface,))
        except OSError:
            s.close()
            return None
        self.reopens += 1
        return s

    def run(self) -> None:
        sock = None
        t0 = self.frames[0].t
        period = self.frames[-1].t - t0 + 0.01
        base = time.monotonic()
        lap = 0
        retry_at = 0.0
        while not self.stopping.is_set():
            for fr in self.frames:
                if self.stopping.is_set():
                    break
                target = base + lap * period + (fr.t - t0)
                now = time.monotonic()
                if target > now:
                    time.sleep(target - now)
                elif now - target > 0.2:  # fell behind (slow VM, link trouble): re-anchor rather than burst
                    base += now - target
                if sock is None:
                    if time.monotonic() < retry_at:
                        continue
                    sock = self._open()
                    if sock is None:
                        retry_at = time.monotonic() + 0.05
                        continue
                arb = fr.arb | (CAN_EFF_FLAG if fr.extended else 0)
                try:
                    sock.send(CAN_FRAME.pack(arb, len(fr.data), fr.data.ljust(8, b"\0")))
                    self.sent += 1
                except OSError:
                    self.errors += 1
                    sock.close()
                    sock = None
                    retry_at = time.monotonic() + 0.05
            lap += 1
        if sock is not None:
            sock.close()

    def stop(self) -> None:
        self.stopping.set()
        self.join(30)
