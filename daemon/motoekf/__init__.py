"""motoekf: roll and pitch of a motorcycle from IMU and wheel speed, on CAN.

Frames and signs (paper, docs/errata.md): body x forward, y left, z up; Euler ZXY;
roll positive with the right side down, pitch positive nose down. All estimator
code works in SI units (rad, rad/s, m/s, m/s^2).

The package is in rooms along the data flow; a room imports only lower rooms
(tests/test_layering.py checks it):

    exit_codes < estimation < config < bus < pipeline < service, offline < sim < cli

- ``exit_codes``: the sysexits.h codes every command exits with (imports nothing).
- ``estimation``: the paper's EKF, its bank, wheel speed, gyro bias, frequency
  separation, the result type; pure, SI units, no I/O.
- ``config``: YAML file -> validated ``Config`` (EKF presets from estimation).
- ``bus``: frames in (decoder, sample assembler), our frames out, log files.
- ``attitude_pipeline`` (the pipeline): frame -> sample -> EKF + baseline -> result;
  ``attitude_pipeline_step``: its step as plain functions on state vectors (the
  live pipeline runs them as Python, replay's kernel compiles them).
- ``service``: the live service; ``offline``: replay, accuracy, tuning (peers:
  neither imports the other).
- ``sim``: ride simulator and demo; ``cli``: the table of subcommands.

The main names are importable from here (``from motoekf import AttitudeEKF``);
they load on first use, so ``import motoekf`` itself stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module it lives in (relative to this package)
_EXPORTS = {
    "AttitudeEKF": ".estimation.attitude_ekf",
    "EkfParams": ".estimation.attitude_ekf",
    "PRESETS": ".estimation.attitude_ekf",
    "STANDARD_GRAVITY": ".estimation.attitude_ekf",
    "AttitudeEKFBank": ".offline.attitude_ekf_bank",
    "AttitudeResult": ".estimation.attitude_result",
    "STATUS_BITS": ".estimation.attitude_result",
    "FrequencySeparationRoll": ".estimation.frequency_separation",
    "StandstillGyroBias": ".estimation.gyro_bias",
    "EncoderWheel": ".estimation.wheel_speed",
    "SpeedEstimate": ".estimation.wheel_speed",
    "SpeedSignalWheel": ".estimation.wheel_speed",
    "VehicleSpeed": ".estimation.wheel_speed",
    "Config": ".config",
    "ConfigError": ".config",
    "DEFAULT_CONFIG": ".config",
    "load_config": ".config",
    "AttitudeFrameEncoder": ".bus.attitude_frames",
    "DiagnosticsFrameEncoder": ".bus.attitude_frames",
    "read_log": ".bus.can_log",
    "FrameDecoder": ".bus.frame_decoder",
    "SampleAssembler": ".bus.sample_assembler",
    "AttitudePipeline": ".attitude_pipeline",
    "AttitudeService": ".service.live_service",
    "compare_with_truth": ".offline.replay",
    "run_frames": ".offline.replay",
    "write_results": ".offline.replay",
    "tune": ".offline.tuning",
    "simulate": ".sim.ride_simulator",
    "write_candump": ".sim.ride_simulator",
    "write_truth_csv": ".sim.ride_simulator",
}

__all__ = ["__version__", *_EXPORTS]  # noqa: PLE0604 - the lazy exports' names (strings)


def __getattr__(name: str) -> Any:
    """Load a public name from its room on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
