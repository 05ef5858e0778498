"""The live driver: python-can bus -> AttitudePipeline -> attitude and diagnostics frames.

``motoekf run --config FILE``. Thin on purpose: decoding, sample assembly and
estimation are the pipeline's (the same code ``motoekf replay`` runs); this module
only owns the bus, time, signals, systemd notification and bus-trouble recovery.

- Input is never fatal: bad frames are counted by the decoder and skipped.
- Bus trouble (link down, interface gone or not there yet, transmit buffer full) is
  logged once per episode; the service keeps running and reconnects with backoff.
- SIGTERM/SIGINT: clean stop, exit 0. SIGHUP: reload the config file; a bad new
  config is refused (logged) and the old one kept.
- When the trigger message stops arriving, a 'not valid, IMU stale' attitude frame
  still goes out every ``heartbeat_s``, so consumers never see a silently stale
  estimate.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from ..attitude_pipeline import IMU_STALE, VALID, AttitudePipeline, AttitudeResult
from ..bus.attitude_frames import AttitudeFrameEncoder, DiagnosticsFrameEncoder
from ..config import EX_CONFIG, Config, load_config
from .sd_notify import SystemdNotifier

log = logging.getLogger("motoekf")

BusFactory = Callable[[Config], can.BusABC]


def bus_filters(config: Config) -> list[dict[str, Any]]:
    """Kernel (or python-can) receive filters: exactly the input IDs."""
    filters = []
    for frame_id in config.input_ids:
        message = config.db.get_message_by_frame_id(frame_id)
        ext = bool(message.is_extended_frame)
        filters.append({"can_id": frame_id, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
    return filters


def open_bus(config: Config) -> can.BusABC:
    """Open the configured bus, ignoring python-can's config files and environment."""
    return can.Bus(
        interface=config.interface,
        channel=config.channel,
        ignore_config=True,
        can_filters=bus_filters(config),
        **config.bus_options,
    )


def describe_bus_error(exc: BaseException) -> str:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    name = errno.errorcode.get(code, "") if isinstance(code, int) else ""
    hint = {"ENETDOWN": "link down", "ENODEV": "interface gone", "ENOBUFS": "transmit buffer full",
            "ENXIO": "no such device"}.get(name, "")
    text = str(exc) or type(exc).__name__
    return f"{text}" + (f" ({name}: {hint})" if name and hint else (f" ({name})" if name else ""))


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


