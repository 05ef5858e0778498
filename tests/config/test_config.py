"""Config loading: the shipped files load; every kind of error names file, key and reason."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motoekf.config import DEFAULT_CONFIG, REPO_ROOT, ConfigError, load_config


def write(tmp_path: Path, data, name="bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def default_data() -> dict:
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data["dbc"] = str(REPO_ROOT / "dbc" / "motoekf.dbc")
    return data


def test_default_config_loads():
    c = load_config(DEFAULT_CONFIG)
    assert c.interface == "socketcan" and c.channel == "can0"
    assert c.input_ids == [0x100, 0x101, 0x110, 0x111]
    assert c.imu["gyro_x"].factor == pytest.approx(math.pi / 180)
    assert c.imu["accel_x"].factor == 1.0
    assert c.ekf.q == 1e-6 and c.ekf.r == 375.0
    assert c.wheels["front"].teeth == 48


@pytest.mark.parametrize("path", sorted((REPO_ROOT / "config").glob("*.yaml")))
def test_every_shipped_config_loads(path):
    load_config(path)


def refused(tmp_path, data, key_fragment, reason_fragment):
    p = write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    err = info.value
    assert err.file == str(p)
    assert key_fragment in err.key, str(err)
    assert reason_fragment in err.reason, str(err)
    assert str(p) in str(err)
    return err


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")


def test_not_yaml(tmp_path):
    p = write(tmp_path, "bus: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_config(p)


def test_top_level_not_a_mapping(tmp_path):
    refused(tmp_path, "- a\n- b\n", "", "mapping at the top level")


def test_unknown_top_level_key(tmp_path):
    d = default_data()
    d["estimater"] = {}
    refused(tmp_path, d, "estimater", "unknown key")


def test_unknown_nested_key_is_a_typo_not_a_default(tmp_path):
    d = default_data()
    d["estimator"]["qq"] = 1e-3
    refused(tmp_path, d, "estimator.qq", "unknown key")


def test_dbc_not_found(tmp_path):
    d = default_data()
    d["dbc"] = "missing.dbc"
    refused(tmp_path, d, "dbc", "file not found")


def test_dbc_broken(tmp_path):
    (tmp_path / "broken.dbc").write_text("BO_ nonsense\n")
    d = default_data()
    d["dbc"] = "broken.dbc"
    refused(tmp_path, d, "dbc", "cannot load")


def test_unknown_message(tmp_path):
    d = default_data()
    d["inputs"]["gyro_x"] = "IMU_GYR.GyroX"
    refused(tmp_path, d, "inputs.gyro_x", "message 'IMU_GYR' is not in")


def test_unknown_signal(tmp_path):
    d = default_data()
    d["inputs"]["gyro_x"] = "IMU_GYRO.GyroQ"
    refused(tmp_path, d, "inputs.gyro_x", "has no signal 'GyroQ'")


def test_wrong_unit_for_input(tmp_path):
    d = default_data()
    d["inputs"]["gyro_x"] = "IMU_ACCEL.AccelX"
    refused(tmp_path, d, "inputs.gyro_x", "is not an angular rate")


def test_explicit_scale_accepts_an_unknown_unit(tmp_path):
    d = default_data()
    d["inputs"]["gyro_x"] = {"signal": "IMU_ACCEL.AccelX", "scale": 0.5}
    assert load_config(write(tmp_path, d)).imu["gyro_x"].factor == 0.5


def test_bad_scale(tmp_path):
    d = default_data()
    d["inputs"]["gyro_x"] = {"signal": "IMU_GYRO.GyroX", "scale": 0}
    refused(tmp_path, d, "inputs.gyro_x.scale", "non-zero")


def test_missing_input(tmp_path):
    d = default_data()
    del d["inputs"]["accel_z"]
    refused(tmp_path, d, "inputs.accel_z", "is required")


def test_no_wheel(tmp_path):
    d = default_data()
    del d["inputs"]["front_wheel"], d["inputs"]["rear_wheel"]
    refused(tmp_path, d, "inputs", "front_wheel or rear_wheel")


def test_wheel_half_given(tmp_path):
    d = default_data()
    del d["inputs"]["front_wheel"]["edge_time"]
    refused(tmp_path, d, "inputs.front_wheel.edge_time", "is required")


def test_wheel_both_kinds(tmp_path):
    d = default_data()
    d["inputs"]["front_wheel"]["speed"] = "IMU_GYRO.GyroX"
    refused(tmp_path, d, "inputs.front_wheel", "not both")


def test_bad_mounting(tmp_path):
    d = default_data()
    d["imu_mounting"] = {"x": "+x", "y": "+x", "z": "+z"}
    refused(tmp_path, d, "imu_mounting", "exactly once")


def test_mounting_reflection(tmp_path):
    d = default_data()
    d["imu_mounting"] = {"x": "+x", "y": "-y", "z": "+z"}
    refused(tmp_path, d, "imu_mounting", "reflection")


def test_mounting_rotation_is_applied_as_given(tmp_path):
    d = default_data()
    d["imu_mounting"] = {"x": "-x", "y": "-y", "z": "+z"}  # sensor turned 180 deg about z
    assert load_config(write(tmp_path, d)).imu_matrix == ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))


def test_axis_mapping_and_misalignment_compose(tmp_path):
    import numpy as np

    d = default_data()
    d["imu_mounting"] = {"x": "+y", "y": "-x", "z": "+z"}  # sensor turned 90 deg about z
    d["imu_misalignment_deg"] = {"pitch": 3.0}
    m = np.array(load_config(write(tmp_path, d)).imu_matrix)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-15)
    s3, c3 = math.sin(math.radians(3)), math.cos(math.radians(3))
    # sensor y (forward) -> body x pitched by 3 deg: (c, 0, -s)
    np.testing.assert_allclose(m @ [0.0, 1.0, 0.0], [c3, 0.0, -s3], atol=1e-15)


def test_misalignment_too_large(tmp_path):
    d = default_data()
    d["imu_misalignment_deg"] = {"roll": 45.0}
    refused(tmp_path, d, "imu_misalignment_deg.roll", "30 deg")


def test_unknown_trigger(tmp_path):
    d = default_data()
    d["trigger"] = "NOPE"
    refused(tmp_path, d, "trigger", "not in")


def test_unknown_preset(tmp_path):
    d = default_data()
    d["estimator"]["preset"] = "racing"
    refused(tmp_path, d, "estimator.preset", "unknown preset")


def test_negative_q(tmp_path):
    d = default_data()
    d["estimator"]["q"] = -1.0
    refused(tmp_path, d, "estimator.q", "> 0")


def test_number_of_wrong_type(tmp_path):
    d = default_data()
    d["stale_after_s"]["imu"] = "fast"
    refused(tmp_path, d, "stale_after_s.imu", "finite number")


def test_bus_options_must_be_a_mapping(tmp_path):
    d = default_data()
    d["bus"]["options"] = [1, 2]
    refused(tmp_path, d, "bus.options", "mapping")


def test_bad_speed_source(tmp_path):
    d = default_data()
    d["vehicle"]["speed_source"] = "middle"
    refused(tmp_path, d, "vehicle.speed_source", "front or rear")


# --- values that must be refused cleanly (exit 78), never crash -------------------------------------


def test_huge_integer_is_refused(tmp_path):
    d = default_data()
    d["estimator"]["max_gap_s"] = 10**400
    refused(tmp_path, d, "estimator.max_gap_s", "finite number")


def test_not_utf8(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(b"bus: {channel: \xe9}\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(p)


def test_yaml_1_1_exponent_without_dot_is_the_number_meant(tmp_path):
    d = default_data()
    d["estimator"]["q"] = "1e-5"  # what PyYAML makes of `q: 1e-5`
    assert load_config(write(tmp_path, d)).ekf.q == 1e-5


@pytest.mark.parametrize("key,value,reason", [
    ("initial_roll_std_deg", 1e-200, "must lie in"),
    ("initial_roll_std_deg", 1e200, "must lie in"),
    ("r", 1e-300, "must lie in"),
    ("kq", 1e-320, "must lie in"),
])
def test_estimator_numbers_outside_sane_bounds(tmp_path, key, value, reason):
    d = default_data()
    d["estimator"][key] = value
    err = refused(tmp_path, d, f"estimator.{key}", reason)
    assert str(err).count(str(err.file)) == 1  # reported once, not wrapped twice


def test_teeth_bound(tmp_path):
    d = default_data()
    d["vehicle"]["front"]["teeth"] = 10**20
    refused(tmp_path, d, "vehicle.front.teeth", "[1, 1000]")


@pytest.mark.parametrize("option", ["channel", "can_filters", "interface", "ignore_config"])
def test_bus_options_cannot_override_what_motoekf_sets(tmp_path, option):
    d = default_data()
    d["bus"]["options"] = {option: "x"}
    refused(tmp_path, d, f"bus.options.{option}", "set by motoekf")


def test_unknown_interface(tmp_path):
    d = default_data()
    d["bus"]["interface"] = "nosuchbus"
    refused(tmp_path, d, "bus.interface", "unknown python-can interface")


def test_trigger_must_be_an_input_message(tmp_path):
    d = default_data()
    d["trigger"] = "MOTOEKF_ATTITUDE"
    refused(tmp_path, d, "trigger", "must be one of the input messages")


def test_attitude_output_needs_its_signals(tmp_path):
    d = default_data()
    d["outputs"]["attitude"] = "OPTICAL_TELEMETER"
    refused(tmp_path, d, "outputs.attitude", "lacks the signal(s) Pitch, PitchStd, Roll, RollStd")


def test_output_cannot_be_an_input(tmp_path):
    d = default_data()
    d["outputs"]["diagnostics"] = "IMU_GYRO"
    refused(tmp_path, d, "outputs.diagnostics", "is an input message")


def test_diagnostics_is_a_name_or_a_list(tmp_path):
    d = default_data()
    d["outputs"]["diagnostics"] = "MOTOEKF_BUS_CHECKS"
    assert load_config(write(tmp_path, d)).diagnostics_messages == ("MOTOEKF_BUS_CHECKS",)
    d["outputs"]["diagnostics"] = ["MOTOEKF_INPUT_CHECKS", "MOTOEKF_DIAG"]
    assert load_config(write(tmp_path, d)).diagnostics_messages == ("MOTOEKF_INPUT_CHECKS", "MOTOEKF_DIAG")
    d["outputs"]["diagnostics"] = []
    assert load_config(write(tmp_path, d)).diagnostics_messages == ()


def test_diagnostics_default_skips_what_the_dbc_lacks(tmp_path):
    d = default_data()
    del d["outputs"]["diagnostics"]
    c = load_config(write(tmp_path, d))
    assert c.diagnostics_messages == ("MOTOEKF_DIAG", "MOTOEKF_INPUT_CHECKS", "MOTOEKF_BUS_CHECKS")
    assert c.output_ids == [0x300, 0x301, 0x302, 0x303]
    mm = yaml.safe_load((REPO_ROOT / "config" / "mm710_abs.yaml").read_text())
    mm["dbc"] = str(REPO_ROOT / "dbc" / "mm710_abs.dbc")
    del mm["outputs"]["diagnostics"]
    # that DBC has MOTOEKF_BUS_CHECKS (its E2E counters) but no MOTOEKF_INPUT_CHECKS: skipped
    assert load_config(write(tmp_path, mm)).diagnostics_messages == ("MOTOEKF_DIAG", "MOTOEKF_BUS_CHECKS")


def test_a_named_diagnostics_message_must_exist(tmp_path):
    d = default_data()
    d["outputs"]["diagnostics"] = ["MOTOEKF_DIAG", "MOTOEKF_NOPE"]
    refused(tmp_path, d, "outputs.diagnostics[1]", "'MOTOEKF_NOPE' is not in motoekf.dbc")
    d["outputs"]["diagnostics"] = ["MOTOEKF_DIAG", "MOTOEKF_DIAG"]
    refused(tmp_path, d, "outputs.diagnostics", "listed twice")
    d["outputs"]["diagnostics"] = ["MOTOEKF_DIAG", "IMU_ACCEL"]
    refused(tmp_path, d, "outputs.diagnostics[1]", "is an input message")
    d["outputs"]["diagnostics"] = {"name": "MOTOEKF_DIAG"}
    refused(tmp_path, d, "outputs.diagnostics", "must be a string or a list")


def test_invert_negates_a_signal_and_keeps_its_unit(tmp_path):
    """`invert: true` flips an axis that points the other way (the MM7.10's roll rate) in the signal's own
    unit; `scale: -1` on a deg/s signal read it as rad/s, 57x too large."""
    d = default_data()
    plain = load_config(write(tmp_path, d, "plain.yaml")).imu["gyro_x"]
    d["inputs"]["gyro_x"] = {"signal": f"{plain.message}.{plain.signal}", "invert": True}
    inverted = load_config(write(tmp_path, d, "inv.yaml"))
    assert inverted.imu["gyro_x"].factor == -plain.factor and not inverted.warnings
    d["inputs"]["gyro_x"]["invert"] = "yes"
    refused(tmp_path, d, "inputs.gyro_x.invert", "true or false")


@pytest.mark.parametrize("scale, warned", [(-1.0, True), (1.0, True), (-0.017453292519943295, False),
                                           (0.02, False), (0.2, True)])
def test_a_scale_far_from_the_signals_unit_is_warned_about(tmp_path, capsys, scale, warned):
    from motoekf.cli import main

    d = default_data()
    ref = load_config(write(tmp_path, d, "plain.yaml")).imu["gyro_x"]
    assert math.isclose(ref.factor, math.radians(1.0)), "the default DBC's gyro is in deg/s"
    d["inputs"]["gyro_x"] = {"signal": f"{ref.message}.{ref.signal}", "scale": scale}
    path = write(tmp_path, d, "s.yaml")
    assert bool(load_config(path).warnings) == warned
    assert main(["check-config", str(path)]) == 0
    err = capsys.readouterr().err
    assert ("warning: " in err) == warned and (("invert: true" in err) == (warned and scale < 0))


def test_check_config_advises_measuring_the_imu_position_until_it_is_set(tmp_path, capsys):
    """The default filter's lever arm and reference point need the IMU's place on the bike; the default (above the
    rear contact) is rarely right, so check-config says how to get it, once, until the config has it. The same
    for the example's wheel radii."""
    from motoekf.cli import main

    d = default_data()
    path = write(tmp_path, d, "unset.yaml")
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.count("note: vehicle.imu_position_m is not set") == 1 and "motoekf calibrate" in out
    assert out.count("note: vehicle.front.radius_m and vehicle.rear.radius_m are the example's") == 1
    d["vehicle"]["imu_position_m"] = [0.6, 0.0, 0.75]
    path = write(tmp_path, d, "set.yaml")
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "imu_position_m" not in out and out.count("note:") == 1  # the radii are still the example's
    d["vehicle"]["rear"]["radius_m"] = 0.318  # a measured wheel
    path = write(tmp_path, d, "measured.yaml")
    assert main(["check-config", str(path)]) == 0 and "note:" not in capsys.readouterr().out
    d["estimator"]["model"] = "paper"  # the paper's filter has no lever arm
    d["vehicle"].pop("imu_position_m")
    assert not load_config(write(tmp_path, d, "paper.yaml")).notes


# independent mistakes (key, value, a word of the reason), for check-config's report of every error
_MISTAKES = (
    (("bus", "interface"), "nosuch", "unknown python-can interface"),
    (("estimator", "settle_s"), "abc", "finite number"),
    (("estimator", "max_gap_s"), -1, "must be > 0"),
    (("vehicle", "imu_position_std_m"), 9, "must lie in"),
    (("vehicle", "typo_key"), 1, "unknown key"),
    (("baseline", "crossover_hz"), 0, "must be > 0"),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chosen=st.sets(st.sampled_from(range(len(_MISTAKES))), min_size=1))
def test_check_config_reports_every_independent_error_one_line_each(tmp_path, capsys, chosen):
    from motoekf.cli import main

    d = default_data()
    for i in chosen:
        (section, key), value, _ = _MISTAKES[i]
        d[section][key] = value
    assert main(["check-config", str(write(tmp_path, d, "many.yaml"))]) == 78
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == len(chosen), lines
    for i in chosen:
        (section, key), _, reason = _MISTAKES[i]
        assert sum(f"{section}.{key}: " in ln and reason in ln for ln in lines) == 1, (i, lines)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.integers(0, 400), char=st.sampled_from(["\x00", "\x07", "\x1b", "\ufffe", "\r\x00\n"]))
