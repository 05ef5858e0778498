"""Bus definitions by name (beside the config, then packaged), several per config, and the attitude
output's signal mapping; ``motoekf config-example`` and ``check-config`` of several files."""

from __future__ import annotations

import math
import shutil

import cantools
import pytest
import yaml

from motoekf.attitude_pipeline import AttitudeResult
from motoekf.bus.attitude_frames import AttitudeFrameEncoder
from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, DEFAULT_DBC, REPO_ROOT, ConfigError, load_config
from motoekf.config.examples import example_names
from motoekf.config.source_files import PACKAGED_CONFIG_DIR, PACKAGED_DBC_DIR

VENDOR_DBC = REPO_ROOT / "tests" / "vendor" / "bike.dbc"
VENDOR_CONFIG = REPO_ROOT / "tests" / "vendor" / "bike.yaml"


def write(tmp_path, data, name="c.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def default_data(**changes) -> dict:
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    data.update(changes)
    return data


def refused(path, key_fragment, reason_fragment) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key_fragment in info.value.key, str(info.value)
    assert reason_fragment in info.value.reason, str(info.value)
    return info.value


def vendor_data(**changes) -> dict:
    data = yaml.safe_load(VENDOR_CONFIG.read_text())
    data["dbc"] = [str(VENDOR_DBC), "motoekf.dbc"]
    data.update(changes)
    return data


# --- found by name -----------------------------------------------------------------------------------


def test_the_package_ships_the_repository_files():
    for folder, packaged in (("dbc", PACKAGED_DBC_DIR), ("config", PACKAGED_CONFIG_DIR)):
        repo = sorted(p.name for p in (REPO_ROOT / folder).iterdir())
        assert repo and sorted(p.name for p in packaged.iterdir()) == repo
    assert DEFAULT_DBC.parent == PACKAGED_DBC_DIR and DEFAULT_CONFIG.parent == PACKAGED_CONFIG_DIR


def test_bare_name_resolves_to_the_packaged_dbc(tmp_path):
    c = load_config(write(tmp_path, default_data(dbc="motoekf.dbc")))
    assert c.dbc_path == DEFAULT_DBC and c.dbc_paths == (DEFAULT_DBC,)


def test_a_file_beside_the_config_comes_first(tmp_path):
    shutil.copy(DEFAULT_DBC, tmp_path / "motoekf.dbc")
    assert load_config(write(tmp_path, default_data(dbc="motoekf.dbc"))).dbc_path == tmp_path / "motoekf.dbc"


def test_bare_name_found_nowhere(tmp_path):
    refused(write(tmp_path, default_data(dbc="bike.dbc")), "dbc",
            f"file not found: {tmp_path / 'bike.dbc'} (nor a packaged one: mm510_abs.dbc, mm710_abs.dbc, motoekf.dbc)")


def test_a_path_is_not_looked_up_in_the_package(tmp_path):
    err = refused(write(tmp_path, default_data(dbc="sub/motoekf.dbc")), "dbc", "file not found")
    assert "packaged" not in err.reason


# --- several per config ---------------------------------------------------------------------------------


def test_two_dbcs_are_one_database(tmp_path):
    c = load_config(write(tmp_path, vendor_data()))
    assert c.dbc_paths == (VENDOR_DBC, DEFAULT_DBC)
    names = {m.name for m in c.db.messages}
    assert {"BIKE_IMU_RATES", "BIKE_ATTITUDE", "MOTOEKF_DIAG", "IMU_GYRO"} <= names
    assert c.input_ids == [200, 201, 496] and c.trigger_id == 201


def test_a_single_string_and_a_one_element_list_are_the_same(tmp_path):
    a = load_config(write(tmp_path, default_data(dbc="motoekf.dbc"), "a.yaml"))
    b = load_config(write(tmp_path, default_data(dbc=["motoekf.dbc"]), "b.yaml"))
    assert a.dbc_paths == b.dbc_paths and a.input_ids == b.input_ids


def test_a_kcd_merges_with_a_dbc(tmp_path):
    cantools.database.dump_file(cantools.database.load_file(str(VENDOR_DBC)), str(tmp_path / "bike.kcd"),
                                database_format="kcd")
    c = load_config(write(tmp_path, vendor_data(dbc=["bike.kcd", "motoekf.dbc"])))
    assert c.imu["gyro_y"].frame_id == 200 and c.attitude_message == "BIKE_ATTITUDE"


def other_dbc(tmp_path, name, frame_id):
    (tmp_path / "other.dbc").write_text(f'VERSION ""\n\nBS_:\n\nBU_: X\n\nBO_ {frame_id} {name}: 1 X\n'
                                        f' SG_ Foo : 0|8@1+ (1,0) [0|255] "" X\n')
    return tmp_path / "other.dbc"


def test_conflicting_frame_id_names_both_files(tmp_path):
    other = other_dbc(tmp_path, "OTHER", 0x300)
    refused(write(tmp_path, default_data(dbc=["motoekf.dbc", "other.dbc"])), "dbc",
            f"frame ID 0x300 is MOTOEKF_ATTITUDE in {DEFAULT_DBC} and OTHER in {other}")


def test_conflicting_message_name_names_both_files(tmp_path):
    other = other_dbc(tmp_path, "IMU_GYRO", 0x555)
    refused(write(tmp_path, default_data(dbc=["motoekf.dbc", "other.dbc"])), "dbc",
            f"message IMU_GYRO is defined in both {DEFAULT_DBC} and {other}")


def test_our_dbc_and_mm710_conflict(tmp_path):
    # both define MOTOEKF_ATTITUDE: merging them is refused, not silently overwritten
    refused(write(tmp_path, default_data(dbc=["mm710_abs.dbc", "motoekf.dbc"])), "dbc", "MOTOEKF_ATTITUDE")


@pytest.mark.parametrize("dbc,key,reason", [
    ([], "dbc", "at least one file"),
    (["motoekf.dbc", 5], "dbc[1]", "must be a file name, got 5"),
    (["motoekf.dbc", "motoekf.dbc"], "dbc[1]", "is listed twice"),
    ({"a": 1}, "dbc", "must be a string or a list"),
])
def test_bad_dbc_lists(tmp_path, dbc, key, reason):
    refused(write(tmp_path, default_data(dbc=dbc)), key, reason)


# --- the attitude output's signal mapping -----------------------------------------------------------------


def test_short_form_keeps_our_names():
    assert load_config(DEFAULT_CONFIG).attitude_signals == {
        "roll": "Roll", "pitch": "Pitch", "roll_std": "RollStd", "pitch_std": "PitchStd", "valid": "Valid",
        "imu_stale": "ImuStale", "speed_stale": "SpeedStale", "converging": "Converging",
        "wheel_disagree": "WheelDisagree", "standstill": "Standstill", "input_rejected": "InputRejected",
        "degraded": "Degraded", "counter": "AttitudeCounter"}


def mapping(**signals) -> dict:
    return {"message": "BIKE_ATTITUDE", "signals": signals}


@pytest.mark.parametrize("attitude,key,reason", [
    (mapping(lean="LeanAngle"), "outputs.attitude.signals.lean", "unknown quantity (known: roll, pitch,"),
    (mapping(roll="Lean"), "outputs.attitude.signals.roll", "BIKE_ATTITUDE has no signal 'Lean'"),
    (mapping(valid="AttOk"), "outputs.attitude.signals", "must map roll or pitch"),
    (mapping(roll="LeanAngle", pitch="LeanAngle"), "outputs.attitude.signals.", "LeanAngle is already mapped"),
    (mapping(roll="AttSpare"), "outputs.attitude", "unit '' of BIKE_ATTITUDE.AttSpare (roll) is not an angle"),
    ({"signals": {"roll": "LeanAngle"}}, "outputs.attitude.message", "is required"),
    ({"message": "BIKE_ATTITUDE"}, "outputs.attitude.signals", "is required"),
    ({**mapping(roll="LeanAngle"), "extra": 1}, "outputs.attitude.extra", "unknown key"),
    ({"message": "NOPE", "signals": {"roll": "X"}}, "outputs.attitude", "message 'NOPE' is not in bike.dbc, "
                                                                        "motoekf.dbc"),
    (mapping(roll="Page"), "outputs.attitude.signals.roll", "has no signal"),
])
def test_bad_attitude_mappings(tmp_path, attitude, key, reason):
    data = vendor_data()
    data["outputs"]["attitude"] = attitude
    refused(write(tmp_path, data), key, reason)


def test_multiplexed_output_signal_is_refused(tmp_path):
    data = vendor_data()
    data["outputs"]["attitude"] = {"message": "BIKE_ENGINE", "signals": {"roll": "EngineRate"}}
    refused(write(tmp_path, data), "outputs.attitude", "BIKE_ENGINE.EngineRate is multiplexed")


def result(roll_deg=-12.5, pitch_deg=3.0, status=1):
    return AttitudeResult(*([0.0] * len(AttitudeResult._fields)))._replace(
        roll=math.radians(roll_deg), pitch=math.radians(pitch_deg), roll_std=math.radians(0.5),
        pitch_std=math.radians(0.7), status=status)


def test_encoder_follows_the_mapping():
    c = load_config(VENDOR_CONFIG)
    enc = AttitudeFrameEncoder(c.db, c.attitude_message, c.attitude_signals)
    msg = c.db.get_message_by_name("BIKE_ATTITUDE")
    first, second = (msg.decode(enc.encode(result(status=1 | 2))) for _ in range(2))
    assert first["LeanAngle"] == pytest.approx(-12.5)
    assert first["PitchAngle"] == pytest.approx(math.radians(3.0), abs=1e-4)  # the signal's unit is rad
    assert first["LeanAngleStd"] == pytest.approx(0.5)
    assert (first["AttOk"], first["AttNoImu"]) == (1, 1)
    assert (first["AttAlive"], second["AttAlive"]) == (0, 1)
    assert (first["AttSource"], first["AttSpare"]) == (5, 0)  # not ours: the DBC's start value, else 0


def test_encoder_short_form_is_the_default_config_mapping():
    c = load_config(DEFAULT_CONFIG)
    a = AttitudeFrameEncoder(c.db, c.attitude_message)
    b = AttitudeFrameEncoder(c.db, c.attitude_message, c.attitude_signals)
    r = result(status=1 | 8 | 64)
    assert a.encode(r) == b.encode(r)
    d = c.db.get_message_by_name("MOTOEKF_ATTITUDE").decode(a.encode(r), decode_choices=False)
    assert (d["Valid"], d["Converging"], d["InputRejected"], d["ImuStale"]) == (1, 1, 1, 0)


# --- config-example, check-config of several files -------------------------------------------------------


def test_config_example_prints_the_packaged_file(capsys):
    assert main(["config-example"]) == 0
    assert capsys.readouterr().out == DEFAULT_CONFIG.read_text()


@pytest.mark.parametrize("name", ["motoekf", "mm710_abs", "mm710_abs.yaml"])
def test_config_example_works_as_is_anywhere(tmp_path, capsys, name):
    assert main(["config-example", name]) == 0
    etc = tmp_path / "etc" / "motoekf"
    etc.mkdir(parents=True)
    (etc / "can0.yaml").write_text(capsys.readouterr().out)
    c = load_config(etc / "can0.yaml")
    assert c.dbc_path.parent == PACKAGED_DBC_DIR
    assert main(["check-config", str(etc / "can0.yaml")]) == 0


def test_config_example_names_and_unknown(capsys):
    assert example_names() == ["mm510_abs", "mm710_abs", "motoekf"]
    assert main(["config-example", "nope"]) == 64
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown example 'nope' (known: mm510_abs, mm710_abs, motoekf)" in err


def test_check_config_of_several_files(tmp_path, capsys):
    bad1 = write(tmp_path, default_data(dbc="nope.dbc"), "bad1.yaml")
    bad2 = tmp_path / "bad2.yaml"
    bad2.write_text("estimator: " + "[" * 100 + "]" * 100 + "\n")
    good = REPO_ROOT / "config" / "mm710_abs.yaml"
    assert main(["check-config", str(DEFAULT_CONFIG), str(bad1), str(good), str(bad2)]) == 78
    out, err = capsys.readouterr()
    assert out.count(": OK") == 2
    lines = err.splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"motoekf: {bad1}: dbc: file not found")
    assert lines[1].startswith(f"motoekf: {bad2}: not valid YAML")
    assert main(["check-config", str(DEFAULT_CONFIG), str(good)]) == 0
    out = capsys.readouterr().out
    # the filter that drives the outputs first, with its parameters; the paper's beside it
    assert out.count("  drives the outputs: extended: gyro noise 0.05 deg/sqrt(s)") == 2
    assert out.count("  beside it: paper: q=1e-06 r=375") == 2
    paper = tmp_path / "paper.yaml"
    paper.write_text(DEFAULT_CONFIG.read_text().replace("  preset: experimental", "  preset: experimental\n"
                                                        "  model: paper", 1).replace(
        "dbc: motoekf.dbc", f"dbc: {REPO_ROOT / 'dbc' / 'motoekf.dbc'}", 1))
    assert main(["check-config", str(paper)]) == 0
    assert "  drives the outputs: paper: q=1e-06" in capsys.readouterr().out
