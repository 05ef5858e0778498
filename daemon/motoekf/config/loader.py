"""Configuration: YAML file -> validated, immutable settings.

Every error names the file, the key and the reason (ConfigError), and echoes a value
only as a short prefix. Paths inside a config file are relative to the file; a bare
file name of a bus definition may also be one shipped with motoekf. Units of input
signals come from the DBC's unit strings; an unknown unit needs an explicit ``scale``
(to SI). Every number has a physical range. YAML aliases and anchors are refused (no
alias bombs, no recursive structures), and so are duplicate keys, merge keys, deep nesting,
huge integers and more than MAX_YAML_NODES nodes.
"""

from __future__ import annotations

import copy
import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.resolver import Resolver

from ..estimation.attitude_bias_ekf import BiasEkfParams
from ..estimation.attitude_ekf import PRESETS, STANDARD_GRAVITY, EkfParams
from ..estimation.attitude_result import STATUS_BITS
from ..estimation.correction_monitor import CorrectionParams
from ..estimation.frequency_separation import DEFAULT_CROSSOVER_HZ
from ..estimation.innovation_monitor import MonitorParams
from .e2e_settings import E2eSettings, read_e2e
from .echoed_values import short, short_key
from .source_files import (
    BUS_DEFINITION_FORMATS,
    MAX_CONFIG_BYTES,
    PACKAGED_CONFIG_DIR,
    PACKAGED_DBC_DIR,
    DefinitionSize,
    UnreadableFile,
    database_size,
    definition_size,
    read_regular_file,
    refuse_oversized,
    resolve_bus_definition,
)

REPO_ROOT = Path(__file__).resolve().parents[3]  # the checkout (tests, bench); not part of an installed package
DEFAULT_CONFIG = PACKAGED_CONFIG_DIR / "motoekf.yaml"
DEFAULT_DBC = PACKAGED_DBC_DIR / "motoekf.dbc"
MAX_NESTING = 32  # YAML mappings/lists inside each other; a config needs 4
MAX_INT_CHARS = 1000  # longer integer literals are refused before Python's int() limit (4300 digits) raises
# YAML nodes (values, lists, mappings, keys included) of a config file: the shipped ones have about 150. Counted
# while composing, so a file is refused at the first node past it; a config at the limit reads in 0.34 s with
# libyaml's parser, 1.4 s with PyYAML's own, on the 2-core development machine (check-config 1.2 s and 58 MB:
# bench/bench_footprint.py --check-config); a 1 MiB list took 23 s and 442 MB before
MAX_YAML_NODES = 20_000

SPEED_KINDS = ("wheel_rotation", "ground")  # inputs.<wheel>_wheel.speed_kind
IMU_INPUTS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
WHEELS = ("front", "rear")

# unit string (lower case, spaces removed) -> factor to SI, per physical kind
_DEG = math.pi / 180.0
_UNITS: dict[str, dict[str, float]] = {
    "rate": {
        "deg/s": _DEG, "°/s": _DEG, "dps": _DEG, "degree/s": _DEG, "degrees/s": _DEG, "deg/sec": _DEG,
        "°/sec": _DEG, "mdeg/s": _DEG / 1000.0, "mdps": _DEG / 1000.0, "rad/s": 1.0, "rad/sec": 1.0,
        "mrad/s": 0.001,
    },
    "accel": {
        "m/s^2": 1.0, "m/s²": 1.0, "m/s2": 1.0, "m/s/s": 1.0, "m/s**2": 1.0, "m/sec^2": 1.0, "m/sec2": 1.0,
        "mps2": 1.0, "g": STANDARD_GRAVITY, "mg": STANDARD_GRAVITY / 1000.0,
    },
    "speed": {"m/s": 1.0, "m/sec": 1.0, "mps": 1.0, "km/h": 1.0 / 3.6, "kph": 1.0 / 3.6, "kmh": 1.0 / 3.6,
              "km/hr": 1.0 / 3.6, "mph": 0.44704},
    "count": {"": 1.0, "tooth": 1.0, "teeth": 1.0, "count": 1.0, "counts": 1.0, "edges": 1.0, "-": 1.0},
    "time_us": {"us": 1.0, "µs": 1.0, "μs": 1.0, "usec": 1.0},
}
_KIND_WORDS = {
    "rate": "an angular rate (deg/s, °/s, rad/s)",
    "accel": "an acceleration (m/s^2, m/s², g)",
    "speed": "a speed (m/s, km/h, mph)",
    "count": "a tooth count (no unit, tooth, counts)",
    "time_us": "a time in microseconds (us, µs)",
}


# outputs.attitude: our quantities -> the DBC signal names of MOTOEKF_ATTITUDE (the short form)
ATTITUDE_VALUES = {"roll": "Roll", "pitch": "Pitch", "roll_std": "RollStd", "pitch_std": "PitchStd"}
STATUS_SIGNALS = {re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower(): name for name in STATUS_BITS}  # valid: Valid
ATTITUDE_QUANTITIES = (*ATTITUDE_VALUES, *STATUS_SIGNALS, "counter")
_ANGLE_UNITS = {"deg": 1.0, "°": 1.0, "degree": 1.0, "degrees": 1.0, "rad": _DEG, "mrad": _DEG * 1000.0}


def default_attitude_signals(message: Any) -> dict[str, str]:
    """Our quantities -> signals of an attitude message under our own names (``outputs.attitude: NAME``)."""
    names = {s.name for s in message.signals}
    mapping = {q: s for q, s in {**ATTITUDE_VALUES, **STATUS_SIGNALS}.items() if s in names}
    counter = next((s.name for s in message.signals if s.name.endswith("Counter")), None)
    if counter is not None:
        mapping["counter"] = counter
    return mapping


def angle_factor(unit: str | None) -> float | None:
    """Factor from degrees to an output signal's angle unit (deg, °, rad, mrad); None if not an angle."""
    return _ANGLE_UNITS.get((unit or "").strip().lower())


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def misalignment_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """body = M @ sensor for a sensor turned by Euler ZXY angles (rad): M = Rz(yaw) Rx(roll) Ry(pitch)."""
    return _rz(yaw) @ _rx(roll) @ _ry(pitch)


