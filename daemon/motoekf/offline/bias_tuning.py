"""``motoekf tune --model extended``: the noise levels of motoekf's default filter, chosen for what a user reads.

A user reads three things from the filter: the roll (and pitch), its standard deviation RollStd and the
Valid bit. The tuner scores each candidate parameter set on all three, through the whole pipeline:

- accuracy: the roll RMSE against the run's reference (``--pitch``: the roll MSE plus the pitch MSE is the
  objective), over every sample with a reference ``--skip`` s after each run's first result;
- an honest sigma: the share of the valid samples whose |roll error| <= 3 RollStd (99.7 % for a
  consistent Gaussian filter), and the mean NIS of the valid samples against its expectation, the number
  of accelerometer axes the update used (3 unless an axis was gated);
- availability: the share of the samples flagged Valid;
- and, shown with them, the seconds flagged valid while the roll is more than 5 deg off the reference.

These are the numbers ``motoekf replay --truth T --skip S`` prints for the same log and config
(offline/replay.py's TruthComparison), pooled over the runs.

**The rule.** Among the candidates that are honest (at least ``--min-within-3sigma`` % of the valid
samples within 3 sigma, default 99) and available (a valid share at least that of the configured values
on the same runs less ``--valid-margin`` percentage points, default 2), the one with the lowest objective.
If no candidate meets both, the one that misses them by the fewest percentage points in all, and the
output says so. Objectives within TIE_TOLERANCE (0.5 %) of the best count as equal: among those, the
candidate nearest the configured values (a parameter the runs cannot tell apart is left where it was).
``--nis-band F`` adds a third target, a mean NIS within [1/F, F] times its expectation; it is off by
default because R is the model error of eq. (6), not white noise: the configured filter's mean NIS is
about a third of its expectation on our own circuit (1.0 of 3) while every error is within 3 sigma.
Tuning on RMSE alone, as the paper does, picked every parameter at a grid edge on an independent
circuit ride: RMSE 1.21 -> 0.92 deg, but valid 18.6 % of the time, because the larger sigma failed the
std gate (issue 19); the output prints that candidate ("lowest RMSE alone") beside the pick.

**The search.** Stage 1: a log grid over the roll/pitch random walk ``gyro_noise`` (deg/sqrt(s)) and a
scale k of the accelerometer model error (R = k^2 diag(model_error^2)), the configured bias walks.
Stage 2: at the stage-1 pick, a log grid over the roll-rate and the pitch-rate bias walks
(deg/s/sqrt(s)); the yaw-rate one stays configured (it is unobservable on straights). Every candidate
runs with the IMU delay ``tune`` fits (``estimator.extended.imu_delay_s``), so that the pick's line is
what a replay with the printed snippet gives. **Edges:** when a pick lies on the first or last point
of its grid, that grid is extended beyond it by a third of its points (at least 2) at its own
geometric step, and both stages run again (candidates already scored are not run twice); at most
``--max-widen`` times (default 3); the output says which parameter was on which edge and what was done.

Each candidate is a member of a ``PipelineBank`` (offline/pipeline_bank.py): the pipeline's whole step
(``attitude_pipeline_step.frame_step``, monitors and status bits included) with the candidate's
constants, compiled with numba where installed. Units: deg, deg/sqrt(s), deg/s/sqrt(s), s, %.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..attitude_pipeline_step import R_CHECKS, R_NIS, R_PITCH, R_ROLL, R_ROLL_STD, R_STATUS, R_T
from ..estimation.attitude_bias_ekf import BiasEkfParams
from ..estimation.attitude_result import CHECK_GATED_X, CHECK_GATED_Y, CHECK_GATED_Z, CHECK_REPEATED, VALID
from .accuracy import match_times
from .jit_compiler import set_kernel_threads
from .pipeline_bank import DecodedLog, PipelineBank, compile_pays, decode_log
from .progress_bar import ProgressBar
from .replay import TruthComparison
from .tuning import INPUT_KEYS, RunData, StageResult, _yaml_float

_DEG = 180.0 / math.pi
PARAMETERS = ("gyro_noise", "accel_scale", "roll_bias_walk", "bias_walk")
UNITS = {"gyro_noise": "deg/sqrt(s)", "accel_scale": "x model_error", "roll_bias_walk": "deg/s/sqrt(s)",
         "bias_walk": "deg/s/sqrt(s)"}
MAX_WIDEN = 3  # default: widenings of the grids whose pick lies on an edge


# --- the default filter's own inputs (for its bank, offline/attitude_bias_ekf_bank.py) ---------------------


@dataclass
class BiasRunData:
    """The default filter's inputs over one run (its steps only) and the run's reference at those steps."""

    name: str
    inputs: dict[str, np.ndarray]  # AttitudeBiasEKFBank.run's arguments, by name (INPUT_KEYS)
    roll: np.ndarray  # (N,) rad, the pipeline's own output at each step (configured parameters)
    ref_roll: np.ndarray  # (N,) rad, NaN where no reference
    ref_pitch: np.ndarray | None

    @property
    def t(self) -> np.ndarray:
        return self.inputs["t"]

    @property
    def n(self) -> int:
        return len(self.inputs["t"])


def extract_bias_run(run: RunData) -> BiasRunData:
    """The default filter's inputs over a run (``tuning.extract_run(..., record_bias=True)`` recorded them in the
    same pipeline pass), with the run's reference at its steps."""
    rows = run.bias_rows
    if rows is None:
        raise ValueError(f"{run.name}: the run was read without the default filter's inputs (record_bias)")
    if not rows["t"]:
        raise ValueError(f"{run.name}: the default filter took no sample")
    inputs = {k: np.array(rows[k], dtype=bool if k in ("measure", "restart") else float) for k in INPUT_KEYS}
    t = inputs["t"]
    i, j = match_times(t, run.t)
    ref_roll = np.full(t.size, math.nan)
    ref_roll[i] = run.ref_roll[j]
    ref_pitch = None
    if run.ref_pitch is not None:
        ref_pitch = np.full(t.size, math.nan)
        ref_pitch[i] = run.ref_pitch[j]
    return BiasRunData(run.name, inputs, np.array(rows["roll"]), ref_roll, ref_pitch)


