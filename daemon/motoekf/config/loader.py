"""Configuration: YAML file -> validated, immutable settings.

Every error names the file, the key and the reason (ConfigError). Paths inside a
config file are relative to the file. Units of input signals come from the DBC's
unit strings; an unknown unit needs an explicit ``scale`` (to SI).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import yaml

from ..estimation.attitude_bias_ekf import BiasEkfParams
from ..estimation.attitude_ekf import PRESETS, STANDARD_GRAVITY, EkfParams
from ..estimation.frequency_separation import DEFAULT_CROSSOVER_HZ
from .e2e_settings import E2eSettings, read_e2e

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_CONFIG = REPO_ROOT / "config" / "motoekf.yaml"
DEFAULT_DBC = REPO_ROOT / "dbc" / "motoekf.dbc"
EX_CONFIG = 78  # sysexits.h: configuration error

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


@dataclass(frozen=True)
class Config:
    path: Path
    interface: str
    channel: str
    bus_options: dict[str, Any]
    dbc_path: Path
    db: Any = field(repr=False, compare=False)
    imu: dict[str, SignalRef]  # keys IMU_INPUTS, sensor axes
    imu_matrix: tuple[tuple[float, float, float], ...]  # body = imu_matrix @ sensor (rows: body x, y, z)
    wheels: dict[str, WheelInput | None]
    trigger: str
    trigger_id: int
    stale_imu_s: float
    stale_wheel_s: float
    attitude_message: str
    diagnostics_messages: tuple[str, ...]  # each sent every diagnostics_period_s
    diagnostics_period_s: float
    ekf: EkfParams
    model: str  # the estimator that drives the outputs: "extended" (default) or "paper"
    bias_ekf: BiasEkfParams
    max_valid_std: float  # rad: a larger roll or pitch standard deviation is not valid
    lean_rate_term: bool  # dV/dt at lean includes V d(k)/dt of the lean-dependent rolling radius
    gravity: float
    gyro_bias_at_standstill: bool
    gyro_bias_min_s: float
    initial_gyro_bias: tuple[float, float, float]  # rad/s, body axes
    settle_s: float  # 'converging' (not valid) this long after each (re)initialisation
    baseline_crossover_hz: float
    speed_source: str
    standstill_s: float
    disagree_rel: float
    disagree_abs_mps: float
    e2e: dict[str, E2eSettings] = field(default_factory=dict)  # input message name -> its E2E checks
    imu_misalignment: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad, roll pitch yaw (in imu_matrix)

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
        self.used: set[str] = set()

    def fail(self, key: str, reason: str) -> ConfigError:
        return ConfigError(self.path, key, reason)

    def get(self, key: str, default: Any = ..., kind: type | tuple[type, ...] | None = None) -> Any:
        node: Any = self.data
        parts = key.split(".")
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
            raise self.fail(key, f"must be {_kind_name(kind)}, got {node!r}")
        return node

    def number(self, key: str, default: float, positive: bool = True, allow_zero: bool = False,
               lo: float | None = None, hi: float | None = None) -> float:
        value = self.get(key, default)
        if isinstance(value, str):  # YAML 1.1 reads 1e-6 (no dot) as a string; take it as the number meant
            try:
                value = float(value)
            except ValueError:
                raise self.fail(key, f"must be a finite number, got {value!r}") from None
        try:
            ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            ok = False
        if not ok:
            raise self.fail(key, f"must be a finite number, got {str(value)[:40]!r}")
        if positive and (value < 0 or (value == 0 and not allow_zero)):
            raise self.fail(key, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.fail(key, f"must lie in [{lo:g}, {hi:g}], got {value!r}")
        return float(value)


def _kind_name(kind: Any) -> str:
    names = {str: "a string", dict: "a mapping", int: "an integer", float: "a number", list: "a list"}
    if isinstance(kind, tuple):
        return " or ".join(names.get(k, k.__name__) for k in kind)
    return names.get(kind, getattr(kind, "__name__", str(kind)))


_KNOWN_TOP = {
    "bus", "dbc", "inputs", "imu_mounting", "imu_misalignment_deg", "trigger", "stale_after_s", "outputs", "estimator",
    "baseline", "vehicle",
}


def load_config(path: str | Path) -> Config:
    """Read and validate a config file (and its DBC). Raises ConfigError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not UTF-8 text (byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(path, "", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", "must be a YAML mapping at the top level")
    for key in data:
        if key not in _KNOWN_TOP:
            raise ConfigError(path, str(key), f"unknown key (known: {', '.join(sorted(_KNOWN_TOP))})")
    reader = _Reader(path, data)
    config = _build(reader)
    _refuse_unknown_keys(reader)
    return config


def _refuse_unknown_keys(rd: _Reader) -> None:
    """Every leaf key under the sections must have been read: a typo is an error, not a default."""

    def walk(node: Any, prefix: str) -> None:
        if prefix in rd.used:
            return
        if not isinstance(node, dict):
            raise rd.fail(prefix, "unknown key")
        for key, value in node.items():
            walk(value, f"{prefix}.{key}")

    for section in ("bus", "imu_mounting", "imu_misalignment_deg", "stale_after_s", "outputs", "estimator",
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
    return Config(**fields)


def _bus(rd: _Reader, f: dict[str, Any]) -> None:
    """bus.interface, bus.channel, bus.options (python-can)."""
    interface = rd.get("bus.interface", "socketcan", str)
    if interface not in can.VALID_INTERFACES:
        raise rd.fail("bus.interface", f"unknown python-can interface {interface!r} (known: "
                      + ", ".join(sorted(can.VALID_INTERFACES)) + ")")
    channel = rd.get("bus.channel", "can0", (str, int))
    bus_options = rd.get("bus.options", {}, dict)
    for key in bus_options:
        if not isinstance(key, str) or not key.isidentifier():
            raise rd.fail("bus.options", f"option names must be identifiers, got {key!r}")
        if key in ("interface", "bustype", "channel", "can_filters", "ignore_config", "config_context"):
            raise rd.fail(f"bus.options.{key}", "is set by motoekf itself (use bus.interface / bus.channel)")
    f.update(interface=interface, channel=str(channel), bus_options=bus_options)


def _dbc(rd: _Reader, f: dict[str, Any]) -> None:
    """dbc: the DBC file (relative to the config file), loaded strictly."""
    dbc_value = rd.get("dbc", str(DEFAULT_DBC), str)
    dbc_path = (Path(dbc_value) if Path(dbc_value).is_absolute() else (rd.path.parent / dbc_value)).resolve()
    try:
        db = cantools.database.load_file(str(dbc_path), strict=True)
    except FileNotFoundError:
        raise rd.fail("dbc", f"file not found: {dbc_path}") from None
    except Exception as exc:  # cantools raises several kinds on a bad file
        raise rd.fail("dbc", f"cannot load {dbc_path}: {exc}") from None
    f.update(dbc_path=dbc_path, db=db)


def _signal(rd: _Reader, f: dict[str, Any], key: str, kind: str, node: Any) -> SignalRef:
    """One input signal ('MESSAGE.SIGNAL' or {signal, scale}) of the DBC; its factor to SI from its unit."""
    db, dbc_path = f["db"], f["dbc_path"]
    scale = None
    if isinstance(node, dict):
        unknown = set(node) - {"signal", "scale"}
        if unknown:
            raise rd.fail(key, f"unknown key {sorted(unknown)[0]!r} (known: signal, scale)")
        scale = node.get("scale")
        node = node.get("signal")
        skey = f"{key}.signal"
    else:
        skey = key
    if not isinstance(node, str) or "." not in node:
        raise rd.fail(skey, f"must be 'MESSAGE.SIGNAL', got {node!r}")
    msg_name, sig_name = node.split(".", 1)
    try:
        message = db.get_message_by_name(msg_name)
    except KeyError:
        raise rd.fail(skey, f"message {msg_name!r} is not in {dbc_path.name}") from None
    try:
        sig = message.get_signal_by_name(sig_name)
    except KeyError:
        raise rd.fail(skey, f"message {msg_name} has no signal {sig_name!r}") from None
    if scale is not None:
        try:
            bad = isinstance(scale, bool) or not isinstance(scale, int | float) or not math.isfinite(scale) \
                or scale == 0
        except OverflowError:
            bad = True
        if bad:
            raise rd.fail(f"{key}.scale", f"must be a non-zero finite number, got {str(scale)[:40]!r}")
        factor = float(scale)
    else:
        unit = (sig.unit or "").strip().lower().replace(" ", "")
        table = _UNITS[kind]
        if unit not in table:
            raise rd.fail(
                skey,
                f"unit {sig.unit!r} of {node} is not {_KIND_WORDS[kind]}; "
                f"give an explicit 'scale' (factor to SI)",
            )
        factor = table[unit]
    return SignalRef(msg_name, sig_name, message.frame_id, factor)


def _inputs(rd: _Reader, f: dict[str, Any]) -> None:
    """inputs: the six IMU signals and the wheels (with their vehicle.<wheel> geometry)."""
    inputs = rd.get("inputs", kind=dict)
    imu = {}
    for name in IMU_INPUTS:
        if name not in inputs:
            raise rd.fail(f"inputs.{name}", "is required")
        imu[name] = _signal(rd, f, f"inputs.{name}", "rate" if name.startswith("gyro") else "accel", inputs[name])
    wheels = {wheel: _wheel(rd, f, wheel, inputs.get(f"{wheel}_wheel")) for wheel in WHEELS}
    if wheels["front"] is None and wheels["rear"] is None:
        raise rd.fail("inputs", "needs front_wheel or rear_wheel (or both)")
    for key in inputs:
        if key not in IMU_INPUTS and key not in ("front_wheel", "rear_wheel", "e2e"):
            raise rd.fail(f"inputs.{key}", "unknown input (known: " + ", ".join(IMU_INPUTS)
                          + ", front_wheel, rear_wheel, e2e)")
    f.update(imu=imu, wheels=wheels)
    f["e2e"] = read_e2e(rd, f["db"], _input_messages(f), inputs.get("e2e"))


def _wheel(rd: _Reader, f: dict[str, Any], wheel: str, node: Any) -> WheelInput | None:
    """One wheel: vehicle.<wheel> geometry, then inputs.<wheel>_wheel (None when not given)."""
    key = f"inputs.{wheel}_wheel"
    teeth = rd.get(f"vehicle.{wheel}.teeth", 48, int)
    if not 1 <= teeth <= 1000:
        raise rd.fail(f"vehicle.{wheel}.teeth", f"must lie in [1, 1000], got {str(teeth)[:40]}")
    radius = rd.number(f"vehicle.{wheel}.radius_m", 0.30 if wheel == "front" else 0.31)
    crown = rd.number(f"vehicle.{wheel}.crown_radius_m", 0.06 if wheel == "front" else 0.08, allow_zero=True)
    if crown >= radius:
        raise rd.fail(f"vehicle.{wheel}.crown_radius_m", f"must be smaller than radius_m ({radius})")
    if node is None:
        return None
    if not isinstance(node, dict):
        raise rd.fail(key, "must be a mapping with tooth_count and edge_time, or speed")
    unknown = set(node) - {"tooth_count", "edge_time", "speed"}
    if unknown:
        raise rd.fail(key, f"unknown key {sorted(unknown)[0]!r} (known: tooth_count, edge_time, speed)")
    if "speed" in node:
        if "tooth_count" in node or "edge_time" in node:
            raise rd.fail(key, "give either speed or tooth_count + edge_time, not both")
        return WheelInput(None, None, _signal(rd, f, f"{key}.speed", "speed", node["speed"]), teeth, radius, crown)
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
            raise rd.fail(f"imu_mounting.{body}", f"must be one of +x -x +y -y +z -z, got {spec!r}")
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
    mis = [math.radians(rd.number(f"imu_misalignment_deg.{k}", 0.0, positive=False)) for k in ("roll", "pitch",
                                                                                               "yaw")]
    for key, value in zip(("roll", "pitch", "yaw"), mis, strict=True):
        if abs(value) > math.radians(30.0):
            raise rd.fail(f"imu_misalignment_deg.{key}", "must be within +-30 deg (use imu_mounting for the axes)")
    matrix = misalignment_matrix(*mis) @ perm
    f["imu_matrix"] = tuple(tuple(float(v) for v in row) for row in matrix)
    f["imu_misalignment"] = (mis[0], mis[1], mis[2])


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
        raise rd.fail("trigger", f"message {trigger!r} is not in {f['dbc_path'].name}") from None
    input_messages = _input_messages(f)
    if trigger not in input_messages:
        raise rd.fail("trigger", f"must be one of the input messages ({', '.join(sorted(input_messages))}), "
                      f"got {trigger!r}")
    f.update(trigger=trigger, trigger_id=trigger_id)


DEFAULT_DIAGNOSTICS = ("MOTOEKF_DIAG", "MOTOEKF_INPUT_CHECKS", "MOTOEKF_BUS_CHECKS")


def _outputs(rd: _Reader, f: dict[str, Any]) -> None:
    """outputs.attitude (one message with the attitude signals), outputs.diagnostics (a message name
    or a list of them, default DEFAULT_DIAGNOSTICS less those the DBC lacks): our output messages."""
    input_messages = _input_messages(f)
    db, dbc_name = f["db"], f["dbc_path"].name

    def output(key: str, name: Any) -> str:
        if not isinstance(name, str):
            raise rd.fail(key, f"must be a message name, got {name!r}"[:200])
        try:
            db.get_message_by_name(name)
        except KeyError:
            raise rd.fail(key, f"message {name!r} is not in {dbc_name}") from None
        if name in input_messages:
            raise rd.fail(key, f"{name} is an input message")
        return name

    attitude = output("outputs.attitude", rd.get("outputs.attitude", "MOTOEKF_ATTITUDE", str))
    missing = {"Roll", "Pitch", "RollStd", "PitchStd"} - {s.name for s in db.get_message_by_name(attitude).signals}
    if missing:
        raise rd.fail("outputs.attitude", f"{attitude} lacks the signal(s) {', '.join(sorted(missing))}")
    names = {m.name for m in db.messages}
    value = rd.get("outputs.diagnostics", [n for n in DEFAULT_DIAGNOSTICS if n in names], (str, list))
    diagnostics = [value] if isinstance(value, str) else value
    for i, name in enumerate(diagnostics):
        output(f"outputs.diagnostics[{i}]" if isinstance(value, list) else "outputs.diagnostics", name)
        if name == attitude or name in diagnostics[:i]:
            raise rd.fail("outputs.diagnostics", f"{name} is listed twice (or is the attitude message)")
    f.update(attitude_message=attitude, diagnostics_messages=tuple(diagnostics))


def _estimator(rd: _Reader, f: dict[str, Any]) -> None:
    """estimator: preset, q, r, Kq, Kr, initial state and limits -> EkfParams; initial gyro bias (deg/s)."""
    preset = rd.get("estimator.preset", "experimental", str)
    if preset not in PRESETS:
        raise rd.fail("estimator.preset", f"unknown preset {preset!r} (known: {', '.join(sorted(PRESETS))})")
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
        raise rd.fail("estimator.initial_gyro_bias_dps", f"must be three numbers [x, y, z] (deg/s), got {bias!r}"[:200])
    f["initial_gyro_bias"] = tuple(math.radians(b) for b in bias)


MODELS = ("extended", "paper")


def _estimator_model(rd: _Reader, f: dict[str, Any]) -> None:
    """estimator.model and estimator.extended: the default filter (attitude_bias_ekf) and its noise levels."""
    model = rd.get("estimator.model", "extended", str)
    if model not in MODELS:
        raise rd.fail("estimator.model", f"must be one of {', '.join(MODELS)}, got {model!r}"[:200])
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
            raise rd.fail(key, f"must be three numbers in [{lo:g}, {hi:g}], got {value!r}"[:200])
        return tuple(float(v) for v in value)  # type: ignore[return-value]

    f["bias_ekf"] = BiasEkfParams(
        gyro_noise=deg(rd.number(ext + "gyro_noise_dps_per_rt_s", math.degrees(d.gyro_noise), lo=1e-4, hi=10.0)),
        roll_bias_walk=deg(rd.number(ext + "roll_bias_walk_dps_per_rt_s", math.degrees(d.roll_bias_walk),
                                     lo=1e-6, hi=10.0)),
        bias_walk=deg(rd.number(ext + "bias_walk_dps_per_rt_s", math.degrees(d.bias_walk), lo=1e-6, hi=10.0)),
        bias_open_walk=deg(rd.number(ext + "bias_open_walk_dps_per_rt_s", math.degrees(d.bias_open_walk),
                                     lo=1e-6, hi=10.0)),
        accel_noise=triple(ext + "accel_noise_mps2", d.accel_noise, 0.01, 50.0),
        accel_bias_std=rd.number(ext + "accel_bias_std_mps2", d.accel_bias_std, allow_zero=True, hi=5.0),
        output_lead_s=rd.number(ext + "imu_delay_s", d.output_lead_s, allow_zero=True, hi=0.2),
        imu_position_m=triple("vehicle.imu_position_m", d.imu_position_m, -3.0, 3.0),
        gate_sigma=rd.number(ext + "gate_sigma", d.gate_sigma, lo=2.0, hi=100.0),
        max_gap_s=rd.number("estimator.max_gap_s", 0.1, lo=1e-4, hi=3600.0),
        max_abs_roll=deg(rd.number("estimator.max_abs_roll_deg", 80.0, lo=1.0, hi=89.0)),
    )
    f["max_valid_std"] = deg(rd.number(ext + "max_valid_std_deg", 2.0, lo=0.1, hi=30.0))
    f["lean_rate_term"] = rd.get("estimator.lean_rate_term", True, bool)


def _vehicle(rd: _Reader, f: dict[str, Any]) -> None:
    """vehicle.speed_source: the wheel that drives V (the other is the fallback)."""
    speed_source = rd.get("vehicle.speed_source", "front", str)
    if speed_source not in WHEELS:
        raise rd.fail("vehicle.speed_source", f"must be front or rear, got {speed_source!r}")
    f["speed_source"] = speed_source


def _plain_settings(rd: _Reader, f: dict[str, Any]) -> None:
    """Plain numbers and flags with defaults, of several sections (read last, in this order)."""
    f.update(
        stale_imu_s=rd.number("stale_after_s.imu", 0.05),
        stale_wheel_s=rd.number("stale_after_s.wheels", 0.10),
        diagnostics_period_s=rd.number("outputs.diagnostics_period_s", 1.0),
        gravity=rd.number("estimator.gravity_mps2", STANDARD_GRAVITY),
        gyro_bias_at_standstill=rd.get("estimator.gyro_bias_at_standstill", True, bool),
        gyro_bias_min_s=rd.number("estimator.gyro_bias_min_s", 0.5),
        settle_s=rd.number("estimator.settle_s", 3.0, allow_zero=True),
        baseline_crossover_hz=rd.number("baseline.crossover_hz", DEFAULT_CROSSOVER_HZ),
        standstill_s=rd.number("vehicle.standstill_s", 0.5),
        disagree_rel=rd.number("vehicle.disagree_rel", 0.2),
        disagree_abs_mps=rd.number("vehicle.disagree_abs_mps", 1.5),
    )


# The section readers in the order they run, which is the order in which a file with several
# errors reports them (the first one found). A new section: one function, added here.
_SECTIONS: tuple[Callable[[_Reader, dict[str, Any]], None], ...] = (
    _bus, _dbc, _inputs, _imu_mounting, _trigger, _outputs, _estimator, _estimator_model, _vehicle,
    _plain_settings,
)
