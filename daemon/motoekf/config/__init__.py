"""Configuration room: YAML file -> validated, immutable ``Config`` (and ``motoekf check-config``).

Sits above estimation (it takes the EKF presets from there) and below bus, which
decodes frames as a ``Config`` describes them.
"""

from ..exit_codes import EX_CONFIG
from .loader import (
    ATTITUDE_QUANTITIES,
    ATTITUDE_VALUES,
    DEFAULT_CONFIG,
    DEFAULT_DBC,
    IMU_INPUTS,
    REPO_ROOT,
    STATUS_SIGNALS,
    WHEELS,
    Config,
    ConfigError,
    SignalRef,
    WheelInput,
    angle_factor,
    default_attitude_signals,
    load_config,
    misalignment_angles,
    misalignment_matrix,
)

__all__ = [
    "ATTITUDE_QUANTITIES",
    "ATTITUDE_VALUES",
    "DEFAULT_CONFIG",
    "DEFAULT_DBC",
    "EX_CONFIG",
    "IMU_INPUTS",
    "REPO_ROOT",
    "WHEELS",
    "Config",
    "ConfigError",
    "STATUS_SIGNALS",
    "SignalRef",
    "WheelInput",
    "angle_factor",
    "default_attitude_signals",
    "load_config",
    "misalignment_angles",
    "misalignment_matrix",
]
