"""A speed signal says what it is (issue 20, item 3): the wheel's rotation or the speed over the ground.

An ABS unit sends the wheel's rate times its nominal radius: at lean the tyre rolls on a smaller radius, so
that reads high and the pipeline scales it by the crown radius (``speed_kind: wheel_rotation``, the
default). A lean-aware unit sends the ground speed already (``speed_kind: ground``): scaled again, it would
read low by crown / radius (1 - cos roll), 8 % at 55 deg of lean on the example's front tyre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import REPO_ROOT, ConfigError, load_config
from motoekf.sim.ride_simulator import ground_speed_ratio, simulate, write_candump_for_config

MM710 = REPO_ROOT / "config" / "mm710_abs.yaml"


def _config(tmp_path, kind: str | None, name: str = "c.yaml"):
    data = yaml.safe_load(MM710.read_text())
    if kind is not None:
        for wheel in ("front_wheel", "rear_wheel"):
            data["inputs"][wheel]["speed_kind"] = kind
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def ride():
    return simulate("race", 30.0, seed=4)


def _speeds(config_path, log):
    pipeline = AttitudePipeline(load_config(config_path))
    out = [r for t, arb, data, ext in read_log(log) if (r := pipeline.process(t, arb, data, ext)) is not None]
    return np.array([r.speed for r in out])


@pytest.mark.parametrize("sent, read, ok", [("ground", "ground", True), ("ground", "wheel_rotation", False),
                                            ("wheel_rotation", "wheel_rotation", True),
                                            ("wheel_rotation", "ground", False)])
def test_speed_at_lean_matches_when_the_kind_matches(tmp_path, ride, sent, read, ok):
    """The pipeline's V against the truth at more than 40 deg of lean: within 1 % only when the config says
    what the unit sends."""
    sent_cfg = load_config(_config(tmp_path, sent, "sent.yaml"))
    log = tmp_path / "ride.log"
    write_candump_for_config(ride, log, sent_cfg)
    v = _speeds(_config(tmp_path, read, "read.yaml"), log)
    assert len(v) == len(ride.t)
    lean = (np.abs(ride.roll) > math.radians(40.0)) & (ride.speed > 10.0)
    assert lean.sum() > 300
    rel = np.median(np.abs(v[lean] / ride.speed[lean] - 1.0))
    assert (rel < 0.01) == ok, rel
    if not ok:
        assert rel > 0.03


def test_ground_speed_ratio_is_the_rolling_radius_at_lean(ride):
    """The simulator's ground speed: wheel rate x nominal radius x (1 - profile / radius (1 - cos lean))."""
    ratio = ground_speed_ratio(ride, "front")
    k = int(np.argmax(np.abs(ride.roll_road)))
    expect = 1.0 - 0.06 / 0.30 * (1.0 - math.cos(ride.roll_road[k]))
    assert ratio[k] == pytest.approx(expect) and ratio[k] < 0.93


def test_the_default_kind_is_the_wheel_rotation(tmp_path):
    cfg = load_config(_config(tmp_path, None))
    assert all(w.speed_kind == "wheel_rotation" and w.lean_corrected for w in cfg.wheels.values())


@pytest.mark.parametrize("value", ["gps", "Ground", "", "1"])
def test_an_unknown_kind_is_refused_with_key_and_choices(tmp_path, value):
    with pytest.raises(ConfigError) as err:
        load_config(_config(tmp_path, value))
    text = str(err.value)
    assert "inputs.front_wheel.speed_kind" in text and "wheel_rotation, ground" in text


def test_a_kind_on_tooth_counts_is_refused(tmp_path):
    data = yaml.safe_load((REPO_ROOT / "config" / "motoekf.yaml").read_text())
    data["inputs"]["front_wheel"]["speed_kind"] = "ground"
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    path = tmp_path / "teeth.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="speed_kind: applies to a speed signal only"):
        load_config(path)
