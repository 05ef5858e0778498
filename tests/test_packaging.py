"""The built wheel is a real package: it carries the DBCs and example configs, and works from
anywhere without the checkout (what `pip install /path/to/motoekf` gives a systemd host)."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import pytest

from motoekf.config import REPO_ROOT

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(REPO_ROOT), "-w", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (path,) = out.glob("motoekf-*.whl")
    return path


def test_wheel_contains_the_dbcs_and_example_configs(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for folder in ("dbc", "config", "systemd"):
            shipped = sorted((REPO_ROOT / folder).iterdir())
            assert shipped
            for f in shipped:
                member = f"motoekf/data/{folder}/{f.name}"
                assert member in names, sorted(names)
                assert z.read(member) == f.read_bytes()  # the file itself, not a symlink
        assert not any("tests/" in n or n.split("/")[0] in ("dbc", "config", "systemd") for n in names)


def test_wheel_carries_the_license(wheel):
    # setuptools puts LICENSE into the wheel's metadata by default (dist-info/LICENSE, or
    # dist-info/licenses/LICENSE from setuptools 77 on)
    with zipfile.ZipFile(wheel) as z:
        (member,) = [n for n in z.namelist() if ".dist-info/" in n and n.endswith("/LICENSE")]
        assert z.read(member) == (REPO_ROOT / "LICENSE").read_bytes()
        assert "License: MIT" in z.read(f"{member.split('.dist-info/')[0]}.dist-info/METADATA").decode()


def test_installed_wheel_works_outside_the_checkout(wheel, tmp_path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}

    def motoekf(*args):
        return subprocess.run([sys.executable, "-m", "motoekf", *args], cwd=elsewhere, env=env,
                              capture_output=True, text=True, timeout=300)

    r = subprocess.run([sys.executable, "-c", "import motoekf; print(motoekf.__file__)"], cwd=elsewhere, env=env,
                       capture_output=True, text=True)
    assert r.stdout.startswith(str(site)), r.stdout  # the extracted wheel, not the checkout
    r = motoekf("check-config")
    assert r.returncode == 0 and f"DBC {site}/motoekf/data/dbc/motoekf.dbc" in r.stdout, r.stdout + r.stderr
    example = motoekf("config-example", "mm710_abs")
    assert example.returncode == 0
    (elsewhere / "can0.yaml").write_text(example.stdout)
    r = motoekf("check-config", "can0.yaml")
    assert r.returncode == 0 and "mm710_abs.dbc" in r.stdout, r.stdout + r.stderr
    r = motoekf("unit")  # the systemd unit from inside the package, not the checkout's systemd/
    assert r.returncode == 0 and "ExecStart=" in r.stdout and "/opt/motoekf" not in r.stdout, r.stdout + r.stderr
    r = motoekf("simulate", "--duration", "2", "--out", "ride.log")  # a FileNotFoundError traceback before
    assert r.returncode == 0 and (elsewhere / "ride.log").stat().st_size > 0, r.stderr