class AttitudeService:
    """One long-running service instance; ``run()`` returns the exit status."""

    heartbeat_s = 0.1
    poll_s = 0.05
    backoff_initial_s = 0.05
    backoff_max_s = 1.0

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
        self.exit_status = 0
        self._backoff = self.backoff_initial_s
        self._ready_sent = False
        self._rx_trouble: str | None = None  # episode in progress, or None
        self._tx_trouble: str | None = None
        self._carried: dict[str, int] = {}  # counters of pipelines replaced by a reload
        self._apply_config(dataclasses.replace(config, **self.overrides))

    # --- configuration -----------------------------------------------------------------
    def _apply_config(self, config: Config) -> None:
        """Build the pipeline and encoders for a config, then swap them in (nothing changes on failure)."""
        pipeline = AttitudePipeline(config)
        attitude_encoder = AttitudeFrameEncoder(config.db, config.attitude_message)
        diagnostics_encoder = DiagnosticsFrameEncoder(config.db, config.diagnostics_message)
        if hasattr(self, "pipeline"):
            for key, value in self.counter_totals().items():
                self._carried[key] = value
            attitude_encoder.counter = self.attitude_encoder.counter  # the rolling counter runs on
        self.config = config
        self.pipeline = pipeline
        self.attitude_encoder = attitude_encoder
        self.diagnostics_encoder = diagnostics_encoder
        self.last_result: AttitudeResult | None = None
        self._last_output = self.clock()
        self._next_diag = self.clock() + config.diagnostics_period_s
        self._next_status = self.clock()

    def counter_totals(self) -> dict[str, int]:
        """Cumulative counters since start (across reloads)."""
        c = self.pipeline.decoder.counters
        current = {
            "FramesReceived": c.received,
            "DecodeErrors": c.decode_errors,
            "Ignored": c.ignored,
            "StaleEvents": self.pipeline.stats.stale_events,
            "Resets": self.pipeline.resets,
            "RejectedSamples": self.pipeline.stats.rejected_samples,
        }
        return {k: v + self._carried.get(k, 0) for k, v in current.items()}

    def request_stop(self, *_: Any) -> None:
        self._stop = True

    def request_reload(self, *_: Any) -> None:
        self._reload = True

    def _do_reload(self) -> None:
        self._reload = False
        self.notifier.reloading()
        path = self.config.path
        old = self.config
        try:
            new = dataclasses.replace(load_config(path), **self.overrides)
            self._apply_config(new)
        except Exception as exc:  # noqa: BLE001 - a reload must never take the running service down
            self.counters.reloads_refused += 1
            log.error("reload refused, keeping the running config: %s", exc)
        else:
            bus_changed = (new.interface, new.channel, new.bus_options, new.input_ids) != (
                old.interface, old.channel, old.bus_options, old.input_ids)
            self.counters.reloads += 1
            log.info("reloaded %s%s", path, " (bus re-opened)" if bus_changed else "")
            if bus_changed:
                self._close_bus()
        self.notifier.notify("READY=1", f"STATUS={self.status_line()}")

    # --- bus -----------------------------------------------------------------------------
    def _close_bus(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:  # noqa: BLE001 - closing a broken bus must not stop us
                pass
            self.bus = None

    def _open_bus(self) -> bool:
        try:
            self.bus = self.bus_factory(self.config)
        except (TypeError, NotImplementedError, can.CanInterfaceNotImplementedError) as exc:
            # python-can refuses the settings themselves: retrying cannot help
            log.error("%s: bus settings refused by python-can (%s %s): %s", self.config.path,
                      self.config.interface, self.config.channel, exc)
            self.exit_status = EX_CONFIG
            self._stop = True
            return False
        except (can.CanError, OSError, ValueError) as exc:
            self._rx_episode(f"cannot open {self.config.interface} {self.config.channel}: "
                             f"{describe_bus_error(exc)}")
            self._announce_ready()
            return False
        log.log(logging.INFO if not self._ready_sent else logging.DEBUG, "bus %s %s open, filters %s",
                self.config.interface, self.config.channel, ", ".join(f"0x{i:X}" for i in self.config.input_ids))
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
        if self.bus is None:
            return False
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=extended)
        try:
            self.bus.send(msg)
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
        if self._tx_trouble is not None:
            log.info("transmit recovered (%s)", self._tx_trouble)
            self._tx_trouble = None
        return True

    # --- output --------------------------------------------------------------------------
    def _publish(self, result: AttitudeResult, now: float) -> None:
        enc = self.attitude_encoder
        if self._send(enc.frame_id, enc.encode(result), enc.is_extended):
            self.counters.attitude_sent += 1
        self._last_output = now
        if self.on_result is not None:
            self.on_result(result)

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
        bus = "bus down" if self._rx_trouble else "bus up"
        return (f"{est}; {totals['FramesReceived']} frames, {totals['DecodeErrors']} decode errors, "
                f"{totals['Resets']} resets; {bus}")

    def _periodic(self, now: float) -> None:
        if self._ready_sent and now - self._last_output >= self.heartbeat_s and self.bus is not None:
            self._heartbeat(now)
        if now >= self._next_diag:
            self._next_diag = max(self._next_diag + self.config.diagnostics_period_s, now)
            enc = self.diagnostics_encoder
            if self._send(enc.frame_id, enc.encode(self.counter_totals()), enc.is_extended):
                self.counters.diagnostics_sent += 1
        if now >= self._next_status:
            self._next_status = now + 1.0
            self.notifier.status(self.status_line())
        self.notifier.watchdog(now)

    # --- main loop -----------------------------------------------------------------------
    def handle_message(self, msg: can.Message) -> AttitudeResult | None:
        """Feed one received message to the pipeline and publish its result, if any."""
        if msg.is_error_frame or msg.is_remote_frame:
            c = self.pipeline.decoder.counters
            c.received += 1
            c.ignored += 1
            return None
        result = self.pipeline.process(msg.timestamp, msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        if result is not None:
            self.last_result = result
            self._publish(result, self.clock())
        return result

    def step(self) -> None:
        """One iteration: open the bus if needed, receive one message (or time out), periodic work."""
        if self._reload:
            self._do_reload()
        if self.bus is None and not self._open_bus():
            self._sleep(self._backoff)
            self._backoff = min(self._backoff * 2, self.backoff_max_s)
            self._periodic(self.clock())
            return
        try:
            msg = self.bus.recv(timeout=self.poll_s)  # type: ignore[union-attr]
        except (can.CanError, OSError, ValueError) as exc:
            self._rx_episode(f"receive failed: {describe_bus_error(exc)}")
            self._close_bus()
            self._sleep(self._backoff)
            self._backoff = min(self._backoff * 2, self.backoff_max_s)
            return
        if msg is not None:
            self._rx_recovered()
            self.handle_message(msg)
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

    setup_logging(args.verbose)
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        log.error("%s", exc)
        return EX_CONFIG
    overrides = {k: v for k, v in (("interface", args.interface), ("channel", args.channel)) if v}
    return AttitudeService(config, overrides=overrides).run()
