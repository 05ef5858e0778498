"""The live service never imports the offline compiler (numba, the ``fast`` extra).

The systemd unit runs with MemoryDenyWriteExecute=yes (no JIT possible) and a read-only file
system, and the service must start fast and stay small: numba and llvmlite are for
``motoekf tune`` only. These tests run in CI both without and with the extra installed.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from motoekf.offline.jit_compiler import numba_missing_reason

LIVE = """
import sys
from motoekf.cli import build_parser
build_parser()  # imports every command's module, as `motoekf run` does
from motoekf.attitude_pipeline import AttitudePipeline
from motoekf.bus.can_log import read_log
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.service.live_service import AttitudeService
from motoekf.sim.ride_simulator import simulate, write_candump
config = load_config(DEFAULT_CONFIG)
AttitudeService(config)
write_candump(simulate("circuit", duration_s=3.0, seed=1), sys.argv[1])
pipeline = AttitudePipeline(config)
steps = sum(pipeline.process(*f) is not None for f in read_log(sys.argv[1]))
assert steps > 200, steps
{extra}
print(sorted(m for m in ("numba", "llvmlite") if m in sys.modules))
"""
BANK = ("from motoekf.offline.attitude_ekf_bank import AttitudeEKFBank\n"
        "AttitudeEKFBank([1e-6], [1.0]).step(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.8), 1.0, 0.0)")


def modules_after(tmp_path, extra: str = "") -> str:
    r = subprocess.run([sys.executable, "-c", LIVE.format(extra=extra), str(tmp_path / "r.log")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


@pytest.mark.numba
def test_live_service_and_pipeline_import_no_compiler(tmp_path):
    assert modules_after(tmp_path) == "[]"


@pytest.mark.numba
@pytest.mark.skipif(bool(numba_missing_reason()), reason=numba_missing_reason() or "numba")
def test_the_check_sees_the_compiler_when_the_bank_runs(tmp_path):
    """Control: the same check in a process that runs the filter bank does see numba."""
    assert modules_after(tmp_path, BANK) == "['llvmlite', 'numba']"


@pytest.mark.numba
def test_numba_is_installed_where_ci_requires_it():
    """.ci/run's second pass sets MOTOEKF_REQUIRE_NUMBA=1: the numba tests must run there, not skip."""
    if os.environ.get("MOTOEKF_REQUIRE_NUMBA") != "1":
        pytest.skip("MOTOEKF_REQUIRE_NUMBA is not set (only .ci/run's numba pass requires numba)")
    assert numba_missing_reason() == ""
