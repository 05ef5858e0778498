"""The live driver: python-can bus -> AttitudePipeline -> attitude and diagnostics frames.

``motoekf run --config FILE``. Thin on purpose: decoding, sample assembly and
estimation are the pipeline's (the same code ``motoekf replay`` runs); this module
only owns the bus, time, signals, systemd notification and bus-trouble recovery.

- Input is never fatal: bad frames are counted by the pipeline and skipped. Nothing
  escapes the main loop: an exception from any stage (decode ... send) is counted,
  logged once per kind (then at most once a minute) and the loop goes on.
- Bus trouble (link down, interface gone or not there yet, transmit buffer full) is
  logged once per episode; the service keeps running and reconnects with backoff. An
  interface that cannot work here (driver or vendor library missing, settings refused)
  is a configuration error: exit 78.
- SIGTERM/SIGINT: clean stop, exit 0. SIGHUP: reload the config file in a worker thread
  while the loop goes on; the new pipeline takes over the estimator state whose
  settings did not change and is swapped in between two frames. A bad new config is
  refused (logged) and the old one kept.
- Frames on our own output IDs that we did not send (a second instance on the bus)
  are counted, logged once and shown in STATUS=.
- When the trigger message stops arriving, a 'not valid, IMU stale' attitude frame
  still goes out every ``heartbeat_s``, so consumers never see a silently stale
  estimate.
- Each step's attitude frame goes out at once, but at most one per half the attitude
  message's cycle time (its DBC GenMsgCycleTime, else ``outputs.attitude_cycle_s``, 10 ms)
  in the frames' own time: a babbling trigger is not mirrored; the steps left without a
  frame are counted (AttitudeSuppressed) and logged once.
- Frames go by their frame key (bus/frame_keys.py): a standard and an extended ID of one
  number are different messages, in the bus filters, the pipeline and our own outputs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import gc
import logging
import math
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import can

from ..attitude_pipeline import DEGRADED, IMU_STALE, INPUT_REJECTED, VALID, AttitudePipeline, AttitudeResult
from ..bus.attitude_frames import AttitudeFrameEncoder, DiagnosticsFrameEncoder
from ..bus.frame_keys import (
    EXTENDED_FLAG,
    EXTENDED_MASK,
    STANDARD_MASK,
    input_messages,
    key_text,
    message_key,
    output_messages,
)
from ..config import Config, load_config
from ..config.loader import interface_problem
from ..exit_codes import EX_CONFIG, EX_USAGE
from .sd_notify import SystemdNotifier

log = logging.getLogger("motoekf")

BusFactory = Callable[[Config], can.BusABC]


def bus_filters(config: Config) -> list[dict[str, Any]]:
    """Kernel (or python-can) receive filters: the input messages, and our own output messages (to notice
    another sender on them; what we send ourselves is not received back). Each matches its ID and its
    kind only (python-can's "extended"): a standard 0x100 and an extended 0x100 are different messages."""
    messages = {message_key(m): m for m in (*input_messages(config), *output_messages(config))}
    return [{"can_id": m.frame_id, "can_mask": EXTENDED_MASK if m.is_extended_frame else STANDARD_MASK,
             "extended": bool(m.is_extended_frame)} for _, m in sorted(messages.items())]


# SocketCAN's default receive buffer (net.core.rmem_default, ~200 kB) holds only about 200 frames:
# a service held up for a second (a loaded logger PC, a reload, a slow VM) would lose input frames.
RECEIVE_BUFFER_BYTES = 8 * 1024 * 1024


def open_bus(config: Config) -> can.BusABC:
    """Open the configured bus, ignoring python-can's config files and environment."""
    bus = can.Bus(
        interface=config.interface,
        channel=config.channel,
        ignore_config=True,
        can_filters=bus_filters(config),
        **config.bus_options,
    )
    enlarge_receive_buffer(bus)
    return bus


def enlarge_receive_buffer(bus: can.BusABC, size: int = RECEIVE_BUFFER_BYTES) -> int:
    """Ask the kernel for a larger receive buffer on a SocketCAN bus; the size granted (0: not a socket).

    SO_RCVBUFFORCE needs CAP_NET_ADMIN (root); without it SO_RCVBUF is capped at net.core.rmem_max.
    """
    sock = getattr(bus, "socket", None)
    if sock is None or not hasattr(sock, "setsockopt"):
        return 0
    import socket

    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return 0


def describe_bus_error(exc: BaseException) -> str:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    name = errno.errorcode.get(code, "") if isinstance(code, int) else ""
    hint = {"ENETDOWN": "link down", "ENODEV": "interface gone", "ENOBUFS": "transmit buffer full",
            "ENXIO": "no such device"}.get(name, "")
    text = str(exc) or type(exc).__name__
    return f"{text}" + (f" ({name}: {hint})" if name and hint else (f" ({name})" if name else ""))


# errnos that say this kernel or sandbox cannot give us a CAN socket at all (no retry helps)
_PLATFORM_ERRNOS = {errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT}


def interface_cannot_work(exc: BaseException) -> bool:
    """True when opening the bus failed in a way retrying cannot mend: a missing driver or vendor
    library, or settings python-can refuses. False for a bus that is merely down or not there yet.

    How python-can 4 reports these: an interface module that cannot be imported or used on this
    platform raises CanInterfaceNotImplementedError (a NotImplementedError; ixxat, vector, gs_usb,
    slcan without pyserial ...); ``neovi`` without python-ics raises ImportError; ``kvaser``
    without libcanlib raises NameError (its functions are never defined); ``pcan`` without
    libpcanbasic raises a bare OSError('... library not found.') with no errno; wrong or
    unknown settings raise TypeError or ValueError. A bus that is down raises
    CanInitializationError / CanOperationError or an OSError with an errno (ENODEV, ENETDOWN ...).
    """
    if isinstance(exc, NotImplementedError | ImportError | NameError | AttributeError | TypeError | ValueError):
        return True
    if isinstance(exc, OSError) and not isinstance(exc, can.CanError):
        if exc.errno in _PLATFORM_ERRNOS:
            return True
        text = str(exc).lower()
        return exc.errno is None and ("library" in text or "shared object" in text)
    return False


@dataclass
class ServiceCounters:
    attitude_sent: int = 0
    diagnostics_sent: int = 0
    heartbeats_sent: int = 0
    tx_errors: int = 0
    bus_errors: int = 0
    reconnects: int = 0
    reloads: int = 0
    reloads_refused: int = 0
    foreign_output_frames: int = 0  # frames on our output IDs that we did not send
    internal_errors: int = 0  # exceptions caught by the main loop's guard
    attitude_suppressed: int = 0  # steps without an attitude frame: the trigger came faster than its cycle allows


class _Outputs(NamedTuple):
    """What a config gives the service: built off the main loop on a reload, swapped in whole."""

    config: Config
    pipeline: AttitudePipeline
    attitude_encoder: AttitudeFrameEncoder
    diagnostics_encoders: tuple[DiagnosticsFrameEncoder, ...]
    output_keys: frozenset[int]  # our output messages' frame keys (bus/frame_keys.py)


def build_outputs(config: Config) -> _Outputs:
    """Pipeline and encoders for a config (no I/O, no service state: safe in a worker thread)."""
    attitude = AttitudeFrameEncoder(config.db, config.attitude_message, config.attitude_signals,
                                    cycle_s=config.attitude_cycle_s)
    diagnostics = tuple(DiagnosticsFrameEncoder(config.db, name) for name in config.diagnostics_messages)
    keys = frozenset(e.key for e in (attitude, *diagnostics))
    return _Outputs(config, AttitudePipeline(config), attitude, diagnostics, keys)


@dataclass
class _Fault:
    count: int = 0
    logged_at: float = -math.inf
    unlogged: int = 0


def _where(exc: BaseException) -> str:
    """'module.function' of the innermost motoekf frame of the traceback (else the innermost one)."""
    frames = traceback.extract_tb(exc.__traceback__)
    package = str(Path(__file__).resolve().parents[1])
    ours = [f for f in frames if f.filename.startswith(package)] or frames
    if not ours:
        return "?"
    f = ours[-1]
    return f"{Path(f.filename).stem}.{f.name}"


# s: an echo of one of our frames comes back within this (ms; udp_multicast under load: more), or not at all
ECHO_WINDOW_S = 1.0
# How a frame on our output IDs is told from our own echo, per interface as the service opens it (python-can):
# socketcan and virtual never hand a bus what it sent unless bus.options sets receive_own_messages; with it,
# virtual marks exactly our own frames is_rx False, while socketcan marks every frame sent from this host so
# (another process's too: a second motoekf on the logger PC), so there only the ledger of what we sent tells.
# Other interfaces: python-can's is_rx False where the driver marks our frames, else the ledger.
OWN_NEVER, OWN_MARKED, OWN_LEDGER, OWN_MARKED_OR_LEDGER = "never", "marked", "ledger", "marked or ledger"


def own_echo_rule(config: Config) -> str:
    """Which frames on our output IDs can be our own echoes on this config's bus (OWN_*)."""
    if config.interface in ("socketcan", "virtual"):
        if not config.bus_options.get("receive_own_messages"):
            return OWN_NEVER
        return OWN_MARKED if config.interface == "virtual" else OWN_LEDGER
    return OWN_MARKED_OR_LEDGER


class EchoLedger:
    """Our frames sent in the last ECHO_WINDOW_S (service clock, s), for recognising their echoes.

    Each echo takes one sent frame of the same key and payload off the ledger, so a second sender's identical
    frame beside our echo is still counted as foreign; however many frames we send in between, an echo within
    the window is recognised (the former 16-frame window missed echoes that came back late behind a burst).
    Bounded: at most what is sent in ECHO_WINDOW_S.
    """

    def __init__(self, window_s: float = ECHO_WINDOW_S) -> None:
        self.window_s = window_s
        self._order: deque[tuple[float, tuple[int, bytes]]] = deque()  # (time sent, (key, data)), oldest first
        self._pending: dict[tuple[int, bytes], deque[float]] = {}  # (key, data) -> send times not echoed yet

    def sent(self, key: int, data: bytes, now: float) -> None:
        """A frame we sent at now (s)."""
        if self.window_s <= 0.0:  # nothing we send comes back unmarked
            return
        self._expire(now)
        item = (key, data)
        self._order.append((now, item))
        self._pending.setdefault(item, deque()).append(now)

    def echoed(self, key: int, data: bytes, now: float) -> bool:
        """Whether a received frame is the echo of one we sent (taking the oldest such one off the ledger)."""
        self._expire(now)
        times = self._pending.get((key, data))
        if not times:
            return False
        times.popleft()
        if not times:
            del self._pending[(key, data)]
        return True

    def __len__(self) -> int:
        return sum(len(t) for t in self._pending.values())

    def _expire(self, now: float) -> None:
        order, pending = self._order, self._pending
        while order and not now - order[0][0] <= self.window_s:  # NaN times expire too
            sent_at, item = order.popleft()
            times = pending.get(item)
            if times and times[0] <= sent_at:  # not echoed (an echo takes the oldest first)
                times.popleft()
                if not times:
                    del pending[item]


class AttitudeService:
    """One long-running service instance; ``run()`` returns the exit status."""

    heartbeat_s = 0.1
    poll_s = 0.05
    backoff_initial_s = 0.05
    backoff_max_s = 1.0
    fault_log_interval_s = 60.0  # a repeated internal error is logged again at most this often
    max_fault_kinds = 64

    def __init__(
        self,
        config: Config,
        bus_factory: BusFactory = open_bus,
        notifier: SystemdNotifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_result: Callable[[AttitudeResult], None] | None = None,
        overrides: dict[str, Any] | None = None,
    ) -> None:
        self.overrides = overrides or {}  # command-line settings that survive a reload
        self.bus_factory = bus_factory
        self.notifier = notifier or SystemdNotifier()
        self.clock = clock
        self.on_result = on_result
        self.counters = ServiceCounters()
        self.bus: can.BusABC | None = None
        self._stop = False
        self._reload = False
        self._reload_thread: threading.Thread | None = None
        self._reload_outcome: _Outputs | BaseException | None = None
        self.exit_status = 0
        self._backoff = self.backoff_initial_s
        self._ready_sent = False
        self._rx_trouble: str | None = None  # episode in progress, or None
        self._tx_trouble: str | None = None
        self._carried: dict[str, int] = {}  # pipeline counters of pipelines replaced by reloads
        self._faults: dict[str, _Fault] = {}
        self._foreign_logged = False
        self._suppressed_logged = False
        # what we sent lately, for telling our unmarked echoes from another sender's frames (not kept where
        # nothing we send comes back: own_echo_rule, for the config running now)
        self._echoes = EchoLedger()
        self.last_result: AttitudeResult | None = None
        self._trust_flags = 0  # DEGRADED | INPUT_REJECTED of the last result that was valid or flagged
        self._trust_since = 0.0
        self._install(build_outputs(dataclasses.replace(config, **self.overrides)))

    # --- configuration -----------------------------------------------------------------
    def _install(self, new: _Outputs) -> None:
        """Swap in a config's pipeline and encoders (main loop, between two frames). A reload keeps
        the estimator state whose settings are unchanged and counts on from the old totals."""
        now = self.clock()
        if hasattr(self, "pipeline"):
            before = self.pipeline_totals()
            new.pipeline.adopt_state(self.pipeline)
            fresh = new.pipeline.counters()
            self._carried = {k: v - fresh.get(k, 0) for k, v in before.items()}
            new.attitude_encoder.counter = self.attitude_encoder.counter  # the rolling counter runs on
            old_pacer, new_pacer = self.attitude_encoder.pacer, new.attitude_encoder.pacer  # and so does the pacing
            new_pacer.tat, new_pacer.last_t = old_pacer.tat, old_pacer.last_t
            self._next_diag = min(self._next_diag, now + new.config.diagnostics_period_s)
        else:
            self._last_output = now
            self._next_diag = now + new.config.diagnostics_period_s
            self._next_status = now
        self.config = new.config
        self.pipeline = new.pipeline
        self.attitude_encoder = new.attitude_encoder
        self.diagnostics_encoders = new.diagnostics_encoders
        self._output_keys = new.output_keys

    def pipeline_totals(self) -> dict[str, int]:
        """The pipeline's counters since start (across reloads)."""
        current = self.pipeline.counters()
        return {k: current.get(k, 0) + self._carried.get(k, 0) for k in {*current, *self._carried}}

    def counter_totals(self) -> dict[str, int]:
        """Cumulative counters since start (across reloads), keyed by DBC signal name: the
        pipeline's, plus the service's own. FramesReceived counts every frame received."""
        totals = self.pipeline_totals()
        foreign = self.counters.foreign_output_frames
        totals["FramesReceived"] = totals.get("FramesReceived", 0) + foreign
        totals["ForeignOutputFrames"] = foreign
        totals["InternalErrors"] = self.counters.internal_errors
        totals["AttitudeSuppressed"] = self.counters.attitude_suppressed
        return totals

    def request_stop(self, *_: Any) -> None:
        self._stop = True

    def request_reload(self, *_: Any) -> None:
        self._reload = True

    def _start_reload(self) -> None:
        """Read the config and build its pipeline in a worker thread; the loop goes on meanwhile."""
        if self._reload_thread is not None:
            return  # one at a time; the request stays pending and runs after this one
        self._reload = False
        self.notifier.reloading()
        path, overrides = self.config.path, dict(self.overrides)

        def work() -> None:
            # A big DBC is some 300 000 objects: a full garbage collection among them holds the GIL
            # (and so the loop) for 0.3-0.6 s. They have no reference cycles (plain reference
            # counting frees an old database), so: no collection while building, and the new
            # objects go into the permanent generation that collections skip (gc.freeze).
            enabled = gc.isenabled()
            gc.disable()
            try:
                outcome: _Outputs | BaseException = build_outputs(
                    dataclasses.replace(load_config(path), **overrides))
            except Exception as exc:  # noqa: BLE001 - a reload must never take the running service down
                outcome = exc
            finally:
                gc.freeze()
                if enabled:
                    gc.enable()
            self._reload_outcome = outcome

        self._reload_thread = threading.Thread(target=work, name="motoekf-reload", daemon=True)
        self._reload_thread.start()

    def _finish_reload(self) -> None:
        """The worker is done: swap its pipeline in (or log why not)."""
        outcome, self._reload_outcome = self._reload_outcome, None
        self._reload_thread = None
        old = self.config
        if isinstance(outcome, BaseException):
            self.counters.reloads_refused += 1
            log.error("reload refused, keeping the running config: %s", outcome)
        elif outcome is not None:
            self._install(outcome)
            new = outcome.config
            bus_changed = (new.interface, new.channel, new.bus_options, bus_filters(new)) != (
                old.interface, old.channel, old.bus_options, bus_filters(old))
            self.counters.reloads += 1
            log.info("reloaded %s%s", old.path, " (bus re-opened)" if bus_changed else "")
            if bus_changed:
                self._close_bus()
        self.notifier.notify("READY=1", f"STATUS={self.status_line()}")

    def wait_for_reload(self, timeout: float | None = None) -> None:
        """Block until a reload in progress has been built (tests); the next step swaps it in."""
        thread = self._reload_thread
        if thread is not None:
            thread.join(timeout)

    # --- faults --------------------------------------------------------------------------
    def _fault(self, stage: str, exc: BaseException) -> None:
        """An exception the loop caught: count it; log the first of each kind, then at most once
        per fault_log_interval_s with how many came since."""
        self.counters.internal_errors += 1
        kind = f"{stage}: {type(exc).__name__} in {_where(exc)}"
        if kind not in self._faults and len(self._faults) >= self.max_fault_kinds:
            kind = "other kinds"
        f = self._faults.setdefault(kind, _Fault())
        f.count += 1
        now = self.clock()
        if f.count == 1:
            log.error("internal error (%s): %s; counted, the service goes on", kind, exc)
            log.debug("traceback of the first %s", kind, exc_info=exc)
        elif now - f.logged_at >= self.fault_log_interval_s:
            log.error("internal error (%s) %d more times since; last: %s", kind, f.unlogged + 1, exc)
        else:
            f.unlogged += 1
            return
        f.logged_at = now
        f.unlogged = 0

    # --- bus -----------------------------------------------------------------------------
    def _close_bus(self) -> None:
        if self.bus is not None:
            with contextlib.suppress(Exception):  # closing a broken bus must not stop us
                self.bus.shutdown()
            self.bus = None

    def _open_bus(self) -> bool:
        try:
            self.bus = self.bus_factory(self.config)
        except Exception as exc:  # noqa: BLE001 - sorted below; nothing escapes
            where = f"{self.config.path}: bus.interface {self.config.interface!r} channel {self.config.channel!r}"
            if interface_cannot_work(exc):
                if getattr(exc, "errno", None) in _PLATFORM_ERRNOS:
                    hint = " (this kernel has no SocketCAN, or the sandbox forbids AF_CAN)"
                elif isinstance(exc, TypeError | ValueError):
                    hint = " (python-can refuses these settings: bus.channel, bus.options)"
                else:
                    hint = " (its driver or vendor library is missing)"
                log.error("%s cannot work here: %s: %s%s", where, type(exc).__name__, exc, hint)
                self.exit_status = EX_CONFIG
                self._stop = True
                return False
            if not isinstance(exc, can.CanError | OSError):
                self._fault("bus open", exc)
            self._rx_episode(f"cannot open {self.config.interface} {self.config.channel}: "
                             f"{describe_bus_error(exc)}")
            self._announce_ready()
            return False
        log.log(logging.INFO if not self._ready_sent else logging.DEBUG, "bus %s %s open, filters %s",
                self.config.interface, self.config.channel,
                ", ".join(f"0x{f['can_id']:X}" for f in bus_filters(self.config)))
        self._announce_ready()
        return True

    def _announce_ready(self) -> None:
        """READY=1 once, after the first attempt to open the bus, whatever its outcome: a bus that
        is not there yet is an operating state (STATUS says so), not a failure to start."""
        if not self._ready_sent:
            self._ready_sent = True
            self.notifier.ready(self.status_line())

    def _rx_episode(self, what: str) -> None:
        self.counters.bus_errors += 1
        if self._rx_trouble is None:
            self._rx_trouble = what
            self._trouble_since = self.clock()
            log.warning("bus trouble: %s; retrying with backoff", what)

    def _rx_recovered(self) -> None:
        self._backoff = self.backoff_initial_s
        if self._rx_trouble is not None:
            self.counters.reconnects += 1
            log.info("bus back after %.1f s (%s)", self.clock() - self._trouble_since, self._rx_trouble)
            self._rx_trouble = None

    def _send(self, frame_id: int, data: bytes, extended: bool) -> bool:
        """Send one frame (ID, payload, extended); True if the bus took it. Failures are counted and logged."""
        if self.bus is None:
            return False
        try:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended))
        except (can.CanError, OSError) as exc:
            self.counters.tx_errors += 1
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            if code in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF):
                self._rx_episode(f"send failed: {describe_bus_error(exc)}")
                self._close_bus()
            elif self._tx_trouble is None:
                self._tx_trouble = describe_bus_error(exc)
                log.warning("cannot transmit: %s; dropping frames until it clears", self._tx_trouble)
            return False
        except Exception as exc:  # noqa: BLE001 - an interface's own bug must not stop us
            self.counters.tx_errors += 1
            self._fault("send", exc)
            return False
        if own_echo_rule(self.config) in (OWN_LEDGER, OWN_MARKED_OR_LEDGER):
            self._echoes.sent(frame_id | EXTENDED_FLAG if extended else frame_id, bytes(data), self.clock())
        if self._tx_trouble is not None:
            log.info("transmit recovered (%s)", self._tx_trouble)
            self._tx_trouble = None
        return True

    # --- output --------------------------------------------------------------------------
    def _answer(self, result: AttitudeResult) -> None:
        """A step's result: its attitude frame, unless one went out less than the encoder's minimum period
        (half the attitude cycle) ago in bus time; then it is counted (AttitudeSuppressed), logged once."""
        if self.attitude_encoder.due(result.t):
            self._publish(result, self.clock())
            return
        self.counters.attitude_suppressed += 1
        if not self._suppressed_logged:
            self._suppressed_logged = True
            enc = self.attitude_encoder
            log.warning("trigger frames come more often than once per %.1f ms (half the attitude cycle of %.1f ms) "
                        "on %s %s (a babbling sender?): attitude frames held back, counted as AttitudeSuppressed",
                        1e3 * enc.pacer.min_period_s, 1e3 * enc.cycle_s, self.config.interface, self.config.channel)

    def _publish(self, result: AttitudeResult, now: float) -> None:
        enc = self.attitude_encoder
        self._last_output = now
        self._log_trust(result)
        try:
            data = enc.encode(result)
        except Exception as exc:  # noqa: BLE001 - say 'not valid' rather than nothing
            self._fault("encoding", exc)
            data = enc.encode_not_valid()
        if self._send(enc.frame_id, data, enc.is_extended):
            self.counters.attitude_sent += 1
        if self.on_result is not None:
            self.on_result(result)

    def _log_trust(self, result: AttitudeResult) -> None:
        """One log line when the output turns degraded or input-rejected, and one when it is trusted again."""
        bad = result.status & (DEGRADED | INPUT_REJECTED)
        was = self._trust_flags
        if bad and not was:
            what = " and ".join(w for w, bit in (("degraded: the accelerometers and the model disagree persistently",
                                                   DEGRADED), ("inputs rejected by the checks", INPUT_REJECTED))
                                if bad & bit)
            log.info("attitude not valid: %s (checks 0x%X)", what, result.checks)
            self._trust_since = result.t
        elif was and not bad and result.status & VALID:
            log.info("attitude valid again after %.1f s", result.t - self._trust_since)
        if bad or result.status & VALID:
            self._trust_flags = bad

    def _heartbeat(self, now: float) -> None:
        """No estimator step for a while: say 'not valid, IMU stale' with the last estimate."""
        last = self.last_result
        if last is None:
            result = AttitudeResult(math.nan, 0.0, 0.0, math.inf, math.inf, math.nan, math.nan, 0.0, IMU_STALE,
                                    0.0)
        else:
            result = AttitudeResult(last.t, last.roll, last.pitch, last.roll_std, last.pitch_std, last.speed,
                                    last.accel, last.baseline_roll, (last.status & ~VALID) | IMU_STALE,
                                    last.nis, last.innovation)
        self.counters.heartbeats_sent += 1
        self._publish(result, now)

    def status_line(self) -> str:
        totals = self.counter_totals()
        r = self.last_result
        est = (f"roll {math.degrees(r.roll):+.1f} deg pitch {math.degrees(r.pitch):+.1f} deg "
               f"V {r.speed:.1f} m/s {'valid' if r.valid else 'NOT valid'}") if r else "no estimate yet"
        bus = "bus down" if self._rx_trouble else ("bus up" if self.bus is not None else "bus not open")
        line = (f"{est}; {totals['FramesReceived']} frames, {totals['DecodeErrors']} decode errors, "
                f"{totals['Resets']} resets; {bus}")
        if self.counters.foreign_output_frames:
            line += (f"; {self.counters.foreign_output_frames} FOREIGN frames on our output IDs "
                     "(another sender?)")
        if self.counters.internal_errors:
            line += f"; {self.counters.internal_errors} internal errors"
        if self.counters.attitude_suppressed:
            line += f"; {self.counters.attitude_suppressed} attitude frames held back (trigger too fast)"
        return line

    def _periodic(self, now: float) -> None:
        if self._ready_sent and now - self._last_output >= self.heartbeat_s and self.bus is not None:
            self._guarded("heartbeat", self._heartbeat, now)
        if now >= self._next_diag:
            self._next_diag = max(self._next_diag + self.config.diagnostics_period_s, now)
            self._guarded("diagnostics", self._send_diagnostics)
        if now >= self._next_status:
            self._next_status = now + 1.0
            self._guarded("status", lambda: self.notifier.status(self.status_line()))
        self.notifier.watchdog(now)

    def _send_diagnostics(self) -> None:
        """Every configured diagnostics message, each encoded from the same counters."""
        totals = self.counter_totals()
        for enc in self.diagnostics_encoders:
            try:
                data = enc.encode(totals)
            except Exception as exc:  # noqa: BLE001 - one bad message must not hold back the others
                self._fault("diagnostics encoding", exc)
                continue
            if self._send(enc.frame_id, data, enc.is_extended):
                self.counters.diagnostics_sent += 1

    def _guarded(self, stage: str, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - nothing escapes the main loop
            self._fault(stage, exc)

    # --- main loop -----------------------------------------------------------------------
    def _foreign(self, msg: can.Message, key: int) -> None:
        """A frame with one of our output keys reached us: count it unless it is our own echo."""
        if self._own_echo(msg, key):
            # python-can marks our own frames is_rx=False; some interfaces echo them without it
            c = self.pipeline.decoder.counters
            c.received += 1
            c.ignored += 1
            return
        self.counters.foreign_output_frames += 1
        if not self._foreign_logged:
            self._foreign_logged = True
            log.error("another sender on our output ID %s on %s %s (a second motoekf on this bus?): "
                      "consumers see two attitude streams; counted as ForeignOutputFrames",
                      key_text(key), self.config.interface, self.config.channel)

    def _own_echo(self, msg: can.Message, key: int) -> bool:
        """Whether a frame on one of our output keys is our own echo (own_echo_rule)."""
        rule = own_echo_rule(self.config)
        if rule == OWN_NEVER:
            return False
        if rule != OWN_LEDGER and msg.is_rx is False:
            return True
        return rule != OWN_MARKED and self._echoes.echoed(key, bytes(msg.data), self.clock())

    def handle_message(self, msg: can.Message) -> AttitudeResult | None:
        """Feed one received message to the pipeline and answer its result, if any (``_answer``)."""
        if msg.is_error_frame or msg.is_remote_frame:
            c = self.pipeline.decoder.counters
            c.received += 1
            c.ignored += 1
            return None
        key = msg.arbitration_id | EXTENDED_FLAG if msg.is_extended_id else msg.arbitration_id
        if key in self._output_keys:
            self._foreign(msg, key)
            return None
        result = self.pipeline.process(msg.timestamp, key, bytes(msg.data))
        if result is not None:
            self.last_result = result
            self._answer(result)
        return result

    def step(self) -> None:
        """One iteration: open the bus if needed, receive one message (or time out), periodic work.
        Never raises: whatever a stage raises is counted and logged (``_fault``)."""
        try:
            self._step()
        except Exception as exc:  # noqa: BLE001 - nothing escapes the main loop, ever
            self._fault("loop", exc)

    def _step(self) -> None:
        if self._reload_outcome is not None:
            self._finish_reload()
        if self._reload:
            self._start_reload()
        if self.bus is None and not self._open_bus():
            if self._stop:
                return
            self._sleep(self._backoff)
            self._backoff = min(self._backoff * 2, self.backoff_max_s)
            self._periodic(self.clock())
            return
        try:
            msg = self.bus.recv(timeout=self.poll_s)  # type: ignore[union-attr]
        except Exception as exc:  # noqa: BLE001 - any receive failure: reopen the bus with backoff
            if not isinstance(exc, can.CanError | OSError | ValueError):
                self._fault("receive", exc)
            self._rx_episode(f"receive failed: {describe_bus_error(exc)}")
            self._close_bus()
            self._sleep(self._backoff)
            self._backoff = min(self._backoff * 2, self.backoff_max_s)
            return
        if msg is not None:
            self._rx_recovered()
            try:
                self.handle_message(msg)
            except Exception as exc:  # noqa: BLE001 - a frame never costs more than a count
                self._fault("frame", exc)
        self._periodic(self.clock())

    def _sleep(self, seconds: float) -> None:
        """Real sleep (backoff), cut short by a stop or reload request."""
        end = time.monotonic() + seconds
        while not self._stop and not self._reload and time.monotonic() < end:
            time.sleep(min(0.02, max(0.0, end - time.monotonic())))

    def run(self, duration_s: float | None = None, install_signals: bool = True) -> int:
        """Serve until SIGTERM/SIGINT (or for duration_s seconds); returns the exit status (0)."""
        if install_signals:
            signal.signal(signal.SIGTERM, self.request_stop)
            signal.signal(signal.SIGINT, self.request_stop)
            signal.signal(signal.SIGHUP, self.request_reload)
        self._backoff = self.backoff_initial_s
        gc.freeze()  # the config's DBC and all that lives from start: collections need not walk them
        end = None if duration_s is None else self.clock() + duration_s
        try:
            while not self._stop and (end is None or self.clock() < end):
                self.step()
        finally:
            self.notifier.stopping()
            self._close_bus()
            log.info("stopped: %s", self.status_line())
        return self.exit_status


def add_run_arguments(parser: Any) -> None:
    from ..config import DEFAULT_CONFIG

    parser.add_argument("--config", "-c", default=str(DEFAULT_CONFIG), help="config YAML (default: %(default)s)")
    parser.add_argument("--interface", help="override bus.interface of the config")
    parser.add_argument("--channel", help="override bus.channel of the config (e.g. vcan0)")
    parser.add_argument("--verbose", "-v", action="store_true")


def run_command(args: Any) -> int:
    from ..config import ConfigError
    from .service_logging import setup_logging

    problem = interface_problem(args.interface) if args.interface else None  # as the config's bus.interface
    if problem:
        print(f"motoekf run: --interface: {problem}", file=sys.stderr)
        return EX_USAGE  # before any logging is set up: a usage error leaves nothing behind
    setup_logging(args.verbose)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return EX_CONFIG
    overrides = {k: v for k, v in (("interface", args.interface), ("channel", args.channel)) if v}
    return AttitudeService(config, overrides=overrides).run()
