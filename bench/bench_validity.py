"""Can the Valid bit be trusted on bikes that are not our simulator's default? (a report, not a test)

    python bench/bench_validity.py [--seeds 1,2,3] [--cases LIST] [--scenarios LIST] [--duration 90]
                                   [--jobs 2] [--markdown] [--keep DIR]

Every case (CASES) changes the simulated bike or sensors (``SimOptions`` fields), the estimator's
config against the bike (the IMU position, the wheel radii), or the IMU's mounting on the bike (a
sensor turned by a few degrees that the config does not know: the log is written by
``write_candump_for_config`` for a config with that ``imu_misalignment_deg``, and replayed with the
default config). Each case runs every scenario for every seed: simulated (rides of ``--duration``
seconds, the faults ride 4/3 as long so its faults keep their room), replayed through the real
pipeline (``offline.replay.replay_log``, the default config plus the case's changes) and compared
with the truth by ``offline.replay.TruthComparison`` (the first 5 s left out).

Per case and scenario, over the seeds: the default filter's roll and pitch RMSE (mean), % of samples
valid (mean), seconds flagged valid while |roll error| > 5 deg and while |pitch error| > 5 deg (sum
over the seeds: must be 0), the largest |roll| and |pitch| error while valid (max), and the paper's EKF's
roll and pitch RMSE and largest |roll error| (the paper's EKF has no Valid bit of its own when the
default filter drives the outputs). A line per failing ride (case, scenario, seed) follows the table.
Takes about a second and a half of CPU per ride and scenario.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import io
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bench_accuracy import format_table as accuracy_table  # the same table layout (bench/ is on sys.path)
from bench_accuracy import parse_names
from motoekf.attitude_pipeline import CONVERGING, DEGRADED, IMU_STALE, INPUT_REJECTED, SPEED_STALE
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline.replay import replay_log
from motoekf.sim.ride_simulator import SCENARIOS, simulate, write_candump, write_candump_for_config, write_truth_csv

SKIP_S = 5.0


@dataclass(frozen=True)
class Case:
    name: str
    what: str
    sim: dict[str, Any] = field(default_factory=dict)  # SimOptions fields
    config: dict[str, Any] = field(default_factory=dict)  # YAML overrides of the default config (merged)
    mount_deg: tuple[float, float, float] | None = None  # the sensor turned on the bike (roll, pitch, yaw)
    held_out: bool = False  # never looked at while choosing a default (HELD_OUT_CASES)


_CFG_RADIUS = {"front": 0.30, "rear": 0.31}  # the default config's (and the simulator's) radii


def _radii(scale: float) -> dict[str, Any]:
    return {"vehicle": {w: {"radius_m": round(r * scale, 5)} for w, r in _CFG_RADIUS.items()}}


CASES: tuple[Case, ...] = (
    Case("nominal", "the simulator's defaults"),
    # sensors
    Case("gyro_bad", "gyro noise 1 deg/s, bias 1-2 deg/s", {"gyro_noise_dps": 1.0, "gyro_bias_dps": (1.0, 2.0)}),
    Case("accel_noisy", "accel noise 0.5 m/s^2, vibration 6 m/s^2",
         {"accel_noise": 0.5, "vibration_accel": 6.0}),
    Case("accel_bias", "accel bias 0.2-0.3 m/s^2 (about 1.5 deg of roll)", {"accel_bias": (0.2, 0.3)}),
    Case("lowpass_4hz", "the ECU's low-pass at 4 Hz (config delay for 7 Hz)", {"lowpass_hz": 4.0}),
    Case("no_lowpass", "no low-pass in the ECU (config delay for 7 Hz)", {"lowpass": False}),
    # the bike
    Case("imu_high", "IMU 1.05 m up (config: 0.7)", {"imu_pos": (0.20, 0.0, 1.05)}),
    Case("imu_low_fwd", "IMU 0.5 m ahead, 0.55 m up", {"imu_pos": (0.50, 0.0, 0.55)}),
    Case("sideslip_x3", "sideslip 0.009 rad per m/s^2 (default 0.003)", {"sideslip_per_alat": 0.009}),
    Case("pitchy", "suspension pitch 1.2 deg per m/s^2, heave 2 cm",
         {"pitch_per_accel": math.radians(1.2), "heave_m": 0.02}),
    Case("low_wide", "CoG 0.45 m, tyre section 0.10 m", {"cog_h": 0.45, "tyre_t": 0.10}),
    Case("lean_slow", "roll lag 1 Hz", {"lean_hz": 1.0}),
    Case("lean_fast", "roll lag 3.5 Hz, damping 0.5", {"lean_hz": 3.5, "lean_zeta": 0.5}),
    Case("slip", "tyre slip x2.5, front lock 10 %",
         {"rear_slip_accel": 0.015, "rear_slip_brake": 0.003, "front_slip_brake": 0.003, "front_lock_slip": 0.10}),
    Case("tyres_big", "rolling radii +3 % (config not told)", {"front_radius": 0.309, "rear_radius": 0.3193}),
    # the config against the bike
    Case("cfg_imu_z+0.25", "config IMU height 0.95 m (bike 0.8)", config={"vehicle": {"imu_position_m": [0, 0, 0.95]}}),
    Case("cfg_imu_z-0.25", "config IMU height 0.45 m", config={"vehicle": {"imu_position_m": [0, 0, 0.45]}}),
    Case("cfg_imu_x+0.3", "config IMU 0.3 m forward", config={"vehicle": {"imu_position_m": [0.3, 0, 0.7]}}),
    Case("cfg_radius+3%", "config wheel radii 3 % too large", config=_radii(1.03)),
    Case("cfg_radius-3%", "config wheel radii 3 % too small", config=_radii(0.97)),
    # the sensor's mounting against the config
    Case("mount_roll2", "IMU turned 2 deg in roll", mount_deg=(2.0, 0.0, 0.0)),
    Case("mount_pitch3", "IMU turned 3 deg in pitch", mount_deg=(0.0, 3.0, 0.0)),
    Case("mount_yaw3", "IMU turned 3 deg in yaw", mount_deg=(0.0, 0.0, 3.0)),
    Case("mount_rpy", "IMU turned 1.5/-2/2 deg roll/pitch/yaw", mount_deg=(1.5, -2.0, 2.0)),
    Case("combo", "gyro bias 1-2, accel bias 0.15-0.25, IMU 1 m up, sideslip x2, radii -2.5 %, yaw 2 deg",
         {"gyro_bias_dps": (1.0, 2.0), "accel_bias": (0.15, 0.25), "imu_pos": (0.2, 0.0, 1.0),
          "sideslip_per_alat": 0.006}, _radii(0.975), (0.0, 0.0, 2.0)),
)
# The tuning set's own sensor cases (the default bike): the held-out set has other bikes and seeds
_AUTOMOTIVE_TUNING = {"gyro_scale_error": 0.01, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.5,
                      "accel_misalignment_deg": 0.5, "gyro_bias_walk_dps": 0.003}
CASES = CASES + (
    Case("automotive", "scale factor 1 %, cross-axis 0.5 deg, bias walk 0.003 deg/s/sqrt(s)", _AUTOMOTIVE_TUNING),
    Case("yaw_drift", "automotive IMU, yaw-rate bias 0 -> 1.5 deg/s from 20 to 80 s",
         {**_AUTOMOTIVE_TUNING, "gyro_bias_ramp_dps": (0.0, 0.0, 1.5), "gyro_bias_ramp_s": (20.0, 80.0)}),
    Case("roll_drift", "automotive IMU, roll- and pitch-rate bias 0 -> -1 / 0.8 deg/s from 20 to 80 s",
         {**_AUTOMOTIVE_TUNING, "gyro_bias_ramp_dps": (-1.0, 0.8, 0.0), "gyro_bias_ramp_s": (20.0, 80.0)}),
    # where production IMUs sit: near the centre of mass, about half the wheelbase ahead of the rear contact
    # (added 2026-12-22: the cases above have the IMU 0.2 m ahead at most, except imu_low_fwd)
    Case("imu_mid", "IMU near the CoG: 0.6 m ahead, 0.65 m up, automotive IMU",
         {**_AUTOMOTIVE_TUNING, "imu_pos": (0.60, 0.0, 0.65)}),
    Case("imu_fwd_high", "IMU 0.8 m ahead, 0.95 m up, automotive IMU",
         {**_AUTOMOTIVE_TUNING, "imu_pos": (0.80, 0.0, 0.95)}),
)

# The held-out set: bikes, sensors and seeds that chose nothing. Every default was chosen on CASES with
# the tuning seeds; these are only reported (README quotes them). An automotive IMU (simulate --imu
# automotive: 1 % scale factor, 0.5 deg cross-axis, bias walk, quantisation) on other bikes than the
# simulator's default, at 50, 100 and 200 Hz.
_AUTOMOTIVE = {"gyro_scale_error": 0.01, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.5,
               "accel_misalignment_deg": 0.5, "gyro_bias_walk_dps": 0.003, "accel_lsb": 0.01, "gyro_lsb_dps": 0.01}
_SPORT = {"imu_pos": (0.35, 0.0, 0.85), "cog_h": 0.58, "wheelbase": 1.40, "front_radius": 0.305,
          "rear_radius": 0.315, "front_tyre_t": 0.055, "rear_tyre_t": 0.09, "tyre_t": 0.085}
_TOURER = {"imu_pos": (0.05, 0.0, 0.95), "cog_h": 0.70, "wheelbase": 1.55, "lean_hz": 1.4, "heave_m": 0.012,
           "pitch_per_accel": math.radians(0.7), "sideslip_per_alat": 0.004}
HELD_OUT_CASES: tuple[Case, ...] = (
    Case("ho_sport", "sport bike (IMU 0.35 m ahead, 0.85 m up; other tyres), automotive IMU", {**_AUTOMOTIVE, **_SPORT},
         held_out=True),
    Case("ho_sport_measured", "the same, config told the IMU position and radii",
         {**_AUTOMOTIVE, **_SPORT},
         {"vehicle": {"imu_position_m": [0.35, 0.0, 0.85], "front": {"radius_m": 0.305, "crown_radius_m": 0.055},
                      "rear": {"radius_m": 0.315, "crown_radius_m": 0.09}}}, held_out=True),
    Case("ho_tourer", "tourer (IMU 0.95 m up, long wheelbase, slow roll), automotive IMU, vibration 4 m/s^2",
         {**_AUTOMOTIVE, **_TOURER, "vibration_accel": 4.0}, held_out=True),
    Case("ho_yaw_drift", "sport bike, yaw-rate bias drifting 0 -> 1.5 deg/s over 60 s",
         {**_AUTOMOTIVE, **_SPORT, "gyro_bias_ramp_dps": (0.0, 0.0, 1.5), "gyro_bias_ramp_s": (10.0, 70.0)},
         held_out=True),
    Case("ho_sport_50hz", "sport bike, automotive IMU, 50 Hz", {**_AUTOMOTIVE, **_SPORT, "fs_out": 50.0},
         held_out=True),
    Case("ho_sport_200hz", "sport bike, automotive IMU, 200 Hz", {**_AUTOMOTIVE, **_SPORT, "fs_out": 200.0},
         held_out=True),
)
# A second held-out set, fixed on 2026-12-21 before any default of that day was chosen (the first one had
# been looked at while choosing the previous defaults): other bikes, a worse IMU, other seeds. Report only.
_WORSE_IMU = {"gyro_scale_error": 0.015, "accel_scale_error": 0.015, "gyro_misalignment_deg": 0.8,
              "accel_misalignment_deg": 0.8, "gyro_bias_walk_dps": 0.004, "accel_lsb": 0.02, "gyro_lsb_dps": 0.02,
              "vibration_accel": 3.5, "vibration_gyro_dps": 1.0, "gyro_bias_dps": (0.3, 0.8)}
_NAKED = {"imu_pos": (0.65, 0.0, 0.75), "cog_h": 0.56, "wheelbase": 1.44, "lean_hz": 2.6, "lean_zeta": 0.65,
          "front_radius": 0.298, "rear_radius": 0.318, "front_tyre_t": 0.058, "rear_tyre_t": 0.095, "tyre_t": 0.085}
_ADVENTURE = {"imu_pos": (0.75, 0.0, 1.0), "cog_h": 0.72, "wheelbase": 1.58, "lean_hz": 1.6, "heave_m": 0.018,
              "pitch_per_accel": math.radians(1.0), "sideslip_per_alat": 0.005, "front_radius": 0.32,
              "rear_radius": 0.33, "front_tyre_t": 0.065, "rear_tyre_t": 0.09, "tyre_t": 0.08}
FRESH_CASES: tuple[Case, ...] = (
    Case("h2_naked", "naked bike (IMU 0.65 m ahead of the rear contact, 0.75 m up), worse IMU (1.5 %, 0.8 deg, "
         "3.5 m/s^2 vibration)",
         {**_WORSE_IMU, **_NAKED}, held_out=True),
    Case("h2_naked_lp5", "the same with the ECU's low-pass at 5 Hz (config: 7 Hz)",
         {**_WORSE_IMU, **_NAKED, "lowpass_hz": 5.0}, held_out=True),
    Case("h2_naked_drift", "the same, yaw-rate bias 0 -> 1.5 deg/s and roll-rate 0 -> -0.8 deg/s over 60 s",
         {**_WORSE_IMU, **_NAKED, "gyro_bias_ramp_dps": (-0.8, 0.0, 1.5), "gyro_bias_ramp_s": (5.0, 65.0)},
         held_out=True),
    Case("h2_adventure", "adventure bike (IMU 0.75 m ahead, 1.0 m up, tyres 6.5 % larger, soft), config not told",
         {**_WORSE_IMU, **_ADVENTURE}, held_out=True),
    Case("h2_adventure_measured", "the same, config told the IMU position and the radii",
         {**_WORSE_IMU, **_ADVENTURE},
         {"vehicle": {"imu_position_m": [0.75, 0.0, 1.0], "front": {"radius_m": 0.32, "crown_radius_m": 0.065},
                      "rear": {"radius_m": 0.33, "crown_radius_m": 0.09}}}, held_out=True),
    Case("h2_naked_200hz", "naked bike, worse IMU, 200 Hz", {**_WORSE_IMU, **_NAKED, "fs_out": 200.0},
         held_out=True),
)
FRESH_SEEDS = (201, 202, 203)
# A third held-out set, fixed on 2026-12-21 (fourth session) before any default of that session was chosen (the
# fresh set above was run on the previous defaults and is now known): two more bikes, another IMU, other rates and
# seeds. Report only.
_THIRD_IMU = {"gyro_scale_error": 0.012, "accel_scale_error": 0.012, "gyro_misalignment_deg": 0.6,
              "accel_misalignment_deg": 0.6, "gyro_bias_walk_dps": 0.003, "accel_lsb": 0.01, "gyro_lsb_dps": 0.01,
              "vibration_accel": 2.5, "vibration_gyro_dps": 0.7, "gyro_bias_dps": (0.2, 0.6), "lowpass_hz": 10.0}
_SPORT_TOURER = {"imu_pos": (0.55, 0.0, 0.70), "cog_h": 0.62, "wheelbase": 1.50, "lean_hz": 1.9, "heave_m": 0.010,
                 "pitch_per_accel": math.radians(0.6), "sideslip_per_alat": 0.004, "front_radius": 0.305,
                 "rear_radius": 0.32, "front_tyre_t": 0.06, "rear_tyre_t": 0.09, "tyre_t": 0.08}
_SUPERMOTO = {"imu_pos": (0.45, 0.0, 0.90), "cog_h": 0.66, "wheelbase": 1.48, "lean_hz": 2.8, "lean_zeta": 0.6,
              "front_radius": 0.31, "rear_radius": 0.315, "front_tyre_t": 0.05, "rear_tyre_t": 0.075, "tyre_t": 0.065}
THIRD_CASES: tuple[Case, ...] = (
    Case("h3_tourer", "sport-tourer (IMU 0.55 m ahead of the rear contact, 0.7 m up), IMU 1.2 %, 0.6 deg, 10 Hz "
         "low-pass (config: 7 Hz)", {**_THIRD_IMU, **_SPORT_TOURER}, held_out=True),
    Case("h3_tourer_measured", "the same, config told the IMU position and the radii", {**_THIRD_IMU, **_SPORT_TOURER},
         {"vehicle": {"imu_position_m": [0.55, 0.0, 0.70], "front": {"radius_m": 0.305, "crown_radius_m": 0.06},
                      "rear": {"radius_m": 0.32, "crown_radius_m": 0.09}}}, held_out=True),
    Case("h3_tourer_drift", "the same, yaw-rate bias 0 -> -1.2 deg/s and pitch-rate 0 -> 0.6 deg/s over 50 s",
         {**_THIRD_IMU, **_SPORT_TOURER, "gyro_bias_ramp_dps": (0.0, 0.6, -1.2), "gyro_bias_ramp_s": (8.0, 58.0)},
         held_out=True),
    Case("h3_supermoto", "supermoto (IMU 0.45 m ahead, 0.9 m up, fast roll), the same IMU",
         {**_THIRD_IMU, **_SUPERMOTO}, held_out=True),
    Case("h3_supermoto_50hz", "supermoto, the same IMU, 50 Hz", {**_THIRD_IMU, **_SUPERMOTO, "fs_out": 50.0},
         held_out=True),
)
THIRD_SEEDS = (301, 302, 303)
# A fourth held-out set, fixed on 2026-12-21 (fifth session) before that session's candidate was measured on the
# tuning set (the third set above was run on the previous defaults and is now known): a superbike with wide tyres
# and a long-wheelbase classic, an IMU with more cross-axis error and bias walk, a 6 Hz low-pass the config does not
# know, a roll- and yaw-rate bias ramp, 200 Hz; seeds 401-403. Report only.
_FOURTH_IMU = {"gyro_scale_error": 0.008, "accel_scale_error": 0.01, "gyro_misalignment_deg": 0.7,
               "accel_misalignment_deg": 0.5, "gyro_bias_walk_dps": 0.005, "accel_lsb": 0.02, "gyro_lsb_dps": 0.02,
               "vibration_accel": 3.0, "vibration_gyro_dps": 0.8, "gyro_bias_dps": (0.4, 1.0), "lowpass_hz": 6.0}
_SUPERBIKE = {"imu_pos": (0.60, 0.0, 0.65), "cog_h": 0.60, "wheelbase": 1.41, "lean_hz": 3.0, "lean_zeta": 0.7,
              "sideslip_per_alat": 0.0045, "front_radius": 0.30, "rear_radius": 0.315, "front_tyre_t": 0.06,
              "rear_tyre_t": 0.10, "tyre_t": 0.09}
_CLASSIC = {"imu_pos": (0.30, 0.0, 0.60), "cog_h": 0.62, "wheelbase": 1.62, "lean_hz": 1.3, "heave_m": 0.015,
            "pitch_per_accel": math.radians(0.8), "front_radius": 0.33, "rear_radius": 0.33, "front_tyre_t": 0.07,
            "rear_tyre_t": 0.09, "tyre_t": 0.08}
FOURTH_CASES: tuple[Case, ...] = (
    Case("h4_superbike", "superbike (IMU 0.6 m ahead of the rear contact, 0.65 m up, 0.10 m rear tyre section), IMU "
         "0.8 %, 0.7 deg, 6 Hz low-pass (config: 7 Hz)", {**_FOURTH_IMU, **_SUPERBIKE}, held_out=True),
    Case("h4_superbike_measured", "the same, config told the IMU position and the radii", {**_FOURTH_IMU, **_SUPERBIKE},
         {"vehicle": {"imu_position_m": [0.60, 0.0, 0.65], "front": {"radius_m": 0.30, "crown_radius_m": 0.06},
                      "rear": {"radius_m": 0.315, "crown_radius_m": 0.10}}}, held_out=True),
    Case("h4_superbike_drift", "the same, yaw-rate bias 0 -> 1.5 deg/s and roll-rate 0 -> 0.5 deg/s over 60 s",
         {**_FOURTH_IMU, **_SUPERBIKE, "gyro_bias_ramp_dps": (0.5, 0.0, 1.5), "gyro_bias_ramp_s": (6.0, 66.0)},
         held_out=True),
    Case("h4_classic", "long-wheelbase classic (IMU 0.3 m ahead, 0.6 m up, 0.33 m wheels, slow roll), the same IMU",
         {**_FOURTH_IMU, **_CLASSIC}, held_out=True),
    Case("h4_classic_200hz", "the classic, the same IMU, 200 Hz", {**_FOURTH_IMU, **_CLASSIC, "fs_out": 200.0},
         held_out=True),
)
FOURTH_SEEDS = (401, 402, 403)
# A fifth held-out set, fixed on 2026-12-22 (fifth session) after the fourth was run and before any later candidate
# was measured: a middleweight sport bike on wheels 2-3 % larger than configured, and an adventure bike with the IMU
# high and far forward; an IMU with 1.1 % scale factor, 0.6 deg cross-axis error, 4 m/s^2 vibration and an 8 Hz
# low-pass (config: 7 Hz); a yaw-rate bias ramp; 50 Hz; seeds 501-503. Report only.
_FIFTH_IMU = {"gyro_scale_error": 0.011, "accel_scale_error": 0.011, "gyro_misalignment_deg": 0.6,
              "accel_misalignment_deg": 0.6, "gyro_bias_walk_dps": 0.004, "accel_lsb": 0.01, "gyro_lsb_dps": 0.01,
              "vibration_accel": 4.0, "vibration_gyro_dps": 0.6, "gyro_bias_dps": (0.3, 0.7), "lowpass_hz": 8.0}
_MIDDLEWEIGHT = {"imu_pos": (0.40, 0.0, 0.75), "cog_h": 0.58, "wheelbase": 1.43, "lean_hz": 2.4, "lean_zeta": 0.7,
                 "sideslip_per_alat": 0.0035, "front_radius": 0.306, "rear_radius": 0.319, "front_tyre_t": 0.06,
                 "rear_tyre_t": 0.085, "tyre_t": 0.08}
_ADVENTURE_HIGH = {"imu_pos": (0.85, 0.0, 1.05), "cog_h": 0.74, "wheelbase": 1.60, "lean_hz": 1.5, "heave_m": 0.02,
                   "pitch_per_accel": math.radians(1.1), "sideslip_per_alat": 0.005, "front_radius": 0.30,
                   "rear_radius": 0.31, "front_tyre_t": 0.06, "rear_tyre_t": 0.08, "tyre_t": 0.08}
FIFTH_CASES: tuple[Case, ...] = (
    Case("h5_middleweight", "middleweight sport bike (IMU 0.4 m ahead, 0.75 m up, wheels 2-3 % larger than "
         "configured), IMU 1.1 %, 0.6 deg, 4 m/s^2 vibration, 8 Hz low-pass (config: 7 Hz)",
         {**_FIFTH_IMU, **_MIDDLEWEIGHT}, held_out=True),
    Case("h5_middleweight_measured", "the same, config told the IMU position and the radii",
         {**_FIFTH_IMU, **_MIDDLEWEIGHT},
         {"vehicle": {"imu_position_m": [0.40, 0.0, 0.75], "front": {"radius_m": 0.306, "crown_radius_m": 0.06},
                      "rear": {"radius_m": 0.319, "crown_radius_m": 0.085}}}, held_out=True),
    Case("h5_middleweight_drift", "the same, yaw-rate bias 0 -> -1.5 deg/s over 60 s",
         {**_FIFTH_IMU, **_MIDDLEWEIGHT, "gyro_bias_ramp_dps": (0.0, 0.0, -1.5), "gyro_bias_ramp_s": (4.0, 64.0)},
         held_out=True),
    Case("h5_adventure_high", "adventure bike (IMU 0.85 m ahead, 1.05 m up, soft: 1.1 deg of pitch per m/s^2), the "
         "same IMU", {**_FIFTH_IMU, **_ADVENTURE_HIGH}, held_out=True),
    Case("h5_adventure_high_50hz", "the adventure bike, the same IMU, 50 Hz",
         {**_FIFTH_IMU, **_ADVENTURE_HIGH, "fs_out": 50.0}, held_out=True),
)
FIFTH_SEEDS = (501, 502, 503)
ALL_CASES = CASES + HELD_OUT_CASES + FRESH_CASES + THIRD_CASES + FOURTH_CASES + FIFTH_CASES
CASE_NAMES = tuple(c.name for c in ALL_CASES)
TUNING_SEEDS = (1, 2, 3)
HELD_OUT_SEEDS = (101, 102, 103)
COLUMNS = (  # (header, unit, key, format)
    ("case", "", "case", "{}"),
    ("scenario", "", "scenario", "{}"),
    ("roll RMSE", "deg", "roll_rmse", "{:.2f}"),
    ("pitch RMSE", "deg", "pitch_rmse", "{:.2f}"),
    ("valid", "%", "valid_pct", "{:.1f}"),
    ("valid, roll>5", "s", "valid_wrong_s", "{:.2f}"),
    ("valid, pitch>5", "s", "valid_wrong_pitch_s", "{:.2f}"),
    ("max roll valid", "deg", "max_valid_error_deg", "{:.2f}"),
    ("max pitch valid", "deg", "max_valid_pitch_error_deg", "{:.2f}"),
    ("in 3 sigma", "%", "within_3sigma_pct", "{:.1f}"),
    ("converging", "%", "conv_pct", "{:.1f}"),
    ("degraded: monitors", "%", "monitor_pct", "{:.1f}"),
    ("degraded: std", "%", "std_gate_pct", "{:.1f}"),
    ("stale", "%", "stale_pct", "{:.1f}"),
    ("rejected", "%", "rejected_pct", "{:.1f}"),
    ("paper roll RMSE", "deg", "paper_roll_rmse", "{:.2f}"),
    ("paper pitch RMSE", "deg", "paper_pitch_rmse", "{:.2f}"),
    ("paper roll max", "deg", "paper_roll_max", "{:.2f}"),
)
_MEAN = ("roll_rmse", "pitch_rmse", "valid_pct", "within_3sigma_pct", "paper_roll_rmse", "paper_pitch_rmse", "conv_pct",
         "monitor_pct",
         "std_gate_pct", "stale_pct", "rejected_pct")
_SUM = ("valid_wrong_s", "valid_wrong_pitch_s")
_MAX = ("max_valid_error_deg", "max_valid_pitch_error_deg", "paper_roll_max")


SETS = {"tuning": CASES, "held-out": HELD_OUT_CASES, "fresh": FRESH_CASES, "third": THIRD_CASES,
        "fourth": FOURTH_CASES, "fifth": FIFTH_CASES,
        "both": CASES + HELD_OUT_CASES}


def case_seeds(case: Case) -> list[int]:
    """The seeds a case runs with by default: those of its set."""
    if case in THIRD_CASES:
        return list(THIRD_SEEDS)
    if case in FOURTH_CASES:
        return list(FOURTH_SEEDS)
    if case in FIFTH_CASES:
        return list(FIFTH_SEEDS)
    return list(FRESH_SEEDS if case in FRESH_CASES else HELD_OUT_SEEDS if case.held_out else TUNING_SEEDS)


def ride_jobs(cases: list[Case], scenarios: list[str], seeds: list[int] | None) -> list[tuple[Case, str, int]]:
    """(case, scenario, seed) of every ride (seeds: instead of each case's own); the simulator's faults assume
    100 Hz, so a case at another rate leaves the faults ride out."""
    return [(c, s, seed) for c in cases for s in scenarios for seed in (seeds or case_seeds(c))
            if not (s == "faults" and c.sim.get("fs_out", 100.0) != 100.0)]


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_config(path: Path, overrides: dict[str, Any]) -> Path:
    """The base config (the default, or --base-config's overrides on it) with overrides merged in, as a YAML file
    at path (its DBC is the packaged one)."""
    base = yaml.safe_load(Path(DEFAULT_CONFIG).read_text())
    extra = os.environ.get("MOTOEKF_BENCH_BASE")  # --base-config, for the workers
    if extra:
        base = _merge(base, yaml.safe_load(Path(extra).read_text()) or {})
    path.write_text(yaml.safe_dump(_merge(base, overrides), sort_keys=False))
    return path


def ride_duration(scenario: str, duration: float) -> float:
    return duration * 4.0 / 3.0 if scenario == "faults" else duration


def ride_inputs(case: Case, scenario: str, seed: int, duration: float, tmp: str, work: Path
                ) -> tuple[Path, Path, Any]:
    """One case's ride simulated: its log and truth in work (the IMU mounted as the case says), and the config
    to replay it with (written to tmp)."""
    stem = f"{case.name}.{scenario}.{seed}"
    log, truth = work / f"{stem}.log", work / f"{stem}.truth.csv"
    ride = simulate(scenario, ride_duration(scenario, duration), seed, **case.sim)
    if case.mount_deg is not None:
        roll, pitch, yaw = case.mount_deg
        mounted = write_config(Path(tmp) / f"{stem}.mount.yaml",
                               {"imu_misalignment_deg": {"roll": roll, "pitch": pitch, "yaw": yaw}})
        write_candump_for_config(ride, log, load_config(mounted))
    else:
        write_candump(ride, log)
    write_truth_csv(ride, truth)
    return log, truth, load_config(write_config(Path(tmp) / f"{stem}.yaml", case.config))


def run_ride(case: Case, scenario: str, seed: int, duration: float, tmp: str, keep: str | None) -> dict[str, Any]:
    """Simulate, replay and compare one ride; the TruthComparison values plus case, scenario, seed."""
    start = time.process_time()
    stem = f"{case.name}.{scenario}.{seed}"
    work = Path(keep) if keep else Path(tmp)
    log, truth, config = ride_inputs(case, scenario, seed, duration, tmp, work)
    out = io.StringIO()
    summary = replay_log(str(log), config, out, "-", str(truth), SKIP_S)
    if keep:
        (work / f"{stem}.estimate.csv").write_text(out.getvalue())
    else:
        log.unlink()
        truth.unlink()
    acc = summary.accuracy
    assert acc is not None
    return {**not_valid_causes(out.getvalue(), math.degrees(config.max_valid_std)),
        "case": case.name, "scenario": scenario, "seed": seed,
        "roll_rmse": acc["output_roll"].rmse_deg, "pitch_rmse": acc["output_pitch"].rmse_deg,
        "valid_pct": acc["valid_pct"], "valid_wrong_s": acc["valid_wrong_s"],
        "valid_wrong_pitch_s": acc["valid_wrong_pitch_s"], "max_valid_error_deg": acc["max_valid_error_deg"],
        "max_valid_pitch_error_deg": acc["max_valid_pitch_error_deg"], "within_3sigma_pct": acc["within_3sigma_pct"],
        "paper_roll_rmse": acc["paper_roll"].rmse_deg, "paper_pitch_rmse": acc["paper_pitch"].rmse_deg,
        "paper_roll_max": acc["paper_roll"].max_abs_deg, "cpu_s": time.process_time() - start,
    }


_CAUSES = (("conv_pct", CONVERGING), ("stale_pct", IMU_STALE | SPEED_STALE), ("rejected_pct", INPUT_REJECTED))


def not_valid_causes(csv_text: str, max_std_deg: float) -> dict[str, float]:
    """Why samples were not valid (after SKIP_S), % of all samples: converging, stale, rejected, the std gate
    (DEGRADED with a std above max_std_deg) and the monitors (DEGRADED otherwise). A sample may have several."""
    lines = csv_text.splitlines()
    col = {name: i for i, name in enumerate(lines[0].split(","))}  # replay's CSV columns, by name
    rows = [line.split(",") for line in lines[1:]]

    def column(name: str) -> np.ndarray:
        return np.array([float(r[col[name]]) for r in rows])

    t = column("t")
    keep = t - t[0] >= SKIP_S if len(t) else np.zeros(0, bool)
    status = column("status").astype(np.int64)[keep]
    std = np.maximum(column("roll_std_deg"), column("pitch_std_deg"))[keep]
    n = max(len(status), 1)
    out = {key: 100.0 * float(np.count_nonzero(status & bits)) / n for key, bits in _CAUSES}
    degraded = (status & DEGRADED) != 0
    out["std_gate_pct"] = 100.0 * float(np.count_nonzero(degraded & (std > max_std_deg))) / n
    out["monitor_pct"] = 100.0 * float(np.count_nonzero(degraded & ~(std > max_std_deg))) / n
    return out


def aggregate(rides: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (case, scenario), in the order first seen: means, sums and maxima over the seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rides:
        groups.setdefault((r["case"], r["scenario"]), []).append(r)
    rows = []
    for (case, scenario), rs in groups.items():
        row: dict[str, Any] = {"case": case, "scenario": scenario}
        row.update({k: sum(r[k] for r in rs) / len(rs) for k in _MEAN})
        row.update({k: sum(r[k] for r in rs) for k in _SUM})
        row.update({k: max(r[k] for r in rs) for k in _MAX})
        rows.append(row)
    return rows


def format_table(rows: list[dict[str, Any]], markdown: bool) -> str:
    """bench_accuracy's table layout with this bench's COLUMNS (cases grouped)."""
    return accuracy_table(rows, markdown, COLUMNS)


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be a comma list of integers, not {text!r}") from None
    if not seeds:
        raise argparse.ArgumentTypeError("no seed")
    return seeds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=_seeds, default=None, metavar="LIST",
                        help="simulator seeds (default: 1,2,3 for the tuning cases, 101,102,103 for the held-out, "
                        "201,202,203 for the fresh set, 301-303 for the third, 401-403 the fourth, 501-503 the fifth)")
    parser.add_argument("--set", choices=tuple(SETS), default="both",
                        help="the tuning cases (which chose the defaults), the held-out ones, the second held-out set "
                        "(fresh: fixed before the 2026-12-21 choices), the third (fixed before the fourth "
                        "session's), the fourth and fifth (fixed before the fifth session's candidates), or tuning and "
                        "held-out (both, default)")
    parser.add_argument("--cases", type=parse_names(CASE_NAMES, "case"), default=None, metavar="LIST",
                        help="comma list of cases (default: those of --set: " + ",".join(CASE_NAMES).replace("%", "%%")
                        + ")")
    parser.add_argument("--scenarios", type=parse_names(SCENARIOS, "scenario"), default=list(SCENARIOS), metavar="LIST",
                        help=f"comma list of scenarios (default all: {','.join(SCENARIOS)})")
    parser.add_argument("--duration", type=float, default=90.0, metavar="S",
                        help="ride length in s (faults: 4/3 of it; default %(default)s)")
    parser.add_argument("--jobs", "-j", type=int, default=2, metavar="N", help="rides at once (processes)")
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    parser.add_argument("--keep", metavar="DIR", help="keep each ride's log, truth and estimate CSV in DIR")
    parser.add_argument("--base-config", metavar="YAML",
                        help="settings merged into the default config for every case (to compare a candidate)")
    args = parser.parse_args()
    if args.base_config:
        os.environ["MOTOEKF_BENCH_BASE"] = os.path.abspath(args.base_config)
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    if not (math.isfinite(args.duration) and args.duration > SKIP_S + 5.0):
        parser.error(f"--duration must be more than {SKIP_S + 5.0:g} s")
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    cases = [c for c in SETS[args.set] if args.cases is None or c.name in args.cases]
    jobs = ride_jobs(cases, args.scenarios, args.seeds)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_validity_") as tmp, cf.ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_ride, c, s, seed, args.duration, tmp, args.keep) for c, s, seed in jobs]
        try:
            rides = [f.result() for f in futures]
        except Exception as exc:  # noqa: BLE001 - one line naming what failed
            print(f"bench_validity: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
    cpu = sum(r["cpu_s"] for r in rides)
    print(f"{len(rides)} rides ({len(cases)} cases x {len(args.scenarios)} scenarios x their seeds), "
          f"{args.duration:g} s each "
          f"(faults {ride_duration('faults', args.duration):g} s), "
          f"first {SKIP_S:g} s skipped; {time.perf_counter() - start:.0f} s wall, {cpu:.0f} s CPU in the workers")
    for c in cases:
        print(f"  {c.name}{' (held out)' if c.held_out else ''}: {c.what}")
    held = {c.name for c in cases if c.held_out}
    for title, part in (("tuning set", [r for r in rides if r["case"] not in held]),
                        ("held-out set", [r for r in rides if r["case"] in held])):
        if part:
            print(f"\n{title}: {len(part)} rides, mean valid {sum(r['valid_pct'] for r in part) / len(part):.1f} %, "
                  f"valid while > 5 deg wrong {sum(r['valid_wrong_s'] + r['valid_wrong_pitch_s'] for r in part):.2f} s")
            print(format_table(aggregate(part), args.markdown))
    bad = [r for r in rides if r["valid_wrong_s"] > 0 or r["valid_wrong_pitch_s"] > 0]
    print()
    print(f"rides valid while > 5 deg wrong: {len(bad)} of {len(rides)}")
    for r in bad:
        print(f"  {r['case']} {r['scenario']} seed {r['seed']}: roll {r['valid_wrong_s']:.2f} s "
              f"(max {r['max_valid_error_deg']:.2f} deg), pitch {r['valid_wrong_pitch_s']:.2f} s "
              f"(max {r['max_valid_pitch_error_deg']:.2f} deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