def misalignment_angles(m: Any) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a rotation matrix, the inverse of ``misalignment_matrix``."""
    m = np.asarray(m, dtype=float)
    roll = math.asin(max(-1.0, min(1.0, m[2, 1])))
    return roll, math.atan2(-m[2, 0], m[2, 2]), math.atan2(-m[0, 1], m[1, 1])


class ConfigError(ValueError):
    """A refused configuration: file, key and reason."""

    def __init__(self, file: str | Path, key: str, reason: str) -> None:
        reason = " ".join(reason.split())  # one line, whatever a parser's message holds (yaml's marks, cantools')
        self.file, self.key, self.reason = str(file), key, reason
        super().__init__(f"{file}: {key}: {reason}" if key else f"{file}: {reason}")


@dataclass(frozen=True)
class SignalRef:
    """One DBC signal feeding one estimator input; ``factor`` converts its physical value to SI."""

    message: str
    signal: str
    frame_id: int
    factor: float


@dataclass(frozen=True)
class WheelInput:
    """Either (tooth_count, edge_time) or a ready speed signal, plus the wheel geometry."""

    tooth_count: SignalRef | None
    edge_time: SignalRef | None
    speed: SignalRef | None
    teeth: int
    radius_m: float
    crown_radius_m: float  # tyre cross-section (crown) radius: rolling radius shrinks with lean
    # a speed signal's kind: "wheel_rotation" (the wheel's rate times a nominal radius, as ABS units send it:
    # reads high at lean, corrected by the crown radius) or "ground" (already the speed over the ground)
    speed_kind: str = "wheel_rotation"

    @property
    def lean_corrected(self) -> bool:
        """Whether V from this wheel is scaled for the rolling radius at lean (not for a ground speed)."""
        return self.speed is None or self.speed_kind == "wheel_rotation"


@dataclass(frozen=True)
class Config:
    path: Path
    interface: str
    channel: str
    bus_options: dict[str, Any]
    dbc_path: Path  # the first of dbc_paths
    dbc_paths: tuple[Path, ...]  # the bus definitions merged into db
    db: Any = field(repr=False, compare=False)
    imu: dict[str, SignalRef]  # keys IMU_INPUTS, sensor axes
    imu_matrix: tuple[tuple[float, float, float], ...]  # body = imu_matrix @ sensor (rows: body x, y, z)
    wheels: dict[str, WheelInput | None]
    trigger: str
    trigger_id: int
    stale_imu_s: float
    stale_wheel_s: float
    attitude_message: str
    attitude_signals: dict[str, str]  # our quantity (ATTITUDE_QUANTITIES) -> its signal in attitude_message
    diagnostics_messages: tuple[str, ...]  # each sent every diagnostics_period_s
    diagnostics_period_s: float
    ekf: EkfParams
    model: str  # the estimator that drives the outputs: "extended" (default) or "paper"
    bias_ekf: BiasEkfParams
    monitor: MonitorParams  # estimator.validity: the innovation monitor (and imu_spec's systematic errors)
    corrections: CorrectionParams  # estimator.validity: the correction monitor
    imu_spec: dict[str, float]  # imu_spec, as given (datasheet units)
    sideslip: float  # vehicle.sideslip_rad_per_mps2: rad of sideslip per m/s^2 of lateral acceleration
    max_valid_std: float  # rad: a larger roll or pitch standard deviation is not valid
    lean_rate_term: bool  # dV/dt at lean includes V d(k)/dt of the lean-dependent rolling radius
    gravity: float
    gyro_bias_at_standstill: bool
    gyro_bias_min_s: float
    gyro_bias_motion_s: float  # s: rest told from motion by the rates low-passed this long (0: each sample)
    initial_gyro_bias: tuple[float, float, float]  # rad/s, body axes
    settle_s: float  # 'converging' (not valid) this long after each (re)initialisation
    resettle_s: float  # the default filter after a re-initialisation from the measurements (not the start)
    baseline_crossover_hz: float
    speed_source: str
    standstill_s: float
    disagree_rel: float
    disagree_abs_mps: float
    e2e: dict[str, E2eSettings] = field(default_factory=dict)  # input message name -> its E2E checks
    imu_misalignment: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad, roll pitch yaw (in imu_matrix)
    missing_gyro: str | None = None  # a 5-axis IMU: the gyro input (sensor axis, body pitch) it does not have
    attitude_cycle_s: float = 0.01  # s: outputs.attitude_cycle_s, for an attitude message without GenMsgCycleTime
    warnings: list[str] = field(default_factory=list)  # what check-config prints beside OK (a likely mistake)
    notes: list[str] = field(default_factory=list)  # what check-config advises (a default that is rarely right)

    @property
    def input_ids(self) -> list[int]:
        """Frame IDs the service must receive (for kernel filters)."""
        ids = {ref.frame_id for ref in self.imu.values()}
        for wheel in self.wheels.values():
            if wheel is not None:
                ids.update(r.frame_id for r in (wheel.tooth_count, wheel.edge_time, wheel.speed) if r)
        ids.add(self.trigger_id)
        return sorted(ids)

    @property
    def output_ids(self) -> list[int]:
        """Frame IDs the service sends (attitude and diagnostics)."""
        return sorted({self.db.get_message_by_name(n).frame_id
                       for n in (self.attitude_message, *self.diagnostics_messages)})


class _Reader:
    """Walks the YAML mapping and raises ConfigError with dotted keys."""

    def __init__(self, path: Path, data: Any) -> None:
        self.path = path
        self.data = data
        self.used: set[str] = set()  # keys whose value was read
        self.asked: set[str] = set()  # keys looked up, given or not (their parents are known mappings)
        self.unbounded: set[str] = set()  # numbers read without a range (tests keep this empty)

    def fail(self, key: str, reason: str) -> ConfigError:
        return ConfigError(self.path, key, reason)

    def get(self, key: str, default: Any = ..., kind: type | tuple[type, ...] | None = None) -> Any:
        node: Any = self.data
        parts = key.split(".")
        self.asked.add(key)
        for i, part in enumerate(parts):
            if not isinstance(node, dict):
                raise self.fail(".".join(parts[:i]), "must be a mapping")
            if part not in node:
                if default is ...:
                    raise self.fail(key, "is required")
                return default
            node = node[part]
        self.used.add(key)
        if kind is not None and not isinstance(node, kind) or isinstance(node, bool) and kind in (int, float):
            raise self.fail(key, f"must be {_kind_name(kind)}, got {short(node)}")
        return node

    def number(self, key: str, default: float, positive: bool = True, allow_zero: bool = False,
               lo: float | None = None, hi: float | None = None) -> float:
        """A finite number within [lo, hi] and within its physical range (PHYSICAL_RANGES), if it has one."""
        value = self.get(key, default)
        if isinstance(value, str):  # YAML 1.1 reads 1e-6 (no dot) as a string; take it as the number meant
            try:
                value = float(value)
            except ValueError:
                raise self.fail(key, f"must be a finite number, got {short(value)}") from None
        try:
            ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            ok = False
        if not ok:
            raise self.fail(key, f"must be a finite number, got {short(str(value))}")
        if positive and (value < 0 or (value == 0 and not allow_zero)):
            raise self.fail(key, f"must be {'>= 0' if allow_zero else '> 0'}, got {short(value)}")
        table_lo, table_hi, unit = PHYSICAL_RANGES.get(key, (None, None, ""))
        lo = table_lo if lo is None else lo if table_lo is None else max(lo, table_lo)  # both: the tighter
        hi = table_hi if hi is None else hi if table_hi is None else min(hi, table_hi)
        if lo is None and hi is None:
            self.unbounded.add(key)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            lo_text = f"{lo:g}" if lo is not None else "-inf"
            hi_text = f"{hi:g}" if hi is not None else "inf"
            raise self.fail(key, f"must lie in [{lo_text}, {hi_text}]{' ' + unit if unit else ''}, got {short(value)}")
        return float(value)


# key -> (lowest, highest, unit) of every number a config may give: what a motorcycle, its sensors and
# its bus can physically be (estimator tuning and initial state keep their EkfParams bounds in _estimator).
PHYSICAL_RANGES: dict[str, tuple[float, float, str]] = {
    "stale_after_s.imu": (0.001, 10.0, "s"),
    "stale_after_s.wheels": (0.001, 10.0, "s"),
    "outputs.diagnostics_period_s": (0.01, 10.0, "s"),
    "outputs.attitude_cycle_s": (0.001, 1.0, "s"),
    "estimator.gravity_mps2": (9.7, 9.9, "m/s^2"),  # 9.76 (equator, high) .. 9.83 (poles)
    "estimator.gyro_bias_min_s": (0.01, 60.0, "s"),
    "estimator.gyro_bias_motion_s": (0.0, 1.0, "s"),
    "estimator.settle_s": (0.0, 60.0, "s"),
    "estimator.max_gap_s": (0.001, 10.0, "s"),
    "baseline.crossover_hz": (0.001, 5.0, "Hz"),
    "vehicle.standstill_s": (0.01, 10.0, "s"),
    "vehicle.disagree_rel": (0.01, 2.0, "(relative)"),
    "vehicle.disagree_abs_mps": (0.05, 20.0, "m/s"),
    **{f"vehicle.{w}.radius_m": (0.15, 0.5, "m") for w in ("front", "rear")},
    **{f"vehicle.{w}.crown_radius_m": (0.0, 0.2, "m") for w in ("front", "rear")},
}
INPUT_SCALE_RANGE = (1e-9, 1e9)  # |scale| of an input signal (physical value -> SI); negative flips the sign


def _kind_name(kind: Any) -> str:
    names = {str: "a string", dict: "a mapping", int: "an integer", float: "a number", list: "a list"}
    if isinstance(kind, tuple):
        return " or ".join(names.get(k, k.__name__) for k in kind)
    return names.get(kind, getattr(kind, "__name__", str(kind)))


_KNOWN_TOP = {
    "bus", "dbc", "inputs", "imu_mounting", "imu_misalignment_deg", "imu_spec", "trigger", "stale_after_s", "outputs",
    "estimator", "baseline", "vehicle",
}


class _RefusedYaml(yaml.YAMLError):
    """A YAML document refused by what it holds, not by its syntax: the dotted key (or '') and the reason."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(reason)
        self.key, self.reason = key, reason