def test_a_control_character_anywhere_in_the_yaml_is_one_line(tmp_path, capsys, where, char):
    """yaml's reader error carries a multi-line mark ('in "<unicode string>", position 25'): the refusal is one
    line whatever the character and its place."""
    from motoekf.cli import main

    text = DEFAULT_CONFIG.read_text()
    i = min(where, len(text))
    path = tmp_path / "ctl.yaml"
    path.write_text(text[:i] + char + text[i:], encoding="utf-8", errors="surrogatepass")
    code = main(["check-config", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code in (0, 78) and (code == 0 or len(err) >= 1), (code, err)
    assert all(line.startswith("motoekf: ") for line in err), err  # every line is an error line, none a mark


def _commented_defaults(text: str) -> dict:
    """The ``#   key: value`` lines under the default config's commented ``# estimator.<section>`` headings."""
    sections: dict = {}
    current = None
    for line in text.splitlines():
        heading = line[len("# estimator."):].split()[0] if line.startswith("# estimator.") else ""
        if heading and not heading.endswith(":"):
            current = sections.setdefault(heading, {})
        elif current is not None and line.startswith("#   ") and ":" in line:
            key, value = line[4:].split("#")[0].split(":", 1)
            current[key.strip()] = yaml.safe_load(value)
        elif not line.startswith("#"):
            current = None
    return sections


def test_the_default_config_s_commented_values_are_the_defaults(tmp_path):
    """What the shipped config shows in comments as each setting's value is what leaving it out gives: set
    every commented value and nothing changes."""
    text = DEFAULT_CONFIG.read_text()
    sections = _commented_defaults(text)
    assert set(sections) == {"extended", "validity"} and all(len(v) >= 6 for v in sections.values())
    doc = yaml.safe_load(text)
    doc["dbc"] = str(load_config(DEFAULT_CONFIG).dbc_path)
    doc.setdefault("estimator", {}).update(sections)
    told = tmp_path / "told.yaml"
    told.write_text(yaml.safe_dump(doc))
    default, explicit = load_config(DEFAULT_CONFIG), load_config(told)
    for field in ("bias_ekf", "monitor", "corrections"):  # degrees to radians and back: 1 ulp apart at most
        told_values, default_values = (dataclasses.asdict(getattr(c, field)) for c in (explicit, default))
        for key, value in default_values.items():
            assert np.allclose(told_values[key], value, rtol=1e-12, atol=0.0), f"{field}.{key}"
    assert explicit.max_valid_std == pytest.approx(default.max_valid_std, rel=1e-12)