# --- what a candidate gives: its score ------------------------------------------------------------------------


@dataclass(frozen=True)
class TuneRun:
    """One run as the tuner scores it: its decoded frames and the reference at each of the pipeline's results."""

    name: str
    log: DecodedLog
    t: np.ndarray  # (N,) s, the pipeline's result times (tuning.extract_run's samples)
    ref_roll: np.ndarray  # (N,) rad, NaN where no reference
    ref_pitch: np.ndarray | None  # (N,) rad, or None (telemeter reference)
    reference: str  # "truth" or "telemeter"

    @property
    def n(self) -> int:
        return len(self.t)


def tune_run(run: RunData, log: str | Path, config: Any) -> TuneRun:
    """A run read by ``tuning.extract_run`` (its reference at each result) with its log decoded for the bank."""
    return TuneRun(run.name, decode_log(config, log), run.t, run.ref_roll, run.ref_pitch, run.reference)


SCORE_FIELDS = ("n", "sse_roll", "n_pitch", "sse_pitch", "valid", "within", "nis", "nis_dof", "nis_n", "wrong_s")
_GATED_BITS = (CHECK_GATED_X, CHECK_GATED_Y, CHECK_GATED_Z)


@dataclass(frozen=True)
class Score:
    """What one parameter set gives through the whole pipeline: sums over the samples with a reference,
    ``skip_s`` after each run's first result (those ``motoekf replay --truth --skip`` counts)."""

    n: int = 0  # samples
    sse_roll: float = 0.0  # deg^2, sum of squared roll errors
    n_pitch: int = 0  # samples with a pitch reference
    sse_pitch: float = 0.0  # deg^2
    valid: int = 0  # samples flagged Valid
    within: int = 0  # valid samples with |roll error| <= 3 RollStd
    nis: float = 0.0  # sum of the NIS of the valid samples with a measurement update of their own
    nis_dof: float = 0.0  # sum of their measurement dimensions (the axes not gated): the NIS' expectation
    nis_n: int = 0  # those samples
    wrong_s: float = 0.0  # s flagged valid while |roll error| > 5 deg (TruthComparison.WRONG_DEG)

    @classmethod
    def of(cls, row: Sequence[float]) -> Score:
        """From one row of sums in SCORE_FIELDS order."""
        return cls(*(int(v) if f in ("n", "n_pitch", "valid", "within", "nis_n") else float(v)
                     for f, v in zip(SCORE_FIELDS, row, strict=True)))

    def __add__(self, other: Score) -> Score:
        return Score(*(getattr(self, f) + getattr(other, f) for f in SCORE_FIELDS))

    @property
    def roll_rmse_deg(self) -> float:
        return math.sqrt(self.sse_roll / self.n) if self.n else math.nan

    @property
    def pitch_rmse_deg(self) -> float:
        return math.sqrt(self.sse_pitch / self.n_pitch) if self.n_pitch else math.nan

    @property
    def valid_pct(self) -> float:
        """% of the samples flagged Valid."""
        return 100.0 * self.valid / self.n if self.n else 0.0

    @property
    def within_3sigma_pct(self) -> float:
        """% of the valid samples within 3 RollStd of the reference (0 with no valid sample)."""
        return 100.0 * self.within / self.valid if self.valid else 0.0

    @property
    def mean_nis(self) -> float:
        return self.nis / self.nis_n if self.nis_n else math.nan

    @property
    def nis_expected(self) -> float:
        """The mean NIS of a consistent filter: the mean number of axes in those updates."""
        return self.nis_dof / self.nis_n if self.nis_n else math.nan

    def objective(self, use_pitch: bool = False) -> float:
        """deg^2: the roll MSE, plus the pitch MSE with ``use_pitch`` (where a pitch reference exists)."""
        mse = self.sse_roll / self.n if self.n else math.inf
        return mse + (self.sse_pitch / self.n_pitch if use_pitch and self.n_pitch else 0.0)


