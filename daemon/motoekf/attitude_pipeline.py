"""The one pipeline: CAN frame -> decoded inputs -> sample -> EKF + baseline -> result.

Plain objects, no I/O. ``motoekf run`` feeds it from a python-can bus, ``motoekf
replay`` from a log file; the same frames give the same results.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from operator import attrgetter

from .attitude_pipeline_step import (
    C_CROWN_FRONT,
    C_CROWN_REAR,
    C_GRAVITY,
    C_LEAN_RATE_TERM,
    C_MAX_VALID_STD,
    C_PAPER,
    C_PITCH_RATE_ASSUMED,
    C_RESETTLE,
    C_SETTLE,
    CLOCK_OUTLIER,
    CLOCK_STEP,
    CLOCK_STEP_S,  # noqa: F401  (re-exported)
    P_ANCHORED,
    P_BAD_TIMESTAMPS,
    P_CORRECTED_START,
    P_LAST_T,
    P_SETTLED_START,
    P_STEP_FRAMES,
    P_STEP_T,
    P_WAS_STALE_IMU,
    P_WAS_STALE_SPEED,
    PIPE_PRM_SIZE,
    PIPE_STATE,
    PIPELINE_OBJECTS,
    R_ACCEL,
    R_BASELINE,
    R_BIAS_X,
    R_BIAS_Y,
    R_BIAS_Z,
    R_CHECKS,
    R_E0,
    R_E1,
    R_E2,
    R_NIS,
    R_PAPER_PITCH,
    R_PAPER_ROLL,
    R_PITCH,
    R_PITCH_STD,
    R_ROLL,
    R_ROLL_STD,
    R_SPEED,
    R_STATUS,
    R_T,
    REC_ANCHOR_X,
    REC_ANCHOR_Y,
    REC_ANCHOR_Z,
    REC_ANCHORED,
    REC_AX,
    REC_AY,
    REC_AZ,
    REC_FED,
    REC_GX,
    REC_GY,
    REC_GZ,
    REC_MEASURE,
    REC_RATIO,
    REC_T,
    REC_V_WHEEL,
    REC_VDOT_WHEEL,
    RECORD_SIZE,
    RESULT_SIZE,
    assemble_checked,
    frame_clock,
    frame_step,
    initial_pipe_state,
    pipeline_restart,
    sample_step,
)
from .bus.e2e import E2eGuard
from .bus.frame_decoder import FrameDecoder
from .bus.frame_keys import EXTENDED_FLAG
from .bus.sample_assembler import (
    Q_GX,
    Q_GY,
    Q_GZ,
    SAMPLE_SIZE,
    Sample,
    SampleAssembler,
    sample_of,
    sample_vector,
)
from .config import Config
from .estimation import input_integrity
from .estimation.attitude_bias_ekf import AttitudeBiasEKF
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

# a receive time beyond this (s, either sign; 1e10 s is the year 2286 as a Unix time) is no time at all
MAX_ABS_TIMESTAMP_S = 1e10


class PipelineStats:
    """The pipeline's counters: a view of its state vector (attitude_pipeline_step's PIPE_STATE)."""

    __slots__ = ("_ps",)

    def __init__(self, ps: list[float]) -> None:
        self._ps = ps

    samples = PIPE_STATE.slot("samples")  # samples stepped
    rejected_samples = PIPE_STATE.slot("rejected_samples")  # samples the input checks or a filter refused
    stale_events = PIPE_STATE.slot("stale_events")  # IMU or speed turned stale
    clock_steps = PIPE_STATE.slot("clock_steps")  # host clock stepped backwards: estimator state restarted
    bad_timestamps = PIPE_STATE.slot("bad_timestamps")  # frames dropped for a non-finite or absurd time
    outlier_times = PIPE_STATE.slot("outlier_times")  # frames dropped for a time far from the others'

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return {name: getattr(self, name) for name in ("samples", "rejected_samples", "stale_events", "clock_steps",
                                                        "bad_timestamps", "outlier_times")}


# The pipeline's objects with state over time, by attribute, each with the Config fields it is
# built from: on a reload, ``adopt_state`` takes the old pipeline's object over, whole, when those
# fields are equal (so the filter keeps its estimate and its learned bias). A new such object: one
# line here. Names starting with "_" are the pipeline's own time state that belongs with the group
# (fields of its state vector, PIPE_FIELDS).
STATE_OBJECTS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (("ekf",), ("ekf", "gravity")),
    (("bias_ekf", "monitor", "corrections", "integrity", "_settled_start", "_corrected_start"),
     ("bias_ekf", "monitor", "corrections", "gravity")),
    (("baseline",), ("baseline_crossover_hz", "gravity", "ekf")),
    # _anchored counts gyro_bias.updates: it goes where gyro_bias goes
    (("gyro_bias", "_anchored"),
     ("initial_gyro_bias", "gyro_bias_min_s", "gyro_bias_at_standstill", "gyro_bias_motion_s")),
    (("assembler", "_last_t", "_was_stale"),
     ("imu", "imu_matrix", "wheels", "trigger_id", "stale_imu_s", "stale_wheel_s", "speed_source", "standstill_s",
      "disagree_rel", "disagree_abs_mps")),
)
PIPE_FIELDS = {"_settled_start": (P_SETTLED_START,), "_corrected_start": (P_CORRECTED_START,),
               "_anchored": (P_ANCHORED,), "_last_t": (P_LAST_T, P_STEP_T, P_STEP_FRAMES),
               "_was_stale": (P_WAS_STALE_IMU, P_WAS_STALE_SPEED)}


# where each object of the step's tuples (attitude_pipeline_step.PIPELINE_OBJECTS, by name) keeps its vectors: the
# pipeline's attributes holding its state and its constants ("": it has none)
PIPELINE_BINDINGS = {
    "pipe": ("_ps", "_pp"), "ekf": ("ekf.s", "ekf.prm"), "bekf": ("bias_ekf.s", "bias_ekf.prm"),
    "bekf_aux": ("bias_ekf.aux", ""), "monitor": ("monitor.s", "monitor.prm"),
    "corrections": ("corrections.s", "corrections.prm"), "integrity": ("integrity.s", "integrity.prm"),
    "gyro_bias": ("gyro_bias.s", "gyro_bias.prm"), "baseline": ("baseline.s", "baseline.prm"),
    "assembler": ("assembler.a", "assembler.ap"),
    "front": ("assembler.vehicle_speed.fw", "assembler.vehicle_speed.fp"),
    "rear": ("assembler.vehicle_speed.rw", "assembler.vehicle_speed.rp"),
    "vehicle": ("assembler.vehicle_speed.vs", "assembler.vehicle_speed.vp"),
}


def result_of(r: Sequence[float]) -> AttitudeResult:
    """The AttitudeResult of a flat result (attitude_pipeline_step's R_* layout)."""
    return AttitudeResult(
        r[R_T], r[R_ROLL], r[R_PITCH], r[R_ROLL_STD], r[R_PITCH_STD], r[R_SPEED], r[R_ACCEL], r[R_BASELINE],
        int(r[R_STATUS]), r[R_NIS], (r[R_E0], r[R_E1], r[R_E2]), r[R_PAPER_ROLL], r[R_PAPER_PITCH],
        (r[R_BIAS_X], r[R_BIAS_Y], r[R_BIAS_Z]), int(r[R_CHECKS]),
    )


def pipe_parameters(config: Config) -> list[float]:
    """prm[X_PIPE] from the config: the settings read on every sample."""
    pp = [0.0] * PIPE_PRM_SIZE
    pp[C_PAPER] = 1.0 if config.model == "paper" else 0.0
    pp[C_LEAN_RATE_TERM] = 1.0 if config.lean_rate_term else 0.0
    pp[C_MAX_VALID_STD] = config.max_valid_std
    pp[C_SETTLE] = config.settle_s
    pp[C_RESETTLE] = min(config.settle_s, config.resettle_s)
    pp[C_GRAVITY] = config.gravity
    pp[C_PITCH_RATE_ASSUMED] = 1.0 if config.missing_gyro else 0.0
    # rolling radius shrinks with lean: V_true = V_wheel * (1 - crown/radius * (1 - cos(roll))); a ground
    # speed (speed_kind: ground) is taken as it is
    for index, name in ((C_CROWN_FRONT, "front"), (C_CROWN_REAR, "rear")):
        w = config.wheels.get(name)
        pp[index] = w.crown_radius_m / w.radius_m if w and w.lean_corrected else 0.0
    return pp


class AttitudePipeline:
    """Frames in, one ``AttitudeResult`` per trigger frame out.

    A holder of the pipeline's objects; every step runs the plain functions of
    attitude_pipeline_step.py on their state vectors (the same source replay's kernel compiles).
    """

    def __init__(self, config: Config) -> None:
        self.config = config
        self.decoder = FrameDecoder(config)
        self.assembler = SampleAssembler(config, {i: self.decoder.keys(i) for i in self.decoder.frame_ids})
        self.ekf = AttitudeEKF(config.ekf, gravity=config.gravity)  # the paper's, as published
        self.bias_ekf = AttitudeBiasEKF(config.bias_ekf, gravity=config.gravity)  # the default
        # offline: called after each of the default filter's steps with its inputs (t, raw gyro, accel, wheel
        # V and dV/dt, crown ratio, measure, the standstill bias anchored before it or None), for the bank
        self.bias_ekf_inputs: Callable[..., None] | None = None
        # offline: called with each step's inputs of the paper's filter (t, gyro less the standstill bias,
        # accel, wheel V and dV/dt, crown ratio, measure), for the bank of ``motoekf tune``
        self.paper_ekf_inputs: Callable[..., None] | None = None
        self.monitor = InnovationMonitor(config.monitor)
        self.corrections = CorrectionMonitor(config.corrections)
        self.integrity = input_integrity.InputIntegrity()
        self.baseline = FrequencySeparationRoll(
            config.baseline_crossover_hz, gravity=config.gravity, max_gap_s=config.ekf.max_gap_s
        )
        self.e2e = E2eGuard(config) if config.e2e else None  # inputs.e2e: CRC, alive counter, status
        self.gyro_bias = StandstillGyroBias(config.initial_gyro_bias, config.gyro_bias_min_s,
                                            enabled=config.gyro_bias_at_standstill,
                                            motion_tau_s=config.gyro_bias_motion_s)
        self._ps = initial_pipe_state()
        self.stats = PipelineStats(self._ps)
        self._pp = pipe_parameters(config)
        self._paper = config.model == "paper"
        self._q = [0.0] * SAMPLE_SIZE  # the sample being stepped
        self._res = [0.0] * RESULT_SIZE  # its result
        self._rec = [0.0] * RECORD_SIZE  # what the filters were given
        self._bind()

    # the objects whose vectors the step functions run on: assigning one (adopt_state, a test) rebinds them
    _BOUND = frozenset(path.split(".")[0] for paths in PIPELINE_BINDINGS.values() for path in paths
                       if path and not path.startswith("_"))

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        if name in self._BOUND and "state_vectors" in self.__dict__:
            self._bind()

    def _bind(self) -> None:
        """The state and constant vectors of the objects, as attitude_pipeline_step's functions take them: in
        PIPELINE_OBJECTS' order, from PIPELINE_BINDINGS."""
        bound = [PIPELINE_BINDINGS[f.name] for f in PIPELINE_OBJECTS.fields]
        self.state_vectors = tuple(attrgetter(state)(self) for state, _ in bound)
        self.constant_vectors = tuple(attrgetter(constants)(self) if constants else [] for _, constants in bound)
        self._rows = self.assembler.rows

    @property
    def _anchored(self) -> int:
        """Standstill bias estimates given to the default filter so far."""
        return int(self._ps[P_ANCHORED])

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
        same_frames = self.assembler.rows.keys() == old.assembler.rows.keys()  # a message turned extended: new
        for attributes, fields in STATE_OBJECTS:
            if all(getattr(self.config, f) == getattr(old.config, f) for f in fields) and (
                    same_frames or "assembler" not in attributes):
                for a in attributes:
                    if a in PIPE_FIELDS:
                        for i in PIPE_FIELDS[a]:
                            self._ps[i] = old._ps[i]
                    else:
                        setattr(self, a, getattr(old, a))  # rebinds the state vectors
                taken.extend(attributes)
        return taken

    def restart(self) -> None:
        """Forget every time-dependent state (inputs, wheels, filters); keep counters and the gyro bias."""
        pipeline_restart(self.state_vectors, self.constant_vectors)
        if self.e2e is not None:
            self.e2e.reset()

    def counters(self) -> dict[str, int]:
        """Every pipeline-level counter since this pipeline was built, keyed by DBC signal name.

        Each frame given to ``process`` lands in exactly one of Ignored, BadTimestamps,
        DecodeErrors or decoded (FramesReceived counts them all); OutlierTimestamps counts the decoded
        ones dropped for a time far from the others'. Keys that are not DBC signals (Ignored,
        RejectedSamples, OutlierTimestamps) are for the service's status line.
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
            "OutlierTimestamps": s.outlier_times,  # decoded, then dropped: a time far from the others' (not a step)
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

        ``frame_id`` with ``is_extended``, or a frame key (bus/frame_keys.py: the ID, | EXTENDED_FLAG
        when extended) with ``is_extended`` False. A frame whose t is not finite or beyond
        +-MAX_ABS_TIMESTAMP_S is counted (BadTimestamps) and dropped before anything else looks at it.
        """
        key = frame_id | EXTENDED_FLAG if is_extended else frame_id
        values = self._decode(t, key, data)
        return None if values is None else self.process_decoded(t, key, values, data)

    def _decode(self, t: float, key: int, data: bytes) -> Sequence[float] | None:
        """The frame's decoded values, or None: not an input frame, not decodable (counted by the decoder), or
        a receive time that is no time (counted in BadTimestamps)."""
        if not -MAX_ABS_TIMESTAMP_S <= t <= MAX_ABS_TIMESTAMP_S:  # also False for NaN
            self._ps[P_BAD_TIMESTAMPS] += 1.0
            return None
        return self.decoder.decode(key, data)

    def process_decoded(self, t: float, frame_id: int, values: Sequence[float], data: bytes = b""
                        ) -> AttitudeResult | None:
        """``process`` for a frame whose timestamp passed the check and that is decoded already (the batch replay);
        ``frame_id``: its frame key (bus/frame_keys.py); ``data`` is needed only for the E2E checks (``self.e2e``)."""
        if self.e2e is None:
            if not frame_step(self.state_vectors, self.constant_vectors, self._rows[frame_id], t, values, self._q,
                              self._res, self._rec, 0):
                return None
            return self._result()
        lost = self._assemble_checked(t, frame_id, values, data)
        if lost is None:
            return None
        sample_step(self.state_vectors, self.constant_vectors, self._q, lost, self._res, self._rec)
        return self._result()

    def _assemble_checked(self, t: float, frame_id: int, values: Sequence[float], data: bytes) -> bool | None:
        """The clock check, the E2E checks and the assembly of one frame into ``self._q``: None without a sample,
        else whether an input frame of the sample was lost (dropped by the E2E checks or its group disagrees)."""
        clock = frame_clock(self.state_vectors, self.constant_vectors, t)
        if clock == CLOCK_OUTLIER:
            return None  # a time far from the others' (counted): dropped before the E2E checks see it
        e2e = self.e2e
        if clock == CLOCK_STEP and e2e is not None:
            e2e.reset()  # the pipeline restarted (frame_clock): the E2E checks' history goes too
        dropped = e2e is not None and not e2e.check(frame_id, data)
        if not assemble_checked(self.state_vectors, self.constant_vectors, self._rows[frame_id], t, values, self._q,
                                dropped):
            return None
        return e2e is not None and not e2e.sample_ok()

    def assemble(self, t: float, frame_id: int, data: bytes, is_extended: bool = False) -> tuple[Sample, bool] | None:
        """The frame entry without the estimators: timestamp check, decode, E2E checks, assembly;
        (sample, input_lost) on the trigger frame (``motoekf calibrate`` reads its samples so).

        ``input_lost``: an IMU frame of this sample was dropped by the E2E checks (or its
        group disagrees): the sample must not be used (``step`` marks it InputRejected).
        """
        key = frame_id | EXTENDED_FLAG if is_extended else frame_id
        values = self._decode(t, key, data)
        if values is None:
            return None
        lost = self._assemble_checked(t, key, values, data)
        return None if lost is None else (sample_of(self._q), lost)

    def step(self, sample: Sample, input_lost: bool = False) -> AttitudeResult:
        """Run the input checks and the estimators on one sample and build its status (``sample_step``).

        ``input_lost``: an input frame of this sample was dropped (E2E): no estimator step,
        status ``InputRejected``. Both EKFs run on every sample (the paper's as the reference,
        beside the default); ``estimator.model`` chooses the one the outputs come from.
        """
        sample_vector(sample, self._q)
        sample_step(self.state_vectors, self.constant_vectors, self._q, input_lost, self._res, self._rec)
        return self._result()

    def _result(self) -> AttitudeResult:
        """The result of the sample just stepped; the tuner's hooks get what the filters were given."""
        if self._rec[REC_FED] and (self.paper_ekf_inputs is not None or self.bias_ekf_inputs is not None):
            self._call_hooks()
        return result_of(self._res)

    def _call_hooks(self) -> None:
        rec, q = self._rec, self._q
        accel = (rec[REC_AX], rec[REC_AY], rec[REC_AZ])
        measure = rec[REC_MEASURE] != 0.0
        if self.paper_ekf_inputs is not None:
            self.paper_ekf_inputs(rec[REC_T], (rec[REC_GX], rec[REC_GY], rec[REC_GZ]), accel, rec[REC_V_WHEEL],
                                  rec[REC_VDOT_WHEEL], rec[REC_RATIO], measure)
        if self.bias_ekf_inputs is not None:
            anchor = (rec[REC_ANCHOR_X], rec[REC_ANCHOR_Y], rec[REC_ANCHOR_Z]) if rec[REC_ANCHORED] else None
            self.bias_ekf_inputs(rec[REC_T], (q[Q_GX], q[Q_GY], q[Q_GZ]), accel, rec[REC_V_WHEEL], rec[REC_VDOT_WHEEL],
                                 rec[REC_RATIO], measure, anchor)
