"""`motoekf run` as its own process: sd_notify protocol, SIGHUP reload, SIGTERM, journald
prefixes, and config errors with exit status 78."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from motoekf.config import DEFAULT_CONFIG, REPO_ROOT


def service_config(tmp_path: Path, preset: str = "experimental") -> Path:
    text = DEFAULT_CONFIG.read_text().replace("dbc: motoekf.dbc", f"dbc: {REPO_ROOT / 'dbc' / 'motoekf.dbc'}")
    text = text.replace("interface: socketcan", "interface: virtual").replace("channel: can0", "channel: proc")
    path = tmp_path / "svc.yaml"
    path.write_text(text.replace("preset: experimental", f"preset: {preset}"))
    return path


class NotifyStub:
    """A NOTIFY_SOCKET like systemd's: collects the datagrams."""

    def __init__(self, tmp_path: Path) -> None:
        self.path = str(tmp_path / "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.messages: list[str] = []

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.messages:
                if text in m:
                    self.messages.remove(m)
                    return m
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                break
        raise AssertionError(f"no {text!r} from the service; got {self.messages}")


def start(config: Path, tmp_path: Path, env_extra: dict[str, str]) -> tuple[subprocess.Popen, Path]:
    err = tmp_path / "stderr.txt"
    env = {**os.environ, **env_extra}
    proc = subprocess.Popen([sys.executable, "-m", "motoekf", "run", "--config", str(config)],
                            stdout=subprocess.DEVNULL, stderr=open(err, "w"), env=env)  # noqa: SIM115
    return proc, err


def test_notify_reload_and_terminate(tmp_path):
    config = service_config(tmp_path)
    notify = NotifyStub(tmp_path)
    proc, err = start(config, tmp_path, {"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "400000"})
    try:
        assert notify.wait_for("READY=1").startswith("READY=1")
        assert notify.wait_for("STATUS=").startswith("STATUS=")
        notify.wait_for("WATCHDOG=1")
        # a good new config: RELOADING=1, then READY=1 again
        config.write_text(config.read_text().replace("preset: experimental", "preset: simulation"))
        proc.send_signal(signal.SIGHUP)
        assert "MONOTONIC_USEC=" in notify.wait_for("RELOADING=1")
        notify.wait_for("READY=1")
        # a bad one is refused and the service keeps running
        config.write_text(config.read_text().replace("preset: simulation", "preset: 7"))
        proc.send_signal(signal.SIGHUP)
        notify.wait_for("RELOADING=1")
        notify.wait_for("READY=1")
        time.sleep(0.2)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        notify.wait_for("STOPPING=1")
    finally:
        if proc.poll() is None:
            proc.kill()
    log = err.read_text()
    assert "reloaded" in log
    assert "reload refused, keeping the running config" in log and "estimator.preset" in log


def test_journald_priority_prefixes(tmp_path):
    config = service_config(tmp_path)
    err = tmp_path / "stderr.txt"
    with open(err, "w") as f:
        st = os.fstat(f.fileno())
        env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        proc = subprocess.Popen([sys.executable, "-m", "motoekf", "run", "--config", str(config)],
                                stdout=subprocess.DEVNULL, stderr=f, env=env)
        try:
            deadline = time.monotonic() + 30
            while "bus virtual proc open" not in err.read_text() and time.monotonic() < deadline:
                time.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
    lines = err.read_text().splitlines()
    assert lines and all(line.startswith(("<6>", "<4>")) for line in lines), lines


@pytest.mark.parametrize(
    "old,new,reason",
    [
        ("dbc: ", "dbc: /nonexistent/x.dbc #", "dbc: file not found"),
        ("  gyro_x: IMU_GYRO.GyroX\n", "", "inputs.gyro_x: is required"),
        ("  # q: 1.0e-6 ", "  q: -1 ", "estimator.q: must be > 0"),
    ],
)
def test_bad_config_exits_78_from_run_and_check_config(tmp_path, old, new, reason):
    bad = service_config(tmp_path)
    text = bad.read_text()
    assert old in text
    bad.write_text(text.replace(old, new, 1))
    for cmd in (["run", "--config", str(bad)], ["check-config", str(bad)]):
        r = subprocess.run([sys.executable, "-m", "motoekf", *cmd], capture_output=True, text=True, timeout=60)
        assert r.returncode == 78, (cmd, r.stderr)
        assert str(bad) in r.stderr and reason in r.stderr, r.stderr


def kernel_has_socketcan() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def test_bus_not_there_at_start_keeps_retrying(tmp_path):
    """socketcan on an interface that does not exist: one warning, no exit, clean SIGTERM. On a
    kernel without SocketCAN at all (EAFNOSUPPORT, as in some containers) retrying cannot help:
    exit 78 with one line saying so."""
    config = service_config(tmp_path)
    config.write_text(config.read_text().replace("interface: virtual", "interface: socketcan")
                      .replace("channel: proc", "channel: nosuchcan0"))
    proc, err = start(config, tmp_path, {})
    if not kernel_has_socketcan():
        assert proc.wait(timeout=60) == 78
        log = err.read_text()
        assert "cannot work here" in log and "no SocketCAN" in log and "Traceback" not in log, log
        assert len([line for line in log.splitlines() if "ERROR" in line]) == 1, log
        return
    try:
        deadline = time.monotonic() + 30
        while "bus trouble" not in err.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.5)  # several retries
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    log = err.read_text()
    assert log.count("bus trouble") == 1, log


@pytest.mark.parametrize("interface,channel", [("pcan", "PCAN_USBBUS1"), ("kvaser", "0"), ("neovi", "1")])
def test_interface_without_its_vendor_library_is_a_config_error(tmp_path, interface, channel):
    """The real python-can interfaces, whose vendor libraries are absent here: exit 78 (systemd
    does not restart it, RestartPreventExitStatus=78), one clear line, no traceback, no retrying."""
    config = service_config(tmp_path)
    config.write_text(config.read_text().replace("interface: virtual", f"interface: {interface}")
                      .replace("channel: proc", f"channel: '{channel}'"))
    proc, err = start(config, tmp_path, {})
    try:
        code = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = err.read_text()
    if code is None and "bus trouble" in log:
        pytest.skip(f"{interface}'s library is installed here: no hardware is a bus that is down (retried)")
    assert code == 78, log
    errors = [line for line in log.splitlines() if " ERROR: " in line]
    assert len(errors) == 1 and "cannot work here" in errors[0] and f"'{interface}'" in errors[0], log
    assert "Traceback" not in log and "bus trouble" not in log, log