class RunSums:
    """The Score sums of a bank's M members over one run, chunk by chunk (``PipelineBank.run``'s callback)."""

    def __init__(self, run: TuneRun, m: int, skip_s: float, progress: Callable[[int], None] | None = None) -> None:
        self.run, self.t_from, self.progress = run, run.t[0] + skip_s, progress
        self.sums = np.zeros((m, len(SCORE_FIELDS)))
        self.prev_t = math.nan

    def _intervals(self, t: np.ndarray) -> np.ndarray:
        """The time each sample stands for (s), as TruthComparison counts it: since the one before, within
        [0, MAX_INTERVAL_S]; the run's first the nominal 0.01 s."""
        prev = np.concatenate(([self.prev_t], t[:-1]))
        dt = np.clip(t - prev, 0.0, TruthComparison.MAX_INTERVAL_S)
        self.prev_t = float(t[-1])
        return np.where(np.isnan(prev), 0.01, dt)

    def __call__(self, first: int, res: np.ndarray) -> None:
        n = res.shape[1]
        if n == 0:
            return
        run = self.run
        t = res[0, :, R_T]
        if first + n > run.n or not np.array_equal(t, run.t[first:first + n]):
            raise ValueError(f"{run.name}: the bank's samples do not line up with the run's (t {t[0]:.6f} s)")
        dt = self._intervals(t)
        ref = run.ref_roll[first:first + n]
        use = (t >= self.t_from) & np.isfinite(ref)
        self._add_roll(res[:, use], ref[use] * _DEG, dt[use])
        if run.ref_pitch is not None:
            ref_p = run.ref_pitch[first:first + n]
            use_p = use & np.isfinite(ref_p)
            err = res[:, use_p, R_PITCH] * _DEG - ref_p[use_p] * _DEG
            self.sums[:, 2] += np.count_nonzero(use_p)
            self.sums[:, 3] += (err * err).sum(axis=1)
        if self.progress is not None:
            self.progress(n * res.shape[0])

    def _add_roll(self, res: np.ndarray, ref_deg: np.ndarray, dt: np.ndarray) -> None:
        """Roll error, Valid, 3 sigma, NIS and wrong-while-valid sums of the counted samples res (M, n, R)."""
        err = np.abs(res[:, :, R_ROLL] * _DEG - ref_deg)
        status = res[:, :, R_STATUS].astype(np.int64)
        checks = res[:, :, R_CHECKS].astype(np.int64)
        valid = (status & VALID) != 0
        fresh = valid & ((checks & CHECK_REPEATED) == 0)  # a step of its own: its NIS is this sample's
        dof = 3 - sum(((checks & bit) != 0).astype(int) for bit in _GATED_BITS)
        s = self.sums
        s[:, 0] += ref_deg.size
        s[:, 1] += (err * err).sum(axis=1)
        s[:, 4] += valid.sum(axis=1)
        s[:, 5] += (valid & (err <= 3.0 * res[:, :, R_ROLL_STD] * _DEG)).sum(axis=1)
        s[:, 6] += np.where(fresh, res[:, :, R_NIS], 0.0).sum(axis=1)
        s[:, 7] += np.where(fresh, dof, 0).sum(axis=1)
        s[:, 8] += fresh.sum(axis=1)
        s[:, 9] += np.where(valid & (err > TruthComparison.WRONG_DEG), dt, 0.0).sum(axis=1)


def score_members(run: TuneRun, config: Any, params: Sequence[BiasEkfParams], skip_s: float,
                  compiled: bool | None = None, progress: Callable[[int], None] | None = None) -> list[Score]:
    """The Score of each parameter set on one run: one PipelineBank member each."""
    bank = PipelineBank(config, params, compiled)
    sums = RunSums(run, len(params), skip_s, progress)
    n = bank.run(run.log, sums)
    if n != run.n:
        raise ValueError(f"{run.name}: the bank gave {n} samples, the pipeline {run.n}")
    if not sums.sums[0, 0]:
        raise ValueError(f"{run.name}: no sample with a reference after the first {skip_s:g} s")
    return [Score.of(row) for row in sums.sums]


