"""Configuration room: YAML file -> validated, immutable ``Config`` (and ``motoekf check-config``).

Sits above estimation (it takes the EKF presets from there) and below bus, which
decodes frames as a ``Config`` describes them.
"""

from .loader import (
    DEFAULT_CONFIG,
    DEFAULT_DBC,
    EX_CONFIG,
    IMU_INPUTS,
    REPO_ROOT,
    WHEELS,
    Config,
    ConfigError,
    SignalRef,
    WheelInput,
    load_config,
    misalignment_angles,
    misalignment_matrix,
)

__all__ = [
    "DEFAULT_CONFIG",
    "DEFAULT_DBC",
    "EX_CONFIG",
    "IMU_INPUTS",
    "REPO_ROOT",
    "WHEELS",
    "Config",
    "ConfigError",
    "SignalRef",
    "WheelInput",
    "load_config",
    "misalignment_angles",
    "misalignment_matrix",
]
