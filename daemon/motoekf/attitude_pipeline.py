"""The one pipeline: CAN frame -> decoded inputs -> sample -> EKF + baseline -> result.

Plain objects, no I/O. ``motoekf run`` feeds it from a python-can bus, ``motoekf
replay`` from a log file; the same frames give the same results.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from .bus.e2e import E2eGuard
from .bus.frame_decoder import FrameDecoder
from .bus.sample_assembler import Sample, SampleAssembler
from .config import Config
from .estimation import input_integrity
from .estimation.attitude_bias_ekf import AttitudeBiasEKF
from .estimation.attitude_bias_ekf_step import A_CORR_PITCH, A_CORR_ROLL
from .estimation.attitude_ekf import AttitudeEKF
from .estimation.attitude_result import (  # noqa: F401  (re-exported: the pipeline's result and status bits)
    CHECK_FROZEN,
    CHECK_GATED_X,
    CHECK_GATED_Y,
    CHECK_GATED_Z,
    CHECK_INPUT_LOST,
    CHECK_OUT_OF_RANGE,
    CHECK_REPEATED,
    CHECK_SPEED_JUMP,
    CONVERGING,
    DEGRADED,
    IMU_STALE,
    INPUT_REJECTED,
    SPEED_STALE,
    STANDSTILL,
    STATUS_BITS,
    VALID,
    WHEEL_DISAGREE,
    AttitudeResult,
)
from .estimation.correction_monitor import CorrectionMonitor
from .estimation.frequency_separation import FrequencySeparationRoll
from .estimation.gyro_bias import StandstillGyroBias
from .estimation.innovation_monitor import InnovationMonitor
from .estimation.wheel_speed import accel_long_variance, speed_at_lean

CLOCK_STEP_S = 1.0  # a frame this much older than the newest one means the host clock stepped back
# a receive time beyond this (s, either sign; 1e10 s is the year 2286 as a Unix time) is no time at all
MAX_ABS_TIMESTAMP_S = 1e10

@dataclass
class PipelineStats:
    samples: int = 0
    rejected_samples: int = 0
    stale_events: int = 0
    clock_steps: int = 0  # host clock stepped backwards: estimator state restarted
    bad_timestamps: int = 0  # frames dropped for a non-finite or absurd receive time


# The pipeline's objects with state over time, by attribute, each with the Config fields it is
# built from: on a reload, ``adopt_state`` takes the old pipeline's object over, whole, when those
# fields are equal (so the filter keeps its estimate and its learned bias). A new such object: one
# line here. The assembler's group holds the pipeline's own time state that belongs with it.
STATE_OBJECTS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (("ekf",), ("ekf", "gravity")),
    (("bias_ekf", "monitor", "corrections", "integrity", "_settled_start", "_corrected_start"),
     ("bias_ekf", "gravity")),
    (("baseline",), ("baseline_crossover_hz", "gravity", "ekf")),
    # _anchored counts gyro_bias.updates: it goes where gyro_bias goes
    (("gyro_bias", "_anchored"),
     ("initial_gyro_bias", "gyro_bias_min_s", "gyro_bias_at_standstill", "gyro_bias_motion_s")),
    (("assembler", "_last_t", "_was_stale"),
     ("imu", "imu_matrix", "wheels", "trigger_id", "stale_imu_s", "stale_wheel_s", "speed_source", "standstill_s",
      "disagree_rel", "disagree_abs_mps")),
)


class AttitudePipeline:
    """Frames in, one ``AttitudeResult`` per trigger frame out."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.decoder = FrameDecoder(config)
        self.assembler = SampleAssembler(config, {i: self.decoder.keys(i) for i in self.decoder.frame_ids})
        self.ekf = AttitudeEKF(config.ekf, gravity=config.gravity)  # the paper's, as published
        self.bias_ekf = AttitudeBiasEKF(config.bias_ekf, gravity=config.gravity)  # the default
        # offline: called after each of the default filter's steps with its inputs (t, raw gyro, accel, wheel
        # V and dV/dt, crown ratio, measure, the standstill bias anchored before it or None), for the bank
        self.bias_ekf_inputs: Callable[..., None] | None = None
        # offline: called before each step of the paper's filter with its inputs (t, gyro less the standstill
        # bias, accel, wheel V and dV/dt, crown ratio, measure), for the bank of ``motoekf tune``
        self.paper_ekf_inputs: Callable[..., None] | None = None
        self.monitor = InnovationMonitor()
        self.corrections = CorrectionMonitor()
        self._settled_start: float | None = None  # the default filter's start_time it was found converged for
        self._corrected_start: float | None = None  # the start_time the correction sums belong to
        self.integrity = input_integrity.InputIntegrity()
        self._anchored = 0  # standstill bias estimates given to the bias EKF so far
        self.baseline = FrequencySeparationRoll(
            config.baseline_crossover_hz, gravity=config.gravity, max_gap_s=config.ekf.max_gap_s
        )
        self.e2e = E2eGuard(config) if config.e2e else None  # inputs.e2e: CRC, alive counter, status
        self.stats = PipelineStats()
        self._was_stale = {"imu": True, "speed": True}  # not yet fresh at start is no event
        self._settle_s = config.settle_s
        self._last_t = -math.inf
        self.gyro_bias = StandstillGyroBias(config.initial_gyro_bias, config.gyro_bias_min_s,
                                            enabled=config.gyro_bias_at_standstill,
                                            motion_tau_s=config.gyro_bias_motion_s)
        # rolling radius shrinks with lean: V_true = V_wheel * (1 - crown/radius * (1 - cos(roll)))
        self._crown_ratio = {name: (w.crown_radius_m / w.radius_m if w else 0.0) for name, w in config.wheels.items()}
        # settings read on every sample, looked up once here
        self._paper = config.model == "paper"
        self._lean_rate_term = config.lean_rate_term
        self._max_valid_std = config.max_valid_std
        self._resettle_s = min(config.settle_s, config.resettle_s)
        self._gravity = config.gravity

    @property
    def resets(self) -> int:
        """(Re)initialisations of the filter that drives the outputs."""
        return self.output_filter.resets

    @property
    def output_filter(self) -> AttitudeEKF | AttitudeBiasEKF:
        """The filter the outputs come from (config estimator.model)."""
        return self.ekf if self._paper else self.bias_ekf

    def adopt_state(self, old: AttitudePipeline) -> list[str]:
        """Take over old's objects with state over time (STATE_OBJECTS) whose settings are equal.

        For a reload: call it between two samples, then feed this pipeline instead of old.
        Returns the attributes taken over. Counters of adopted objects run on.
        """
        taken = []
        for attributes, fields in STATE_OBJECTS:
            if all(getattr(self.config, f) == getattr(old.config, f) for f in fields) and all(
                    hasattr(old, a) for a in attributes):
                for a in attributes:
                    setattr(self, a, getattr(old, a))
                taken.extend(attributes)
        return taken

    def restart(self) -> None:
        """Forget every time-dependent state (inputs, wheels, filters); keep counters and the gyro bias."""
        self.assembler.reset()
        self.ekf.reinitialise()
        self.bias_ekf.reinitialise()
        self.monitor.reset()
        self.corrections.reset()
        self._settled_start = self._corrected_start = None
        self.integrity.reset()
        self.baseline.reset()
        self.gyro_bias.reset()
        if self.e2e is not None:
            self.e2e.reset()
        self._last_t = -math.inf
        self._was_stale = {"imu": True, "speed": True}

    def counters(self) -> dict[str, int]:
        """Every pipeline-level counter since this pipeline was built, keyed by DBC signal name.

        Each frame given to ``process`` lands in exactly one of Ignored, BadTimestamps,
        DecodeErrors or decoded (FramesReceived counts them all). Keys that are not DBC
        signals (Ignored, RejectedSamples) are for the service's status line.
        """
        c, s = self.decoder.counters, self.stats
        e = self.e2e.counters if self.e2e is not None else None  # dropped frames count as decoded
        return {
            "FramesReceived": c.received + s.bad_timestamps,
            "Ignored": c.ignored,
            "DecodeErrors": c.decode_errors,
            "StaleEvents": s.stale_events,
            "Resets": self.resets,
            "RejectedSamples": s.rejected_samples,
            "BadTimestamps": s.bad_timestamps,
            "ImuFrozen": self.integrity.frozen,
            "InputOutOfRange": self.integrity.out_of_range,
            "SpeedJumps": self.integrity.speed_jumps,
            "InnovationGated": sum(self.bias_ekf.gated),
            "E2eCounterErrors": e.counter_errors if e else 0,
            "E2eCrcErrors": e.crc_errors if e else 0,
            "E2eStatusErrors": e.status_errors if e else 0,
        }

    def process(self, t: float, frame_id: int, data: bytes, is_extended: bool = False) -> AttitudeResult | None:
        """Take one frame received at host time t (s); returns a result on the trigger frame.

        A frame whose t is not finite or beyond +-MAX_ABS_TIMESTAMP_S is counted
        (BadTimestamps) and dropped before anything else looks at it.
        """
        got = self.assemble(t, frame_id, data, is_extended)
        return None if got is None else self.step(*got)

    def process_decoded(self, t: float, frame_id: int, values: Sequence[float], data: bytes = b""
                        ) -> AttitudeResult | None:
        """``process`` for a frame whose timestamp passed the check and that is decoded already (the batch replay)."""
        got = self.assemble_decoded(t, frame_id, values, data)
        return None if got is None else self.step(*got)

    def assemble(self, t: float, frame_id: int, data: bytes, is_extended: bool = False) -> tuple[Sample, bool] | None:
        """The frame entry: timestamp check, decode, E2E checks, assembly; (sample, input_lost) on the trigger.

        ``input_lost``: an IMU frame of this sample was dropped by the E2E checks (or its
        group disagrees): the sample must not be used (``step`` marks it InputRejected).
        """
        if not -MAX_ABS_TIMESTAMP_S <= t <= MAX_ABS_TIMESTAMP_S:  # also False for NaN
            self.stats.bad_timestamps += 1
            return None
        values = self.decoder.decode(frame_id, data, is_extended)
        if values is None:
            return None
        return self.assemble_decoded(t, frame_id, values, data)

    def assemble_decoded(self, t: float, frame_id: int, values: Sequence[float], data: bytes = b""
                         ) -> tuple[Sample, bool] | None:
        """``assemble`` after the timestamp check and the decoding: ``values`` as ``decoder.decode`` gives them
        (or bus/bulk_decoder.py, the same); ``data`` is needed only for the E2E checks (``self.e2e``)."""
        if t < self._last_t:
            if t < self._last_t - CLOCK_STEP_S:
                self.restart()  # the host clock was stepped back (NTP, RTC): old times mean nothing now
                self.stats.clock_steps += 1
            # a frame a little out of order passes; the wheels and the EKF ignore what is older
        else:
            self._last_t = t
        e2e = self.e2e
        if e2e is None:
            sample = self.assembler.add(t, frame_id, values)
            return None if sample is None else (sample, False)
        if e2e.check(frame_id, data):
            sample = self.assembler.add(t, frame_id, values)
        elif frame_id == self.assembler.trigger_id:
            sample = self.assembler.sample(t)  # its values are not used, but the step happens (rejected)
        else:
            return None  # dropped (counted) before it reaches the assembler
        if sample is None:
            return None
        return sample, not e2e.sample_ok()

    def estimator_inputs(
        self, sample: Sample
    ) -> tuple[float, tuple[float, float, float], tuple[float, float, float], float, float, float, bool] | None:
        """What the estimators get for one sample, or None when the IMU is stale (no step).

        Returns (t, gyro - standstill bias, accel, V, dV/dt as the wheels give them, the
        source wheel's crown/radius ratio, measure). The estimator scales V and dV/dt by
        1 - ratio * (1 - cos(its own roll)): the rolling radius shrinks with lean. The
        tuner (``motoekf tune``) records what the filters got through ``paper_ekf_inputs`` and
        ``bias_ekf_inputs``.
        """
        t, g, accel, speed, imu_stale, speed_stale, _ = sample
        if imu_stale:
            return None
        measure = not speed_stale
        b = self.gyro_bias.update(t, g, measure and speed.standstill)
        gyro = (g[0] - b[0], g[1] - b[1], g[2] - b[2])
        return t, gyro, accel, speed.speed_mps, speed.accel_mps2, self._crown_ratio.get(speed.source, 0.0), measure

    def step(self, sample: Sample, input_lost: bool = False) -> AttitudeResult:
        """Run the input checks and the estimators on one sample and build its status.

        ``input_lost``: an input frame of this sample was dropped (E2E): no estimator step,
        status ``InputRejected``. Both EKFs run on every sample (the paper's as the reference,
        beside the default); ``estimator.model`` chooses the one the outputs come from.
        """
        stats = self.stats
        stats.samples += 1
        t_sample, raw_gyro, _, speed, imu_stale, speed_stale, imu_updated = sample
        checks = 0
        ekf, bekf = self.ekf, self.bias_ekf
        status = (IMU_STALE if imu_stale else 0) | (SPEED_STALE if speed_stale else 0)
        was_stale = self._was_stale
        if imu_stale and not was_stale["imu"]:
            stats.stale_events += 1
        if speed_stale and not was_stale["speed"]:
            stats.stale_events += 1
        was_stale["imu"] = imu_stale
        was_stale["speed"] = speed_stale
        if speed.wheel_disagree:
            status |= WHEEL_DISAGREE
        if speed.standstill:
            status |= STANDSTILL
        baseline_roll = self.baseline.roll
        inputs = None if input_lost else self.estimator_inputs(sample)
        v = vdot = math.nan
        if input_lost:
            status |= INPUT_REJECTED
            checks |= CHECK_INPUT_LOST
        if inputs is not None:
            t, gyro, accel, v_wheel, vdot_wheel, ratio, measure = inputs
            integrity = self.integrity
            verdict = integrity.check_imu(t, raw_gyro, accel, v_wheel if measure else 0.0, imu_updated)
            if verdict == input_integrity.SKIP:
                checks |= CHECK_REPEATED  # no new IMU data: no step, the last estimate stands
            elif verdict != input_integrity.OK:
                status |= INPUT_REJECTED
                checks |= CHECK_FROZEN if verdict == input_integrity.FROZEN else CHECK_OUT_OF_RANGE
                stats.rejected_samples += 1
            else:
                if measure and not integrity.speed_ok(t, v_wheel):
                    measure = False  # this sample's speed is not believable: predict only
                    status |= SPEED_STALE
                    checks |= CHECK_SPEED_JUMP
                v, vdot = speed_at_lean(ekf.roll, ekf.pitch, gyro, v_wheel, vdot_wheel, ratio, self._lean_rate_term)
                if self.paper_ekf_inputs is not None:
                    self.paper_ekf_inputs(t, gyro, accel, v_wheel, vdot_wheel, ratio, measure)
                if ekf.step(t, gyro, accel, v, vdot, measure):
                    if measure:
                        baseline = self.baseline
                        kb = 1.0 - ratio * (1.0 - math.cos(baseline.roll))
                        baseline_roll = baseline.step(t, gyro[0], gyro[2], v_wheel * kb)
                else:
                    status |= INPUT_REJECTED
                    stats.rejected_samples += 1
                bias_checks, bv, bvdot = self._step_bias_ekf(sample, accel, v_wheel, vdot_wheel, ratio, measure)
                checks |= bias_checks
                if not self._paper:
                    v, vdot = bv, bvdot  # what the default filter was given
        elif speed.source != "none":
            v, vdot = speed.speed_mps, speed.accel_mps2
        if self._paper:
            out = ekf
            roll_std, pitch_std = ekf.roll_std, ekf.pitch_std
            start = ekf.start_time
            if start is None or t_sample - start < self._settle_s:
                status |= CONVERGING
        else:
            out = bekf
            roll_std, pitch_std = bekf.roll_std, bekf.pitch_std
            settle = self._settle_s if bekf.resets == 0 else self._resettle_s
            start = bekf.start_time
            if start is None or t_sample - start < settle:
                status |= CONVERGING
            elif self._settled_start != start:  # converged once the accelerometers stopped correcting it
                if self.corrections.quiet:
                    self._settled_start = start
                else:
                    status |= CONVERGING
            if self.monitor.degraded(t_sample) or self.corrections.degraded(t_sample):
                status |= DEGRADED
            if max(roll_std, pitch_std) > self._max_valid_std:
                status |= DEGRADED
        if not status & (IMU_STALE | SPEED_STALE | CONVERGING | INPUT_REJECTED | DEGRADED):
            status |= VALID
        return AttitudeResult(
            t_sample, out.roll, out.pitch, roll_std, pitch_std,
            v, vdot, baseline_roll, status, out.nis, out.innovation,
            ekf.roll, ekf.pitch, bekf.bias, checks,
        )

    def _step_bias_ekf(self, sample: Sample, accel: tuple[float, float, float], v_wheel: float,
                       vdot_wheel: float, ratio: float, measure: bool) -> tuple[int, float, float]:
        """The default filter's step with the raw gyro, its standstill anchor and the monitor.

        Returns (CHECK_* bits, the V and dV/dt it was given).
        """
        bekf, gb = self.bias_ekf, self.gyro_bias
        anchor = None
        if gb.updates > self._anchored and not sample.speed.standstill:
            anchor = gb.bias
            bekf.anchor_bias(anchor)  # a standstill just ended with a bias estimate: anchor the bias states
            self._anchored = gb.updates
        x, raw = bekf.s, sample.gyro
        v, vdot = speed_at_lean(x[0], x[1], (raw[0] - x[2], raw[1] - x[3], raw[2] - x[4]),
                                v_wheel, vdot_wheel, ratio, self._lean_rate_term)
        vdot_var = accel_long_variance(vdot, vdot_wheel)
        if not bekf.step(sample.t, raw, accel, v, vdot, measure, vdot_var):
            if self.bias_ekf_inputs is not None:
                self.bias_ekf_inputs(sample.t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor)
            return 0, v, vdot
        checks = 0
        t = sample.t
        if measure and bekf.start_time != t:
            gated = bekf.gated_now
            checks = (CHECK_GATED_X if gated[0] else 0) | (CHECK_GATED_Y if gated[1] else 0) | (
                CHECK_GATED_Z if gated[2] else 0)
            mon = self.monitor
            mon.update(t, bekf.innovation, gated, v, bekf.euler_rates(raw)[0], self._gravity, math.sqrt(vdot_var))
            bekf.open_bias(mon.open_roll, mon.open_pitch, t + mon.params.hold_s)
            aux, start = bekf.aux, bekf.start_time
            if start != self._corrected_start:  # a new start: the old filter's corrections are not this one's
                self.corrections.restart()
                self._corrected_start = start
            self.corrections.update(t, aux[A_CORR_ROLL], aux[A_CORR_PITCH], t - start)
        if self.bias_ekf_inputs is not None:
            self.bias_ekf_inputs(t, raw, accel, v_wheel, vdot_wheel, ratio, measure, anchor)
        return checks, v, vdot