# --- the rule ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Targets:
    """The rule's constraints: at least ``min_within_3sigma_pct`` % of the valid samples within 3 sigma, a
    valid share of at least ``valid_floor_pct`` % (the configured values' share less the margin) and, with
    ``nis_band`` F > 1, a mean NIS within [1/F, F] times its expectation (0: not constrained)."""

    min_within_3sigma_pct: float = 99.0
    valid_floor_pct: float = 0.0
    nis_band: float = 0.0
    use_pitch: bool = False

    def nis_miss(self, s: Score) -> float:
        """% by which mean NIS / its expectation lies outside [1/F, F] (0 inside, or not constrained)."""
        if not self.nis_band > 1.0:
            return 0.0
        ratio = s.mean_nis / s.nis_expected if s.nis_n else 0.0
        low, high = 1.0 / self.nis_band, self.nis_band
        return 100.0 * max(0.0, (low - ratio) / low, (ratio - high) / high)

    def shortfall(self, s: Score) -> float:
        """Percentage points by which a score misses the targets in all (0: it meets them)."""
        return (max(0.0, self.min_within_3sigma_pct - s.within_3sigma_pct)
                + max(0.0, self.valid_floor_pct - s.valid_pct) + self.nis_miss(s))

    def key(self, s: Score) -> tuple[float, float]:
        """The rule as a sort key: shortfall first (0 for all that meet the targets), then the objective."""
        return self.shortfall(s), s.objective(self.use_pitch)


# objectives this close (relative) count as equal: among equals the rule takes the candidate nearest the
# configured values (a parameter is not moved unless that helps; the roll-rate bias walk below 1e-4
# deg/s/sqrt(s) changed a 0.46 deg RMSE by 1e-8 relative, and its grid was widened down to the filter's limit)
TIE_TOLERANCE = 0.005


def pick(scores: Sequence[Score], targets: Targets, distances: Sequence[float] | None = None) -> int:
    """Index of the rule's choice among the scores: the lowest (shortfall, objective); among those within
    TIE_TOLERANCE of its objective (and no larger shortfall), the smallest ``distances`` (to the configured
    values)."""
    keys = [targets.key(s) for s in scores]
    best = min(range(len(scores)), key=keys.__getitem__)
    if distances is None:
        return best
    short, objective = keys[best]
    equal = [i for i, (sh, ob) in enumerate(keys) if sh <= short and ob <= objective * (1.0 + TIE_TOLERANCE)]
    return min(equal, key=lambda i: (distances[i], keys[i]))


# --- the search ----------------------------------------------------------------------------------------------

Point = tuple[float, float, float, float]  # gyro_noise deg/sqrt(s), accel scale, roll/pitch-rate bias walks


def round6(values: Sequence[float] | np.ndarray) -> np.ndarray:
    """Values as the snippet writes them (6 significant digits): the candidates are exactly what it pastes."""
    return np.array([float(f"{v:.6g}") for v in values])


def candidate(base: BiasEkfParams, point: Point) -> BiasEkfParams:
    """The base parameters with a point's four values."""
    g, k, rb, b = point
    rad = math.radians
    return dataclasses.replace(base, gyro_noise=rad(g), accel_noise=tuple(k * a for a in base.accel_noise),
                               roll_bias_walk=rad(rb), bias_walk=rad(b))