class _ConfigYamlChecks:
    """What a config's YAML may not hold, on top of PyYAML's safe loading: aliases, anchors, merge keys and
    duplicate keys are refused, nesting, node count and integer literals capped (mixed into a loader).

    An alias makes a config a graph (8 nested levels of aliases expand to gigabytes; an alias
    inside its own anchor is a recursive structure); a config never needs one. A key given twice
    in a mapping is refused (SafeLoader keeps the last one silently: a second ``estimator:``
    erased the first's settings), and so is a merge key (``<<``), whose merged keys lose silently
    against the explicit ones.
    """

    _depth = 0

    def _start_checks(self) -> None:
        self._nodes = 0
        self._keys: list[str] = []  # dotted keys of the nodes being composed, outermost first
        self._mapping_keys: dict[int, str] = {}  # id of a composed mapping node -> its dotted key

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise yaml.composer.ComposerError(None, None, f"aliases (*{short_key(event.anchor)}) are not allowed "
                                              "in a motoekf config", event.start_mark)
        if getattr(event, "anchor", None) is not None:
            raise yaml.composer.ComposerError(None, None, f"anchors (&{short_key(event.anchor)}) are not allowed "
                                              "in a motoekf config", event.start_mark)
        if self._depth >= MAX_NESTING:
            raise yaml.composer.ComposerError(None, None, f"nested more than {MAX_NESTING} levels deep",
                                              event.start_mark)
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:  # counted while composing: refused before the rest is even read
            raise _RefusedYaml("", f"more than {MAX_YAML_NODES} YAML nodes (values, lists and mappings) by line "
                               f"{event.start_mark.line + 1}; a config has a few hundred")
        key = self._child_key(index)
        self._keys.append(key)
        self._depth += 1
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
            self._keys.pop()
        if isinstance(node, yaml.MappingNode):
            self._mapping_keys[id(node)] = key
        return node

    def _child_key(self, index: Any) -> str:
        """The dotted key of a node composed at ``index`` (a key node, a list position, None for a key)."""
        outer = self._keys[-1] if self._keys else ""
        if isinstance(index, int):
            return f"{outer}[{index}]"
        if isinstance(index, yaml.ScalarNode):
            return f"{outer}.{short_key(index.value)}" if outer else short_key(index.value)
        return outer

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            self._refuse_duplicates(node)
        return super().construct_mapping(node, deep=deep)

    def _refuse_duplicates(self, node: Any) -> None:
        """A mapping's keys, compared as read (1 and 0x1 are one key); merge keys refused."""
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise _RefusedYaml(self._mapping_keys.get(id(node), ""), "merge keys (<<) are not allowed in a "
                                   f"motoekf config (line {key_node.start_mark.line + 1})")
            key = self.construct_object(key_node)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:
                continue  # an unhashable key: SafeLoader refuses it
            if first is not key_node:
                outer = self._mapping_keys.get(id(node), "")
                raise _RefusedYaml(f"{outer}.{short_key(key)}" if outer else short_key(key),
                                   f"duplicate key (lines {first.start_mark.line + 1} and "
                                   f"{key_node.start_mark.line + 1})")

    def construct_yaml_int(self, node: Any) -> int:
        if len(node.value) > MAX_INT_CHARS:
            raise yaml.constructor.ConstructorError(None, None, f"an integer of {len(node.value)} characters "
                                                    f"(at most {MAX_INT_CHARS})", node.start_mark)
        return super().construct_yaml_int(node)


