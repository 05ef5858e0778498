"""The reference replays, byte for byte: a refactoring's proof that nothing changed.

    python bench/reference_replays.py --baseline REV [--keep DIR]

Simulates the seven scenarios (40 s, seed 3, the automotive IMU preset) and the MM7.10 layout's fault ride
(every fault, seed 4) with this checkout and with a git worktree of REV, then replays every log with both
filters (and the race log with the compiled kernel, when numba is there) on both sides, in separate
processes. Prints one line per file, its md5 on each side; exit 1 when any log or CSV differs.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = ("circuit", "banked", "slalom", "urban", "mountain", "race", "faults")


def run(tree: Path, args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree / "daemon")}
    subprocess.run([sys.executable, "-m", "motoekf", *args], cwd=tree, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def configs(tree: Path, out: Path) -> dict[str, Path]:
    """The default config with an absolute DBC path, once as it is (extended) and once with model: paper."""
    text = (tree / "config" / "motoekf.yaml").read_text().replace("dbc: motoekf.dbc", f"dbc: {tree}/dbc/motoekf.dbc")
    default, paper = out / "default.yaml", out / "paper.yaml"
    default.write_text(text)
    paper.write_text(text.replace("\nestimator:\n", "\nestimator:\n  model: paper\n", 1))
    return {"default": default, "paper": paper}


def side(tree: Path, out: Path, numba: bool) -> dict[str, str]:
    """Every reference file of one checkout: its md5 by name."""
    out.mkdir(parents=True)
    cfg = configs(tree, out)
    for sc in SCENARIOS:
        run(tree, ["simulate", "--scenario", sc, "--duration", "40", "--seed", "3", "--imu", "automotive",
                   "--out", str(out / f"{sc}.log")])
    run(tree, ["simulate", "--scenario", "faults", "--duration", "40", "--seed", "4", "--faults", "all",
               "--config", str(tree / "config" / "mm710_abs.yaml"), "--out", str(out / "mm710.log")])
    for sc in SCENARIOS:
        for model, path in cfg.items():
            run(tree, ["replay", str(out / f"{sc}.log"), "--config", str(path), "--engine", "python",
                       "--out", str(out / f"{sc}.{model}.csv")])
    run(tree, ["replay", str(out / "mm710.log"), "--config", str(tree / "config" / "mm710_abs.yaml"),
               "--engine", "python", "--out", str(out / "mm710.csv")])
    if numba:
        run(tree, ["replay", str(out / "race.log"), "--config", str(cfg["default"]), "--engine", "numba",
                   "--out", str(out / "race.numba.csv")])
    return {p.name: hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(out.iterdir()) if p.suffix in (".log", ".csv") and p.parent == out}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="the git revision to compare with")
    ap.add_argument("--keep", type=Path, help="keep both sides' files in this folder")
    args = ap.parse_args()
    try:
        import numba  # noqa: F401
        numba_there = True
    except ImportError:
        numba_there = False
    with tempfile.TemporaryDirectory(prefix="motoekf_reference_") as tmp:
        work = args.keep or Path(tmp)
        worktree = Path(tmp) / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(worktree), args.baseline], cwd=REPO, check=True,
                       capture_output=True)
        try:
            base = side(worktree, work / "baseline_files", numba_there)
            here = side(REPO, work / "checkout_files", numba_there)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO, capture_output=True)
    differ = 0
    for name in sorted(set(base) | set(here)):
        same = base.get(name) == here.get(name)
        differ += not same
        print(f"{name:24s} {base.get(name, '-'):32s} {here.get(name, '-'):32s} {'same' if same else 'DIFFERS'}")
    print(f"{len(here)} files, {differ} differ (baseline {args.baseline})")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