class Scorer:
    """Scores of candidate points over the runs (each point run once, then remembered)."""

    def __init__(self, runs: Sequence[TuneRun], config: Any, base: BiasEkfParams, skip_s: float,
                 compiled: bool | None = None, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.runs, self.config, self.base, self.skip_s = list(runs), config, base, skip_s
        self.compiled, self.stream, self.quiet = compiled, stream, quiet
        self.cache: dict[Point, list[Score]] = {}  # per run

    @property
    def origin(self) -> Point:
        """The base parameters' point (accel scale 1)."""
        b = self.base
        return (math.degrees(b.gyro_noise), 1.0, math.degrees(b.roll_bias_walk), math.degrees(b.bias_walk))

    def distance(self, point: Point) -> float:
        """How far a point lies from the base parameters: the sum of |ln(value / base value)|."""
        return sum(abs(math.log(v / o)) for v, o in zip(point, self.origin, strict=True))

    def choose(self, targets: Targets) -> Point:
        """The rule's choice among every point scored so far."""
        points = list(self.cache)
        return points[pick([pooled(self.cache[p]) for p in points], targets, [self.distance(p) for p in points])]

    def plan(self, members: int) -> None:
        """Compiled or not, decided once for the search's expected size (members in all)."""
        if self.compiled is None:
            self.compiled = compile_pays(members * sum(r.n for r in self.runs))

    def per_run(self, params: Sequence[BiasEkfParams], label: str) -> list[list[Score]]:
        """Scores [run][member] of parameter sets, with a progress bar."""
        self.plan(len(params))
        compiled = self.compiled
        bar = None if self.quiet else ProgressBar(label, len(params) * sum(r.n for r in self.runs), self.stream)
        done = [0]

        def progress(n: int) -> None:
            done[0] += n
            if bar is not None:
                bar.update(done[0])

        out = [score_members(r, self.config, params, self.skip_s, compiled, progress) for r in self.runs]
        if bar is not None:
            bar.close()
        return out

    def scores(self, points: Sequence[Point], label: str) -> list[Score]:
        """The pooled Score of each point (the ones not scored yet run in one bank per run)."""
        missing = list(dict.fromkeys(p for p in points if p not in self.cache))
        if missing:
            got = self.per_run([candidate(self.base, p) for p in missing], label)
            for j, p in enumerate(missing):
                self.cache[p] = [got[r][j] for r in range(len(self.runs))]
        return [pooled(self.cache[p]) for p in points]


def pooled(scores: Sequence[Score]) -> Score:
    """The sums of several runs' scores."""
    total = Score()
    for s in scores:
        total = total + s
    return total


@dataclass
class Stage:
    """One stage of the search: the objective over a 2-D grid and the rule's pick."""

    result: StageResult  # names, a, b, values (objective deg^2), per_run
    points: list[list[Point]]  # [i][j]: the candidate at (a[i], b[j])
    scores: list[list[Score]]  # [i][j], pooled
    pick: tuple[int, int]  # the rule's choice in this stage

    @property
    def picked(self) -> tuple[float, float]:
        i, j = self.pick
        return float(self.result.a[i]), float(self.result.b[j])


def run_stage(scorer: Scorer, names: tuple[str, str], a: np.ndarray, b: np.ndarray,
              point: Callable[[float, float], Point], targets: Targets, label: str) -> Stage:
    """Score every (a[i], b[j]) (its Point from ``point``) and pick by the rule."""
    points = [point(x, y) for x in a for y in b]
    flat = scorer.scores(points, label)
    shape = (len(a), len(b))
    per_run = np.array([[s.objective(targets.use_pitch) for s in scorer.cache[p]] for p in points]).T
    values = np.array([s.objective(targets.use_pitch) for s in flat]).reshape(shape)
    result = StageResult(names, a, b, values, per_run.reshape((len(scorer.runs), *shape)))
    i, j = np.unravel_index(pick(flat, targets, [scorer.distance(p) for p in points]), shape)
    rows = [slice(k * len(b), (k + 1) * len(b)) for k in range(len(a))]
    return Stage(result, [points[r] for r in rows], [flat[r] for r in rows], (int(i), int(j)))


def two_stages(scorer: Scorer, grids: Sequence[np.ndarray], targets: Targets) -> tuple[Stage, Stage, Point]:
    """Stage 1 over (gyro_noise, accel_scale) at the base bias walks, stage 2 over the bias walks at its pick;
    the pick: the rule's choice among every candidate scored so far (stage 1's too, earlier searches' too)."""
    rb0, b0 = (float(f"{math.degrees(v):.6g}") for v in (scorer.base.roll_bias_walk, scorer.base.bias_walk))
    s1 = run_stage(scorer, ("gyro_noise", "accel_scale"), grids[0], grids[1], lambda g, k: (g, k, rb0, b0), targets,
                   "stage 1 (noise)  ")
    g, k = s1.picked
    s2 = run_stage(scorer, ("roll_bias_walk", "bias_walk"), grids[2], grids[3], lambda rb, b: (g, k, rb, b),
                   targets, "stage 2 (biases) ")
    return s1, s2, scorer.choose(targets)


# --- edges ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Widening:
    """A parameter whose pick lay on an edge of its grid, and what was done."""

    name: str
    value: float
    side: str  # "low" or "high"
    before: tuple[float, float]
    after: tuple[float, float] | None  # the widened grid's ends; None: not widened (``why``)
    why: str = ""

    def line(self) -> str:
        where = f"the {'bottom' if self.side == 'low' else 'top'} edge of [{self.before[0]:.4g}, {self.before[1]:.4g}]"
        if self.after is None:
            return f"{self.name}: the pick {self.value:.4g} lies on {where}; not widened: {self.why}"
        return (f"{self.name}: the pick {self.value:.4g} lay on {where}: grid widened to "
                f"[{self.after[0]:.4g}, {self.after[1]:.4g}] and searched again")


def edge_side(grid: np.ndarray, value: float) -> str | None:
    """'low' / 'high' when value is the grid's first / last point (a grid of one value, or of equal values,
    has no edge to widen)."""
    if len(grid) < 2 or not grid[-1] > grid[0]:
        return None
    return "low" if value == grid[0] else ("high" if value == grid[-1] else None)


def widened(grid: np.ndarray, side: str, fits: Callable[[float], bool]) -> np.ndarray | None:
    """The grid extended beyond its ``side`` end by a third of its points (at least 2) at its own geometric
    step, as far as ``fits`` (the filter's range) allows; None when not one point fits."""
    ratio = (grid[-1] / grid[0]) ** (1.0 / (len(grid) - 1))
    extra = []
    for k in range(1, max(2, len(grid) // 3) + 1):
        v = float(f"{(grid[-1] * ratio ** k if side == 'high' else grid[0] / ratio ** k):.6g}")
        if not fits(v):
            break
        extra.append(v)
    if not extra:
        return None
    return np.array(sorted({*grid.tolist(), *extra}))


def _fits(base: BiasEkfParams, index: int, pick_point: Point) -> Callable[[float], bool]:
    """Whether a value of parameter ``index`` (with the pick's others) makes parameters the filter takes."""
    def fits(v: float) -> bool:
        p = list(pick_point)
        p[index] = v
        try:
            candidate(base, (p[0], p[1], p[2], p[3]))
        except ValueError:
            return False
        return True

    return fits


def widen_edges(grids: list[np.ndarray], point: Point, base: BiasEkfParams) -> tuple[list[np.ndarray], list[Widening]]:
    """The grids with every one whose pick lies on an edge widened beyond it, and what was done."""
    out, notes = list(grids), []
    for k, (grid, value) in enumerate(zip(grids, point, strict=True)):
        side = edge_side(grid, value)
        if side is None:
            continue
        new = widened(grid, side, _fits(base, k, point))
        notes.append(Widening(PARAMETERS[k], value, side, (float(grid[0]), float(grid[-1])),
                              None if new is None else (float(new[0]), float(new[-1])),
                              "" if new is not None else "the filter's range ends there"))
        if new is not None:
            out[k] = new
    return out, notes


# --- the whole tuning ----------------------------------------------------------------------------------------


@dataclass
class BiasTuneResult:
    stage1: Stage  # (gyro_noise deg/sqrt(s), accel_scale), the last search's
    stage2: Stage  # (roll_bias_walk, bias_walk) deg/s/sqrt(s)
    params: BiasEkfParams  # the base parameters with the picked values
    point: Point  # the picked gyro_noise, accel scale, roll- and pitch-rate bias walks
    pick: Score  # pooled over the runs
    configured: Score  # the configured parameters (as the config has them, IMU delay too)
    rmse_alone: tuple[Point, Score]  # the lowest objective of every candidate scored, whatever its honesty
    targets: Targets
    widenings: list[Widening]  # every edge met, in order
    grids: list[np.ndarray]  # the last search's grids
    run_names: list[str]
    candidates: int  # parameter sets scored
    scorer: Scorer  # every score (tune_bias_ekf(..., scorer=) reuses them)

    @property
    def met(self) -> bool:
        """The pick meets the targets."""
        return self.targets.shortfall(self.pick) == 0.0

    @property
    def objective(self) -> float:
        """deg^2, the pick's."""
        return self.pick.objective(self.targets.use_pitch)

    @property
    def configured_objective(self) -> float:
        return self.configured.objective(self.targets.use_pitch)


def tune_bias_ekf(runs: Sequence[TuneRun], config: Any, grids: Sequence[np.ndarray], base: BiasEkfParams | None = None,
                  skip_s: float = 5.0, use_pitch: bool = False, min_within_3sigma_pct: float = 99.0,
                  valid_margin_pct: float = 2.0, nis_band: float = 0.0, max_widen: int = MAX_WIDEN, jobs: int = 1,
                  compiled: bool | None = None, stream: TextIO | None = None, quiet: bool = False,
                  scorer: Scorer | None = None) -> BiasTuneResult:
    """The search and the rule (module docstring) over the runs; ``base``: the parameters the grids vary
    (default the configured ones; ``tune`` gives them its IMU delay); grids: gyro_noise, accel_scale,
    roll_bias_walk, bias_walk (deg/sqrt(s), 1, deg/s/sqrt(s)); margins in percentage points. ``scorer``: the
    Scorer of an earlier search with the same runs, base and skip (its scores are reused; other targets)."""
    set_kernel_threads(jobs)
    base = base or config.bias_ekf
    if scorer is None:
        scorer = Scorer(runs, config, base, skip_s, compiled, stream, quiet)
    elif (scorer.base != base or scorer.skip_s != skip_s or len(scorer.runs) != len(runs)
          or any(a is not b for a, b in zip(scorer.runs, runs, strict=True))):
        raise ValueError("the scorer was made for other runs, base parameters or skip")
    grids = [round6(g) for g in grids]
    scorer.plan(1 + len(grids[0]) * len(grids[1]) + len(grids[2]) * len(grids[3]))
    configured = pooled([r[0] for r in scorer.per_run([config.bias_ekf], "configured       ")])
    targets = Targets(min_within_3sigma_pct, configured.valid_pct - valid_margin_pct, nis_band, use_pitch)
    widenings: list[Widening] = []
    for round_ in range(max_widen + 1):
        s1, s2, point = two_stages(scorer, grids, targets)
        new, notes = widen_edges(grids, point, base)
        last = round_ == max_widen
        widenings += [dataclasses.replace(w, after=None, why=f"--max-widen {max_widen} reached")
                      if last and w.after is not None else w for w in notes]
        if last or all(w.after is None for w in notes):
            break
        grids = new
    alone = min(scorer.cache, key=lambda p: pooled(scorer.cache[p]).objective(use_pitch))
    return BiasTuneResult(s1, s2, candidate(base, point), point, pooled(scorer.cache[point]), configured,
                          (alone, pooled(scorer.cache[alone])), targets, widenings, grids, [r.name for r in runs],
                          len(scorer.cache) + 1, scorer)


# --- output --------------------------------------------------------------------------------------------------


def format_point(point: Point) -> str:
    """The four values of a point with their units."""
    g, k, rb, b = point
    return (f"gyro_noise {g:.4g} deg/sqrt(s), accel_noise x {k:.4g}, roll-rate bias walk {rb:.4g}, "
            f"pitch-rate bias walk {b:.4g} deg/s/sqrt(s)")


def format_rule(result: BiasTuneResult, valid_margin_pct: float) -> str:
    """The rule in one sentence, with this tuning's numbers."""
    t = result.targets
    what = "roll MSE + pitch MSE" if t.use_pitch else "roll RMSE"
    nis = (f", a mean NIS within [1/{t.nis_band:g}, {t.nis_band:g}] x its expectation" if t.nis_band > 1.0 else "")
    return (f"rule: the lowest {what} among the candidates with >= {t.min_within_3sigma_pct:g} % of the valid "
            f"samples within 3 sigma{nis} and valid >= {t.valid_floor_pct:.1f} % of the time (the configured "
            f"values' {result.configured.valid_pct:.1f} % less {valid_margin_pct:g} points)")


def _fmt(value: float, spec: str, width: int) -> str:
    return f"{value:{width}{spec}}" if math.isfinite(value) else f"{'-':>{width}}"


def format_score_table(rows: Sequence[tuple[str, Score]], truth: bool) -> str:
    """One line per (label, score): roll and pitch RMSE (deg), mean NIS and its expectation, % within 3 sigma,
    % valid, and (``truth``: every run's reference is a truth) the seconds valid while > 5 deg wrong."""
    lines = [f"  {'':24s}{'roll RMSE':>10s}{'pitch RMSE':>11s}{'mean NIS':>9s}{'expected':>9s}{'in 3 sigma':>11s}"
             f"{'valid':>8s}{'valid, >5 deg':>14s}",
             f"  {'':24s}{'[deg]':>10s}{'[deg]':>11s}{'':>9s}{'':>9s}{'[%]':>11s}{'[%]':>8s}{'[s]':>14s}"]
    for label, s in rows:
        lines.append(f"  {label:24s}{_fmt(s.roll_rmse_deg, '.3f', 10)}{_fmt(s.pitch_rmse_deg, '.3f', 11)}"
                     f"{_fmt(s.mean_nis, '.2f', 9)}{_fmt(s.nis_expected, '.2f', 9)}{s.within_3sigma_pct:11.1f}"
                     f"{s.valid_pct:8.1f}{_fmt(s.wrong_s if truth else math.nan, '.2f', 14)}")
    return "\n".join(lines)


def format_summary(result: BiasTuneResult, valid_margin_pct: float, truth: bool) -> str:
    """The rule, the configured values, the lowest RMSE alone and the pick, and what the edges did."""
    alone_point, alone = result.rmse_alone
    same = alone_point == result.point
    rows = [("configured", result.configured), ("lowest RMSE alone" + (" = pick" if same else ""), alone),
            ("pick", result.pick)]
    lines = [format_rule(result, valid_margin_pct), format_score_table(rows, truth)]
    if not same:
        miss = result.targets.shortfall(alone)
        why = (f"it misses the targets by {miss:.1f} points: not taken" if miss > 0 else
               f"its objective is within {100 * TIE_TOLERANCE:g} % of the pick's, which lies nearer the configured "
               "values")
        lines.append(f"  lowest RMSE alone: {format_point(alone_point)}; {why}")
    if not result.met:
        lines.append(f"  note: no candidate meets the targets; the pick misses them least "
                     f"({result.targets.shortfall(result.pick):.1f} points)")
    lines.extend(f"  edge: {w.line()}" for w in result.widenings)
    return "\n".join(lines)


def format_rule_table(stage: Stage, targets: Targets, top: int = 10) -> str:
    """The ``top`` candidates of a stage in the rule's order: the two values, objective, the scores, met."""
    a_name, b_name = stage.result.names
    flat = [(targets.key(s), i, j) for i, row in enumerate(stage.scores) for j, s in enumerate(row)]
    lines = [f"{'rank':>4}  {a_name:>14}  {b_name:>14}  {'roll RMSE':>9}  {'in 3 sigma':>10}  {'valid':>6}  "
             f"{'NIS/exp.':>8}  {'meets':>5}"]
    for rank, (_, i, j) in enumerate(sorted(flat)[:top], 1):
        s = stage.scores[i][j]
        ratio = s.mean_nis / s.nis_expected if s.nis_n else math.nan
        lines.append(f"{rank:>4}  {stage.result.a[i]:>14.4g}  {stage.result.b[j]:>14.4g}  {s.roll_rmse_deg:>9.3f}  "
                     f"{s.within_3sigma_pct:>10.1f}  {s.valid_pct:>6.1f}  {_fmt(ratio, '.2f', 8)}  "
                     f"{'yes' if targets.shortfall(s) == 0 else 'no':>5}")
    return "\n".join(lines)


def format_bias_snippet(result: BiasTuneResult, skip_s: float, imu_delay_s: float | None = None) -> str:
    """Ready-to-paste ``estimator.extended`` block (the keys of config/motoekf.yaml)."""
    def num(v: float) -> str:
        return _yaml_float(float(f"{v:.6g}"))

    g, _, rb, b = result.point
    accel = ", ".join(num(v) for v in result.params.accel_noise)
    p = result.pick
    text = (
        f"# motoekf tune --model extended: {len(result.run_names)} run(s) ({', '.join(result.run_names)}), "
        f"skip {skip_s:g} s: roll RMSE {p.roll_rmse_deg:.3f} deg (configured {result.configured.roll_rmse_deg:.3f}), "
        f"valid {p.valid_pct:.1f} % ({result.configured.valid_pct:.1f}), within 3 sigma {p.within_3sigma_pct:.1f} % "
        f"({result.configured.within_3sigma_pct:.1f})\n"
        "estimator:\n"
        "  extended:\n"
        f"    gyro_noise_dps_per_rt_s: {num(g)}  # roll/pitch random walk\n"
        f"    model_error_mps2: [{accel}]  # eq. (6) model error x, y, z\n"
        f"    roll_bias_walk_dps_per_rt_s: {num(rb)}\n"
        f"    bias_walk_dps_per_rt_s: {num(b)}  # pitch-rate bias\n"
    )
    if imu_delay_s is not None:
        text += f"    imu_delay_s: {imu_delay_s:.3f}  # s, best-fit lag of the default filter\n"
    return text


CSV_SCORES = ("roll_rmse_deg", "pitch_rmse_deg", "mean_nis", "nis_expected", "within_3sigma_pct", "valid_pct",
              "wrong_s")


def write_bias_results_csv(result: BiasTuneResult, path: Path) -> None:
    """Every grid point of the last search's two stages: stage, the four values, objective_deg2, the scores
    (pooled), whether it meets the targets, then the objective per run."""
    names = result.run_names
    lines = ["stage,gyro_noise_dps_per_rt_s,accel_scale,roll_bias_walk_dps_per_rt_s,bias_walk_dps_per_rt_s,"
             f"objective_deg2,{','.join(CSV_SCORES)},meets," + ",".join(f"mse_{i}_{n}" for i, n in enumerate(names))]
    for number, stage in ((1, result.stage1), (2, result.stage2)):
        r = stage.result
        for i, j in np.ndindex(r.values.shape):
            s = stage.scores[i][j]
            values = ",".join(f"{v:.9g}" for v in stage.points[i][j])
            scores = ",".join(f"{getattr(s, c):.6g}" for c in CSV_SCORES)
            per = ",".join(f"{v:.9g}" for v in r.per_run[:, i, j])
            lines.append(f"{number},{values},{r.values[i, j]:.9g},{scores},{int(result.targets.shortfall(s) == 0)},"
                         f"{per}")
    path.write_text("\n".join(lines) + "\n")