class _ConfigYamlLoader(_ConfigYamlChecks, yaml.SafeLoader):
    """PyYAML's SafeLoader with the config's checks (its pure-Python scanner and parser)."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._start_checks()


if yaml.__with_libyaml__:  # PyYAML's wheels have it

    class _CParsedConfigYamlLoader(_ConfigYamlChecks, yaml.cyaml.CParser, Composer, SafeConstructor, Resolver):
        """The same with libyaml's scanner and parser (PyYAML's CSafeLoader less its C composer, so that every
        node passes the checks): a tenth of the time (a config at MAX_YAML_NODES: 0.15 s instead of 1.3 s)."""

        get_single_node = Composer.get_single_node
        get_node = Composer.get_node
        check_node = Composer.check_node

        def __init__(self, stream: Any) -> None:
            yaml.cyaml.CParser.__init__(self, stream)
            Composer.__init__(self)
            SafeConstructor.__init__(self)
            Resolver.__init__(self)
            self._start_checks()

    YAML_LOADER: type = _CParsedConfigYamlLoader
else:  # pragma: no cover - a PyYAML built without libyaml
    YAML_LOADER = _ConfigYamlLoader
for _loader in {_ConfigYamlLoader, YAML_LOADER}:
    _loader.add_constructor("tag:yaml.org,2002:int", _loader.construct_yaml_int)


def load_config(path: str | Path) -> Config:
    """Read and validate a config file (and its bus definitions). Raises ConfigError."""
    path = Path(path)
    return _validated(path, _parsed(path))


MAX_REPORTED_ERRORS = 20
REPORT_BUDGET_S = 3.0  # each further check loads the bus definitions again: a large DBC is not loaded 20 times


def config_errors(path: str | Path, first: ConfigError) -> list[ConfigError]:
    """Every independent error of a config file whose loading raised ``first`` (at most MAX_REPORTED_ERRORS, checked
    for at most REPORT_BUDGET_S), for check-config: first, then those found with each erring key left out.

    After an error at a key the file gives, that key is left out (as if not given: its default) and the file
    checked again; an error that leaving a key out cannot mend (a required key, the YAML, the bus definitions) or
    one that may follow from an earlier one (``_related``) ends the list.
    """
    errors = [first]
    try:
        data = _parsed(Path(path))
    except ConfigError:
        return errors
    start = time.monotonic()
    while (len(errors) < MAX_REPORTED_ERRORS and time.monotonic() - start < REPORT_BUDGET_S
           and _drop_key(data, errors[-1].key)):
        try:
            _validated(Path(path), copy.deepcopy(data))
            return errors
        except ConfigError as exc:
            if any(_related(exc.key, e.key) for e in errors):
                return errors  # perhaps a consequence of leaving an earlier key out: stop rather than mislead
            errors.append(exc)
    return errors


def _related(key: str, other: str) -> bool:
    """Whether an error at key may follow from leaving other out: one holds the other, or both lie in one
    second-level mapping (inputs.e2e: the counters of a group must agree; a section left empty)."""
    if key == other or key.startswith(other + ".") or other.startswith(key + "."):
        return True
    return key.count(".") >= 2 and other.count(".") >= 2 and key.split(".")[:2] == other.split(".")[:2]


def _drop_key(data: Any, key: str) -> bool:
    """Remove the dotted key (plain mapping keys only) from data; False where there is none to remove."""
    parts = key.split(".") if key else []
    node = data
    for part in parts[:-1]:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    if not parts or not isinstance(node, dict) or parts[-1] not in node:
        return False
    del node[parts[-1]]
    return True


def _parsed(path: Path) -> dict[str, Any]:
    """The config file's YAML mapping, read within the size cap. Raises ConfigError."""
    try:
        raw = read_regular_file(path, MAX_CONFIG_BYTES)
    except UnreadableFile as exc:
        raise ConfigError(path, "", str(exc)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not UTF-8 text (byte {exc.start})") from None
    try:
        data = yaml.load(text, Loader=YAML_LOADER)  # a SafeLoader
    except _RefusedYaml as exc:
        raise ConfigError(path, exc.key, exc.reason) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = str(getattr(exc, "problem", None) or exc)
        raise ConfigError(path, "", f"not valid YAML{where}: {problem[:200]}") from None
    except (RecursionError, ValueError, MemoryError) as exc:  # defence in depth: never a traceback
        raise ConfigError(path, "", f"not a usable YAML file ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", "must be a YAML mapping at the top level")
    return data


def _validated(path: Path, data: dict[str, Any]) -> Config:
    """The Config of a parsed file (its bus definitions loaded). Raises ConfigError."""
    for key in data:
        if key not in _KNOWN_TOP:
            raise ConfigError(path, short_key(key), f"unknown key (known: {', '.join(sorted(_KNOWN_TOP))})")
    reader = _Reader(path, data)
    config = _build(reader)
    _refuse_unknown_keys(reader)
    return config


def _refuse_unknown_keys(rd: _Reader) -> None:
    """Every key under the sections, at any depth, must have been read: a typo is an error, not a default.

    A mapping is known when some key below it was looked up; anything else not read is unknown,
    an (empty) mapping included.
    """

    def walk(node: Any, prefix: str) -> None:
        if prefix in rd.used:
            return
        if not (isinstance(node, dict) and any(k.startswith(prefix + ".") for k in rd.asked)):
            raise rd.fail(prefix, "unknown key")
        for key, value in node.items():
            walk(value, f"{prefix}.{short_key(key)}")

    for section in ("bus", "imu_mounting", "imu_misalignment_deg", "imu_spec", "stale_after_s", "outputs", "estimator",
                    "baseline", "vehicle"):
        if section in rd.data:
            if not isinstance(rd.data[section], dict):
                raise rd.fail(section, "must be a mapping")
            walk(rd.data[section], section)


def _build(rd: _Reader) -> Config:
    """Each section's reader in turn adds its Config fields; then the Config."""
    fields: dict[str, Any] = {"path": rd.path}
    for section in _SECTIONS:
        section(rd, fields)
    fields["notes"] = _notes(rd, fields)
    return Config(**fields)


# measured on the fresh held-out set's race laps (bench/RESULTS.md, 2026-12-21, fourth session)
POSITION_NOTE = ("vehicle.imu_position_m is not set: the default [0, 0, 0.7] m puts the IMU above the rear tyre's "
                 "contact, where few bikes have it; measure it from the rear contact (x fwd, z up) or run "
                 "'motoekf calibrate LOG' (on a simulated race lap with the IMU 0.65 m ahead, telling it raised "
                 "the valid share from 60 to 86 %)")


# the shipped example's wheel radii (config/motoekf.yaml); the note measured on simulated rides (docs/commands.md)
EXAMPLE_RADII_M = {"front": 0.30, "rear": 0.31}
RADII_NOTE = ("vehicle.front.radius_m and vehicle.rear.radius_m are the example's 0.30 and 0.31 m: measure yours (the "
              "distance the bike rolls in one wheel turn, over 2 pi) or run 'motoekf calibrate LOG' (on a simulated "
              "race ride on wheels 10 % larger, telling them raised the valid share from 18 to 64 %)")


def _notes(rd: _Reader, f: dict[str, Any]) -> list[str]:
    """Advice on defaults that are rarely right for a real bike (check-config prints them)."""
    notes = []
    if f.get("model") == "extended" and "vehicle.imu_position_m" not in rd.used:
        notes.append(POSITION_NOTE)
    wheels = f.get("wheels") or {}
    encoders = {name: w.radius_m for name, w in wheels.items() if w is not None and w.speed is None}
    if f.get("model") == "extended" and encoders and all(EXAMPLE_RADII_M.get(n) == r for n, r in encoders.items()):
        notes.append(RADII_NOTE)
    return notes


def interface_problem(interface: str) -> str | None:
    """Why a python-can interface name cannot be used (unknown to python-can: the known ones listed), or None."""
    if interface in can.VALID_INTERFACES:
        return None
    return f"unknown python-can interface {short(interface)} (known: {', '.join(sorted(can.VALID_INTERFACES))})"


def _bus(rd: _Reader, f: dict[str, Any]) -> None:
    """bus.interface, bus.channel, bus.options (python-can)."""
    interface = rd.get("bus.interface", "socketcan", str)
    problem = interface_problem(interface)
    if problem:
        raise rd.fail("bus.interface", problem)
    channel = rd.get("bus.channel", "can0", (str, int))
    bus_options = rd.get("bus.options", {}, dict)
    for key in bus_options:
        if not isinstance(key, str) or not key.isidentifier():
            raise rd.fail("bus.options", f"option names must be identifiers, got {short(key)}")
        if key in ("interface", "bustype", "channel", "can_filters", "ignore_config", "config_context"):
            raise rd.fail(f"bus.options.{key}", "is set by motoekf itself (use bus.interface / bus.channel)")
    f.update(interface=interface, channel=str(channel), bus_options=bus_options)


def _dbc(rd: _Reader, f: dict[str, Any]) -> None:
    """dbc: one bus definition (DBC, ARXML, KCD, SYM) or a list, each relative to the config file or a
    packaged one by name; loaded strictly and merged into one database (no frame ID or name twice)."""
    value = rd.get("dbc", str(DEFAULT_DBC), (str, list))
    names = [value] if isinstance(value, str) else value
    if not names:
        raise rd.fail("dbc", "must name at least one file")
    loaded: list[tuple[Path, Any]] = []
    sizes: list[DefinitionSize] = []  # of the files loaded so far: together within SIZE_LIMITS
    for i, name in enumerate(names):
        key = "dbc" if isinstance(value, str) else f"dbc[{i}]"
        if not isinstance(name, str):
            raise rd.fail(key, f"must be a file name, got {short(name)}")
        try:
            path = resolve_bus_definition(name, rd.path.parent)
            if any(path == p for p, _ in loaded):
                raise UnreadableFile(f"{path} is listed twice")
            loaded.append((path, load_bus_definition(path, sizes)))
        except UnreadableFile as exc:
            raise rd.fail(key, str(exc)) from None
    f.update(dbc_path=loaded[0][0], dbc_paths=tuple(p for p, _ in loaded), db=_merged(rd, loaded))


def load_bus_definition(path: Path, before: list[DefinitionSize] | None = None) -> Any:
    """One bus definition file (DBC, ARXML, KCD, SYM by suffix), read boundedly, loaded strictly.

    Its size (with ``before``, the sizes of the files loaded before it for the same config, to which
    its own is appended) must be within SIZE_LIMITS: counted in the text before cantools reads it,
    and in the database after. Raises UnreadableFile with the reason ("cannot read: ...", "cannot
    load PATH: ...").
    """
    raw = read_regular_file(path)
    fmt, encoding = BUS_DEFINITION_FORMATS.get(path.suffix.lower(), (None, "utf-8"))
    text = raw.decode(encoding, errors="replace")
    sizes = [] if before is None else before
    so_far = sum(sizes, DefinitionSize())
    counted = definition_size(text, fmt)
    refuse_oversized(path, so_far + counted, bool(sizes))
    try:
        db = cantools.database.load_string(text, database_format=fmt, strict=True)
    except Exception as exc:  # noqa: BLE001 - cantools raises several kinds on a bad file
        raise UnreadableFile(f"cannot load {path}: {str(exc)[:200]}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise UnreadableFile(f"cannot load {path}: not a CAN database")
    size = database_size(db, counted.tokens)
    refuse_oversized(path, so_far + size, bool(sizes))
    sizes.append(size)
    return db


def _merged(rd: _Reader, loaded: list[tuple[Path, Any]]) -> Any:
    """One cantools database of several; a message name or frame ID in two files is refused."""
    if len(loaded) == 1:
        return loaded[0][1]
    by_name: dict[str, Path] = {}
    by_id: dict[tuple[int, bool], tuple[str, Path]] = {}
    messages, nodes = [], []
    for path, db in loaded:
        for m in db.messages:
            if m.name in by_name:
                raise rd.fail("dbc", f"message {m.name} is defined in both {by_name[m.name]} and {path}")
            frame = (m.frame_id, bool(m.is_extended_frame))
            if frame in by_id:
                other, other_path = by_id[frame]
                raise rd.fail("dbc", f"frame ID 0x{m.frame_id:X} is {other} in {other_path} and {m.name} in {path}")
            by_name[m.name], by_id[frame] = path, (m.name, path)
            messages.append(m)
        nodes += [n for n in db.nodes if n.name not in {k.name for k in nodes}]
    return cantools.database.can.Database(messages=messages, nodes=nodes, dbc_specifics=loaded[0][1].dbc,
                                          strict=True)


def _dbc_names(f: dict[str, Any]) -> str:
    """The bus definition file name(s), for 'is not in ...'."""
    return ", ".join(p.name for p in f["dbc_paths"])


def _signal(rd: _Reader, f: dict[str, Any], key: str, kind: str, node: Any) -> SignalRef:
    """One input signal ('MESSAGE.SIGNAL' or {signal, scale, invert}) of the DBC; its factor to SI from its
    unit (or ``scale``), negated with ``invert: true`` (a sensor whose axis points the other way)."""
    db = f["db"]
    scale, invert = None, False
    if isinstance(node, dict):
        unknown = set(node) - {"signal", "scale", "invert"}
        if unknown:
            raise rd.fail(key, f"unknown key {short(sorted(map(str, unknown))[0])} (known: signal, scale, invert)")
        scale, invert = node.get("scale"), node.get("invert", False)
        if not isinstance(invert, bool):
            raise rd.fail(f"{key}.invert", f"must be true or false, got {short(invert)}")
        node = node.get("signal")
        skey = f"{key}.signal"
    else:
        skey = key
    if not isinstance(node, str) or "." not in node:
        raise rd.fail(skey, f"must be 'MESSAGE.SIGNAL', got {short(node)}")
    msg_name, sig_name = node.split(".", 1)
    try:
        message = db.get_message_by_name(msg_name)
    except KeyError:
        raise rd.fail(skey, f"message {short(msg_name)} is not in {_dbc_names(f)}") from None
    try:
        sig = message.get_signal_by_name(sig_name)
    except KeyError:
        raise rd.fail(skey, f"message {msg_name} has no signal {short(sig_name)}") from None
    if sig.multiplexer_ids is not None:
        raise rd.fail(skey, f"{node} is multiplexed (sent only when the multiplexer is "
                      f"{', '.join(map(str, sig.multiplexer_ids))}); motoekf reads plain signals only")
    if scale is not None:
        try:
            bad = isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) \
                or scale == 0
        except OverflowError:
            bad = True
        if bad:
            raise rd.fail(f"{key}.scale", f"must be a non-zero finite number, got {short(str(scale))}")
        lo, hi = INPUT_SCALE_RANGE
        if not lo <= abs(scale) <= hi:
            raise rd.fail(f"{key}.scale", f"must lie in [{lo:g}, {hi:g}] or [{-hi:g}, {-lo:g}], got {short(scale)}")
        factor = float(scale)
        _warn_unit_mistake(rd, f, key, kind, node, sig.unit, factor)
    else:
        unit = _unit_key(sig.unit)
        table = _UNITS[kind]
        if unit not in table:
            raise rd.fail(
                skey,
                f"unit {short(sig.unit)} of {node} is not {_KIND_WORDS[kind]}; "
                f"give an explicit 'scale' (factor to SI)",
            )
        factor = table[unit]
    _warn_narrow_range(f, key, kind, node, sig, factor)
    return SignalRef(msg_name, sig_name, message.frame_id, -factor if invert else factor)


# what an input must be able to hold (SI): rates of a motorcycle's roll-in, specific force at 58 deg of
# lean plus bumps, the speed of a superbike; a signal that cannot will clip (and the input checks reject)
NEEDED_RANGE = {"rate": (1.75, "rad/s (100 deg/s)"), "accel": (19.6, "m/s^2 (2 g)"), "speed": (70.0, "m/s")}


def _warn_narrow_range(f: dict[str, Any], key: str, kind: str, node: str, sig: Any, factor: float) -> None:
    """A warning (Config.warnings) when the signal's raw range, or its DBC [min|max], times its factor to SI,
    cannot hold +-NEEDED_RANGE of its kind (0 to it for a speed)."""
    if kind not in NEEDED_RANGE or sig.is_float:
        return
    top = (1 << (sig.length - 1 if sig.is_signed else sig.length)) - 1
    bottom = -(top + 1) if sig.is_signed else 0
    lo, hi = sorted((bottom * sig.scale + sig.offset, top * sig.scale + sig.offset))
    lo = max(lo, sig.minimum) if sig.minimum is not None else lo
    hi = min(hi, sig.maximum) if sig.maximum is not None else hi
    lo_si, hi_si = sorted((lo * abs(factor), hi * abs(factor)))
    need, words = NEEDED_RANGE[kind]
    if hi_si >= need and (kind == "speed" or lo_si <= -need):
        return
    f.setdefault("warnings", []).append(
        f"{key}: {node} holds {lo_si:.3g} to {hi_si:.3g} only (SI); it needs {'up to' if kind == 'speed' else '+-'}"
        f" {need:g} {words}: it will clip on a ride")


def _unit_key(unit: str | None) -> str:
    """A DBC unit string as _UNITS spells it: lower case, without spaces."""
    return (unit or "").strip().lower().replace(" ", "")


# a 'scale' this far (a factor) from what the signal's DBC unit gives is probably a unit left out
UNIT_MISTAKE_RATIO = 5.0


def _warn_unit_mistake(rd: _Reader, f: dict[str, Any], key: str, kind: str, node: str, unit: str | None,
                       scale: float) -> None:
    """A warning (Config.warnings) when ``scale`` differs from the factor of the signal's own DBC unit by
    more than UNIT_MISTAKE_RATIO: `scale: -1` on a deg/s signal reads it as rad/s, 57x too large."""
    table = _UNITS[kind]
    unit_factor = table.get(_unit_key(unit))
    if unit_factor is None:
        return
    ratio = abs(scale) / unit_factor
    if 1.0 / UNIT_MISTAKE_RATIO <= ratio <= UNIT_MISTAKE_RATIO:
        return
    hint = " (to negate the signal and keep its unit: invert: true, without scale)" if scale < 0 else ""
    f.setdefault("warnings", []).append(
        f"{rd.path}: {key}.scale: {scale:g} reads {node} ({unit}) {ratio:.3g}x what its unit gives "
        f"({unit_factor:g}); is a unit missing?{hint}")


def _inputs(rd: _Reader, f: dict[str, Any]) -> None:
    """inputs: the six IMU signals and the wheels (with their vehicle.<wheel> geometry)."""
    inputs = rd.get("inputs", kind=dict)
    imu = {}
    missing = [name for name in IMU_INPUTS if name not in inputs]
    for name in missing:
        if name.startswith("accel") or len(missing) > 1:
            raise rd.fail(f"inputs.{name}", "is required (of the gyros, a 5-axis IMU may leave out the pitch rate "
                          "alone; the three accelerometers are needed)")
    for name in IMU_INPUTS:
        if name in inputs:
            imu[name] = _signal(rd, f, f"inputs.{name}", "rate" if name.startswith("gyro") else "accel",
                                inputs[name])
    f["missing_gyro"] = missing[0] if missing else None
    wheels = {wheel: _wheel(rd, f, wheel, inputs.get(f"{wheel}_wheel")) for wheel in WHEELS}
    if wheels["front"] is None and wheels["rear"] is None:
        raise rd.fail("inputs", "needs front_wheel or rear_wheel (or both)")
    for key in inputs:
        if key not in IMU_INPUTS and key not in ("front_wheel", "rear_wheel", "e2e"):
            raise rd.fail(f"inputs.{short_key(key)}", "unknown input (known: " + ", ".join(IMU_INPUTS)
                          + ", front_wheel, rear_wheel, e2e)")
    f.update(imu=imu, wheels=wheels)
    f["e2e"] = read_e2e(rd, f["db"], _input_messages(f), inputs.get("e2e"))


def _wheel(rd: _Reader, f: dict[str, Any], wheel: str, node: Any) -> WheelInput | None:
    """One wheel: vehicle.<wheel> geometry, then inputs.<wheel>_wheel (None when not given)."""
    key = f"inputs.{wheel}_wheel"
    teeth = rd.get(f"vehicle.{wheel}.teeth", 48, int)
    if not 1 <= teeth <= 1000:
        raise rd.fail(f"vehicle.{wheel}.teeth", f"must lie in [1, 1000], got {short(str(teeth))}")
    radius = rd.number(f"vehicle.{wheel}.radius_m", 0.30 if wheel == "front" else 0.31)
    crown = rd.number(f"vehicle.{wheel}.crown_radius_m", 0.06 if wheel == "front" else 0.08, allow_zero=True)
    if crown >= radius:
        raise rd.fail(f"vehicle.{wheel}.crown_radius_m", f"must be smaller than radius_m ({radius})")
    if node is None:
        return None
    if not isinstance(node, dict):
        raise rd.fail(key, "must be a mapping with tooth_count and edge_time, or speed")
    unknown = set(node) - {"tooth_count", "edge_time", "speed", "speed_kind"}
    if unknown:
        raise rd.fail(key, f"unknown key {short(sorted(map(str, unknown))[0])} "
                      "(known: tooth_count, edge_time, speed, speed_kind)")
    if "speed" in node:
        if "tooth_count" in node or "edge_time" in node:
            raise rd.fail(key, "give either speed or tooth_count + edge_time, not both")
        kind = rd.get(f"{key}.speed_kind", "wheel_rotation", str)
        if kind not in SPEED_KINDS:
            raise rd.fail(f"{key}.speed_kind", f"must be one of {', '.join(SPEED_KINDS)}, got {short(kind)}")
        return WheelInput(None, None, _signal(rd, f, f"{key}.speed", "speed", node["speed"]), teeth, radius, crown,
                          kind)
    if "speed_kind" in node:
        raise rd.fail(f"{key}.speed_kind", "applies to a speed signal only (tooth counts are the wheel's rotation)")
    for part in ("tooth_count", "edge_time"):
        if part not in node:
            raise rd.fail(f"{key}.{part}", "is required (or give speed instead)")
    return WheelInput(
        _signal(rd, f, f"{key}.tooth_count", "count", node["tooth_count"]),
        _signal(rd, f, f"{key}.edge_time", "time_us", node["edge_time"]),
        None, teeth, radius, crown,
    )


def _imu_mounting(rd: _Reader, f: dict[str, Any]) -> None:
    """imu_mounting (axis mapping, a proper rotation) and imu_misalignment_deg -> imu_matrix."""
    mounting = []
    axes = {"x": 0, "y": 1, "z": 2}
    for body in ("x", "y", "z"):
        spec = str(rd.get(f"imu_mounting.{body}", f"+{body}")).strip().lower()
        sign = -1.0 if spec.startswith("-") else 1.0
        axis = spec.lstrip("+-")
        if axis not in axes:
            raise rd.fail(f"imu_mounting.{body}", f"must be one of +x -x +y -y +z -z, got {short(spec)}")
        mounting.append((axes[axis], sign))
    if sorted(m[0] for m in mounting) != [0, 1, 2]:
        raise rd.fail("imu_mounting", "must use each sensor axis exactly once")
    # a proper rotation: the body axes built from sensor axes must be right-handed
    perm = np.zeros((3, 3))
    for row, (col, sign) in enumerate(mounting):
        perm[row, col] = sign
    if np.linalg.det(perm) < 0:
        raise rd.fail("imu_mounting", "is a reflection, not a rotation (flip one sign)")
    # a small misalignment left after the axis mapping: the (mapped) sensor's orientation in the
    # body frame as Euler ZXY angles, like the paper's attitude: body = Rz(yaw) Rx(roll) Ry(pitch) sensor
    mis = [math.radians(rd.number(f"imu_misalignment_deg.{k}", 0.0, positive=False, lo=-180.0, hi=180.0))
           for k in ("roll", "pitch", "yaw")]
    for key, value in zip(("roll", "pitch", "yaw"), mis, strict=True):
        if abs(value) > math.radians(30.0):
            raise rd.fail(f"imu_misalignment_deg.{key}", "must be within +-30 deg (use imu_mounting for the axes)")
    matrix = misalignment_matrix(*mis) @ perm
    f["imu_matrix"] = tuple(tuple(float(v) for v in row) for row in matrix)
    f["imu_misalignment"] = (mis[0], mis[1], mis[2])
    missing = f.get("missing_gyro")
    if missing and abs(matrix[1][IMU_INPUTS.index(missing)]) < math.cos(math.radians(30.0)):
        raise rd.fail(f"inputs.{missing}", "is required: the gyro a 5-axis IMU may leave out is the body's pitch "
                      "axis, and imu_mounting maps this sensor axis to another")


def _input_messages(f: dict[str, Any]) -> set[str]:
    """Names of the messages the inputs come in."""
    return {ref.message for ref in f["imu"].values()} | {
        r.message for w in f["wheels"].values() if w for r in (w.tooth_count, w.edge_time, w.speed) if r}


def _trigger(rd: _Reader, f: dict[str, Any]) -> None:
    """trigger: the input message whose arrival makes one estimator step (default: accel_z's)."""
    trigger = rd.get("trigger", f["imu"]["accel_z"].message, str)
    try:
        trigger_id = f["db"].get_message_by_name(trigger).frame_id
    except KeyError:
        raise rd.fail("trigger", f"message {short(trigger)} is not in {_dbc_names(f)}") from None
    input_messages = _input_messages(f)
    if trigger not in input_messages:
        raise rd.fail("trigger", f"must be one of the input messages ({', '.join(sorted(input_messages))}), "
                      f"got {short(trigger)}")
    f.update(trigger=trigger, trigger_id=trigger_id)


DEFAULT_DIAGNOSTICS = ("MOTOEKF_DIAG", "MOTOEKF_INPUT_CHECKS", "MOTOEKF_BUS_CHECKS")


def _outputs(rd: _Reader, f: dict[str, Any]) -> None:
    """outputs.attitude (one message with the attitude signals), outputs.diagnostics (a message name
    or a list of them, default DEFAULT_DIAGNOSTICS less those the DBC lacks): our output messages."""
    input_messages = _input_messages(f)
    db = f["db"]

    def output(key: str, name: Any) -> str:
        if not isinstance(name, str):
            raise rd.fail(key, f"must be a message name, got {short(name)}")
        try:
            db.get_message_by_name(name)
        except KeyError:
            raise rd.fail(key, f"message {short(name)} is not in {_dbc_names(f)}") from None
        if name in input_messages:
            raise rd.fail(key, f"{name} is an input message")
        return name

    value = rd.get("outputs.attitude", "MOTOEKF_ATTITUDE", (str, dict))
    if isinstance(value, dict) and not isinstance(value.get("message"), str):
        raise rd.fail("outputs.attitude.message", "is required: the name of the attitude message")
    attitude = output("outputs.attitude", value["message"] if isinstance(value, dict) else value)
    f["attitude_signals"] = _attitude_signals(rd, db.get_message_by_name(attitude), value)
    names = {m.name for m in db.messages}
    value = rd.get("outputs.diagnostics", [n for n in DEFAULT_DIAGNOSTICS if n in names], (str, list))
    diagnostics = [value] if isinstance(value, str) else value
    for i, name in enumerate(diagnostics):
        output(f"outputs.diagnostics[{i}]" if isinstance(value, list) else "outputs.diagnostics", name)
        if name == attitude or name in diagnostics[:i]:
            raise rd.fail("outputs.diagnostics", f"{name} is listed twice (or is the attitude message)")
    f.update(attitude_message=attitude, diagnostics_messages=tuple(diagnostics))


def _attitude_signals(rd: _Reader, message: Any, value: str | dict) -> dict[str, str]:
    """Our quantities -> the attitude message's signals: our names for ``attitude: NAME``, else the
    mapping of ``attitude: {message: NAME, signals: {roll: SIGNAL, ...}}`` (what is not mapped is not sent)."""
    if isinstance(value, str):
        missing = {"Roll", "Pitch", "RollStd", "PitchStd"} - {sig.name for sig in message.signals}
        if missing:
            raise rd.fail("outputs.attitude", f"{message.name} lacks the signal(s) {', '.join(sorted(missing))}")
        mapping = default_attitude_signals(message)
    else:
        for k in value:
            if k not in ("message", "signals"):
                raise rd.fail(f"outputs.attitude.{short_key(k)}", "unknown key (known: message, signals)")
        given = value.get("signals")
        if not isinstance(given, dict) or not given:
            raise rd.fail("outputs.attitude.signals", "is required: a mapping of our quantities to the message's "
                          f"signals ({', '.join(ATTITUDE_QUANTITIES)})")
        names = {s.name for s in message.signals}
        mapping = {}
        for quantity, signal in given.items():
            key = f"outputs.attitude.signals.{short_key(quantity)}"
            if quantity not in ATTITUDE_QUANTITIES:
                raise rd.fail(key, f"unknown quantity (known: {', '.join(ATTITUDE_QUANTITIES)})")
            if not isinstance(signal, str) or signal not in names:
                raise rd.fail(key, f"{message.name} has no signal {short(signal)}")
            if signal in mapping.values():
                raise rd.fail(key, f"{signal} is already mapped")
            mapping[quantity] = signal
        if not {"roll", "pitch"} & set(mapping):
            raise rd.fail("outputs.attitude.signals", "must map roll or pitch (or both)")
    for quantity, signal in mapping.items():
        sig = message.get_signal_by_name(signal)
        if sig.multiplexer_ids is not None or sig.is_multiplexer:
            raise rd.fail("outputs.attitude", f"{message.name}.{signal} is multiplexed; motoekf sends plain "
                          "signals only")
        if quantity in ATTITUDE_VALUES and angle_factor(sig.unit) is None:
            raise rd.fail("outputs.attitude", f"unit {short(sig.unit or '')} of {message.name}.{signal} ({quantity}) "
                          "is not an angle (deg, °, rad, mrad)")
    return mapping


def _estimator(rd: _Reader, f: dict[str, Any]) -> None:
    """estimator: preset, q, r, Kq, Kr, initial state and limits -> EkfParams; initial gyro bias (deg/s)."""
    preset = rd.get("estimator.preset", "experimental", str)
    if preset not in PRESETS:
        raise rd.fail("estimator.preset", f"unknown preset {short(preset)} (known: {', '.join(sorted(PRESETS))})")
    bounds = {"q": (1e-15, 1e6), "r": (1e-9, 1e12), "kq": (1e-6, 1e6), "kr": (1e-6, 1e6)}
    tuning = {k: rd.number(f"estimator.{k}", PRESETS[preset][k], lo=lo, hi=hi) for k, (lo, hi) in bounds.items()}
    deg = math.radians
    f["ekf"] = EkfParams(
        **tuning,
        initial_roll=deg(rd.number("estimator.initial_roll_deg", 0.0, positive=False, lo=-80.0, hi=80.0)),
        initial_pitch=deg(rd.number("estimator.initial_pitch_deg", 0.0, positive=False, lo=-45.0, hi=45.0)),
        initial_roll_std=deg(rd.number("estimator.initial_roll_std_deg", 30.0, lo=1e-4, hi=180.0)),
        initial_pitch_std=deg(rd.number("estimator.initial_pitch_std_deg", 10.0, lo=1e-4, hi=180.0)),
        max_gap_s=rd.number("estimator.max_gap_s", 0.1, lo=1e-4, hi=3600.0),
        max_abs_roll=deg(rd.number("estimator.max_abs_roll_deg", 80.0, lo=1.0, hi=89.0)),
    )

    bias = rd.get("estimator.initial_gyro_bias_dps", [0.0, 0.0, 0.0], list)
    try:
        ok = len(bias) == 3 and all(isinstance(b, int | float) and not isinstance(b, bool) and math.isfinite(b)
                                    and abs(b) < 100.0 for b in bias)
    except OverflowError:
        ok = False
    if not ok:
        raise rd.fail("estimator.initial_gyro_bias_dps", f"must be three numbers [x, y, z] (deg/s), got {short(bias)}")
    f["initial_gyro_bias"] = tuple(math.radians(b) for b in bias)


MODELS = ("extended", "paper")

# imu_spec: the IMU as its datasheet describes it, key -> (default, lo, hi, meaning). The defaults are those of a
# typical automotive MEMS IMU (Bosch MM7.10 / SMI230 class: gyro noise 0.01-0.05 deg/s/sqrt(Hz), offset drift
# over temperature +-1 deg/s, scale factor +-1 to 3 %, cross-axis 0.5-1 deg; the conservative end where a
# datasheet gives a range). Every noise level of the default filter and its validity tests derives from these
# (README: "The sensor, described once"); estimator.extended.* still overrides a derived value.
IMU_SPEC: dict[str, tuple[float, float, float, str]] = {
    "gyro_noise_density_dps_per_rt_hz": (0.05, 1e-4, 10.0, "gyro white noise (angle random walk)"),
    "gyro_bias_drift_dps_per_rt_s": (0.003, 1e-6, 10.0,
                                     "in-run bias drift as a random walk (0.003: 0.2 deg/s within an hour)"),
    "gyro_turn_on_bias_dps": (1.0, 1e-3, 30.0, "turn-on bias (1 sigma), before the first standstill"),
    "gyro_scale_error_pct": (1.0, 0.0, 20.0, "scale-factor error (1 sigma)"),
    "gyro_misalignment_deg": (0.5, 0.0, 10.0, "cross-axis misalignment (1 sigma)"),
    "accel_bias_mps2": (0.1, 0.0, 5.0, "bias left after calibration (1 sigma): the filter cannot see it"),
    "accel_scale_error_pct": (1.0, 0.0, 20.0, "scale-factor error (1 sigma)"),
    "accel_misalignment_deg": (0.5, 0.0, 10.0, "cross-axis misalignment (1 sigma)"),
    "bandwidth_hz": (7.0, 0.5, 1000.0, "the sensor's own low-pass (2nd-order Butterworth): its group delay"),
}


def _imu_spec(rd: _Reader, f: dict[str, Any]) -> None:
    """imu_spec: the IMU's datasheet values (IMU_SPEC), SI inside (rad, rad/s, fractions, Hz)."""
    spec = {key: rd.number("imu_spec." + key, d, allow_zero=lo == 0.0, lo=lo, hi=hi)
            for key, (d, lo, hi, _) in IMU_SPEC.items()}
    f["imu_spec"] = spec


def imu_delay_s(bandwidth_hz: float) -> float:
    """Group delay (s) at low frequency of a 2nd-order Butterworth low-pass of that cut-off: sqrt(2) / (2 pi f)."""
    return math.sqrt(2.0) / (2.0 * math.pi * bandwidth_hz)


def _validity(rd: _Reader, f: dict[str, Any], spec: dict[str, float]) -> None:
    """estimator.validity: the innovation and correction monitors' tests (MonitorParams, CorrectionParams)."""
    key = "estimator.validity."
    m, c = MonitorParams(), CorrectionParams()
    lims = m.limits
    limits = tuple(rd.number(key + f"innovation_limit_{a}_mps2", v, lo=0.01, hi=20.0)
                   for a, v in zip("xyz", lims, strict=True))
    f["monitor"] = MonitorParams(
        tau_s=rd.number(key + "innovation_window_s", m.tau_s, lo=0.01, hi=60.0),
        limits=limits,  # type: ignore[arg-type]
        open_tau_s=rd.number(key + "bias_step_window_s", m.open_tau_s, lo=0.01, hi=60.0),
        open_limits=(rd.number(key + "bias_step_limit_x_mps2", m.open_limits[0], lo=0.01, hi=20.0),
                     rd.number(key + "bias_step_limit_y_mps2", m.open_limits[1], lo=0.01, hi=20.0)),
        hold_s=rd.number(key + "innovation_hold_s", m.hold_s, allow_zero=True, hi=600.0),
        degrade_limit=rd.number(key + "lateral_drift_limit_mps2", m.degrade_limit, lo=0.01, hi=20.0),
        baseline_tau_s=rd.number(key + "lateral_level_window_s", m.baseline_tau_s, lo=0.1, hi=3600.0),
        slip_gain=f["sideslip"],
        sensor_sigmas=rd.number(key + "sensor_sigmas", m.sensor_sigmas, allow_zero=True, hi=20.0),
        lever_sigmas=rd.number(key + "lever_arm_sigmas", m.lever_sigmas, allow_zero=True, hi=20.0),
        gyro_scale_error=spec["gyro_scale_error_pct"] / 100.0,
        gyro_cross_axis=math.radians(spec["gyro_misalignment_deg"]),
        accel_scale_error=spec["accel_scale_error_pct"] / 100.0,
        accel_cross_axis=math.radians(spec["accel_misalignment_deg"]),
    )
    f["corrections"] = CorrectionParams(
        tau_s=rd.number(key + "correction_window_s", c.tau_s, lo=0.05, hi=600.0),
        sigmas=rd.number(key + "correction_sigmas", c.sigmas, lo=0.5, hi=100.0),
        hold_s=rd.number(key + "correction_hold_s", c.hold_s, allow_zero=True, hi=600.0),
        settle_s=rd.number(key + "correction_settle_s", c.settle_s, allow_zero=True, hi=600.0),
        quiet_fraction=rd.number(key + "correction_quiet_fraction", c.quiet_fraction, lo=0.01, hi=1.0),
        floor=math.radians(rd.number(key + "correction_floor_deg", math.degrees(c.floor), allow_zero=True, hi=90.0)),
    )


def _estimator_model(rd: _Reader, f: dict[str, Any]) -> None:
    """estimator.model and estimator.extended: the default filter (attitude_bias_ekf) and its noise levels."""
    model = rd.get("estimator.model", "extended", str)
    if model not in MODELS:
        raise rd.fail("estimator.model", f"must be one of {', '.join(MODELS)}, got {short(model)}")
    f["model"] = model
    d = BiasEkfParams()
    deg = math.radians
    ext = "estimator.extended."

    def triple(key: str, default: tuple[float, float, float], lo: float, hi: float) -> tuple[float, float, float]:
        value = rd.get(key, list(default), list)
        try:
            ok = len(value) == 3 and all(isinstance(v, int | float) and not isinstance(v, bool) and lo <= v <= hi
                                         for v in value)
        except (OverflowError, TypeError):
            ok = False
        if not ok:
            raise rd.fail(key, f"must be three numbers in [{lo:g}, {hi:g}], got {short(value)}")
        return tuple(float(v) for v in value)  # type: ignore[return-value]

    spec = f["imu_spec"]
    drift = spec["gyro_bias_drift_dps_per_rt_s"]
    # the tyres' sideslip per lateral acceleration (the paper's largest neglected term): its rate widens the
    # innovation monitor's lateral limit (a forward-force term in R on x, sideslip * a_lat^2, was tried: no
    # change on the tuning set's race rides, bench/RESULTS.md)
    f["sideslip"] = rd.number("vehicle.sideslip_rad_per_mps2", MonitorParams().slip_gain, allow_zero=True, hi=0.1)
    min_s = rd.number("estimator.gyro_bias_min_s", 0.5)
    unmeasured_pitch_rate = deg(rd.number(ext + "unmeasured_pitch_rate_dps", 3.0, lo=0.01, hi=100.0))
    f["bias_ekf"] = BiasEkfParams(
        # a 5-axis IMU: the pitch rate is assumed 0 and its std (the suspension's and the road's pitching) is
        # pitch process noise, correlated over UNMEASURED_PITCH_RATE_TIME_S
        unmeasured_pitch_rate=unmeasured_pitch_rate if f.get("missing_gyro") else 0.0,
        gyro_noise=deg(rd.number(ext + "gyro_noise_dps_per_rt_s", spec["gyro_noise_density_dps_per_rt_hz"],
                                 lo=1e-4, hi=10.0)),
        # the roll-rate bias state also takes the roll axis' model error (the sideslip rate of a roll-in): its
        # walk is the filter's, not the sensor's (chosen on the tuning set, bench_bias_steps)
        roll_bias_walk=deg(rd.number(ext + "roll_bias_walk_dps_per_rt_s", math.degrees(d.roll_bias_walk),
                                     lo=1e-6, hi=10.0)),
        bias_walk=deg(rd.number(ext + "bias_walk_dps_per_rt_s", drift, lo=1e-6, hi=10.0)),
        # the yaw-rate bias is not observable on a straight (V(t) linear in time leaves eq. (6) degenerate), so its
        # uncertainty must grow there as fast as a real drift can go: a thermal ramp of 1.5 deg/s in 60 s was
        # valid while 5 deg wrong for 6.6 s on the tuning set with the sensor's 0.003, 0 s with 0.02 (yaw-rate
        # bias steps alike, 41 s either way: bench_bias_steps)
        yaw_bias_walk=deg(rd.number(ext + "yaw_bias_walk_dps_per_rt_s", max(drift, 0.02), lo=1e-6, hi=10.0)),
        bias_open_walk=deg(rd.number(ext + "bias_open_walk_dps_per_rt_s", math.degrees(d.bias_open_walk),
                                     lo=1e-6, hi=10.0)),
        # the misfit of eq. (6) per body axis (sideslip on y, heave and suspension on z, tyre slip on x);
        # accel_noise_mps2, its former name, is still read
        accel_noise=triple(ext + "model_error_mps2", triple(ext + "accel_noise_mps2", d.accel_noise, 0.01, 50.0),
                           0.01, 50.0),
        accel_bias_std=rd.number(ext + "accel_bias_std_mps2", spec["accel_bias_mps2"], allow_zero=True, hi=5.0),
        output_lead_s=rd.number(ext + "imu_delay_s", imu_delay_s(spec["bandwidth_hz"]), allow_zero=True, hi=0.2),
        initial_bias_std=deg(spec["gyro_turn_on_bias_dps"]),
        # a standstill's mean of white gyro noise over (at least) gyro_bias_min_s
        standstill_bias_std=deg(spec["gyro_noise_density_dps_per_rt_hz"] / math.sqrt(min_s)),
        gyro_scale_error=spec["gyro_scale_error_pct"] / 100.0,
        gyro_cross_axis=deg(spec["gyro_misalignment_deg"]),
        accel_scale_error=spec["accel_scale_error_pct"] / 100.0,
        accel_cross_axis=deg(spec["accel_misalignment_deg"]),
        rate_error_time_s=rd.number(ext + "rate_error_time_s", d.rate_error_time_s, allow_zero=True, hi=60.0),
        wdot_tau_s=rd.number(ext + "rate_derivative_tau_s", 0.02, allow_zero=True, hi=1.0),
        model_error_time_s=rd.number(ext + "model_error_time_s", d.model_error_time_s, allow_zero=True, hi=10.0),
        imu_position_std_m=rd.number("vehicle.imu_position_std_m", 0.2, allow_zero=True, hi=3.0),
        imu_position_m=triple("vehicle.imu_position_m", d.imu_position_m, -3.0, 3.0),
        gate_sigma=rd.number(ext + "gate_sigma", d.gate_sigma, lo=2.0, hi=100.0),
        max_gap_s=rd.number("estimator.max_gap_s", 0.1, lo=1e-4, hi=3600.0),
        max_abs_roll=deg(rd.number("estimator.max_abs_roll_deg", 80.0, lo=1.0, hi=89.0)),
    )
    f["max_valid_std"] = deg(rd.number(ext + "max_valid_std_deg", 2.0, lo=0.1, hi=30.0))
    _validity(rd, f, spec)
    f["lean_rate_term"] = rd.get("estimator.lean_rate_term", True, bool)
    # 2 s, not 1: a filter re-initialised mid-corner still has a high gain after 1 s, and the model error of a
    # roll transient then pulls it 5-7 deg off while valid (bench_validity, faults ride: 4 of 75 rides, 0
    # with 2 s, 2 points of valid share; 3 s gained nothing more)
    f["resettle_s"] = rd.number(ext + "resettle_s", 2.0, allow_zero=True, hi=60.0)


def _vehicle(rd: _Reader, f: dict[str, Any]) -> None:
    """vehicle.speed_source: the wheel that drives V (the other is the fallback)."""
    speed_source = rd.get("vehicle.speed_source", "front", str)
    if speed_source not in WHEELS:
        raise rd.fail("vehicle.speed_source", f"must be front or rear, got {short(speed_source)}")
    f["speed_source"] = speed_source


def _plain_settings(rd: _Reader, f: dict[str, Any]) -> None:
    """Plain numbers and flags with defaults, of several sections (read last, in this order)."""
    f.update(
        stale_imu_s=rd.number("stale_after_s.imu", 0.05),
        stale_wheel_s=rd.number("stale_after_s.wheels", 0.10),
        diagnostics_period_s=rd.number("outputs.diagnostics_period_s", 1.0),
        attitude_cycle_s=rd.number("outputs.attitude_cycle_s", 0.01),
        gravity=rd.number("estimator.gravity_mps2", STANDARD_GRAVITY),
        gyro_bias_at_standstill=rd.get("estimator.gyro_bias_at_standstill", True, bool),
        gyro_bias_min_s=rd.number("estimator.gyro_bias_min_s", 0.5),
        gyro_bias_motion_s=rd.number("estimator.gyro_bias_motion_s", 0.1, allow_zero=True),
        settle_s=rd.number("estimator.settle_s", 3.0, allow_zero=True),
        baseline_crossover_hz=rd.number("baseline.crossover_hz", DEFAULT_CROSSOVER_HZ),
        standstill_s=rd.number("vehicle.standstill_s", 0.5),
        disagree_rel=rd.number("vehicle.disagree_rel", 0.2),
        disagree_abs_mps=rd.number("vehicle.disagree_abs_mps", 1.5),
    )


# The section readers in the order they run, which is the order in which a file with several
# errors reports them (the first one found). A new section: one function, added here.
_SECTIONS: tuple[Callable[[_Reader, dict[str, Any]], None], ...] = (
    _bus, _dbc, _inputs, _imu_mounting, _trigger, _outputs, _estimator, _imu_spec, _estimator_model, _vehicle,
    _plain_settings,
)
