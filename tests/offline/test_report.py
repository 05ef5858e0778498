"""``motoekf report``: the page, its embedded plots, its numbers against replay's, a real browser."""

from __future__ import annotations

import base64
import importlib.util
import re
import shutil
import subprocess

import pytest

from motoekf.cli import main
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A 30 s simulated race ride, its report (with truth) and replay's accuracy table of the same log."""
    pytest.importorskip("matplotlib")
    root = tmp_path_factory.mktemp("report")
    log, truth = root / "race.log", root / "race.truth.csv"
    sim = simulate("race", duration_s=30.0, seed=5)
    write_candump(sim, log)
    write_truth_csv(sim, truth)
    assert main(["report", str(log), "--truth", str(truth), "--skip", "5", "--out", str(root / "out")]) == 0
    return root / "out" / "report.html", log, truth


def replay_table(log, truth, tmp_path, capsys) -> str:
    capsys.readouterr()
    assert main(["replay", str(log), "--truth", str(truth), "--skip", "5", "--smooth",
                 "--out", str(tmp_path / "e.csv")]) == 0
    return capsys.readouterr().out


def test_page_holds_its_plots_as_png_data(page):
    text = page[0].read_text(encoding="utf-8")
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(uris) == 5
    for uri in uris:
        png = base64.b64decode(uri, validate=True)
        assert png.startswith(PNG_SIGNATURE) and len(png) > 5000
    assert "http://" not in text and "https://" not in text  # nothing fetched when opened


def test_page_numbers_are_replays(page, tmp_path, capsys):
    html_path, log, truth = page
    text = html_path.read_text(encoding="utf-8")
    out = replay_table(log, truth, tmp_path, capsys)
    for label, row in (("causal", "EKF (motoekf default)"), ("smoothed", "EKF smoothed (--smooth)")):
        line = next(li for li in out.splitlines() if li.startswith(row))
        roll_rmse, roll_max, _esr, pitch_rmse, pitch_max = line[len(row):].split()
        for name, value in (("roll RMSE", roll_rmse), ("roll max", roll_max), ("pitch RMSE", pitch_rmse),
                            ("pitch max", pitch_max)):
            assert f"<th>{name}, {label} [deg]</th><td>{value}</td>" in text
    valid = re.search(r"output valid ([\d.]+) %", out).group(1)
    assert f"<th>valid, after --skip [%]</th><td>{valid}</td>" in text
    valid_all = re.search(r"valid \d+ \(([\d.]+) %\)", out).group(1)
    assert f"<th>valid, all steps [%]</th><td>{valid_all}</td>" in text
    wrong = re.search(r"valid while \|roll error\| > 5 deg ([\d.]+) s", out).group(1)
    assert f"<th>valid while |roll error| &gt; 5 deg [s]</th><td>{wrong}</td>" in text


def test_page_has_its_lap_section(page):
    """30 s of the race ride turn less than a full circle: the per-lap section says there are no laps (the
    table itself: tests/offline/test_laps.py, on a closed track)."""
    text = page[0].read_text(encoding="utf-8")
    assert "<h3>laps</h3><p class='laps'>no laps detected (not a closed track)</p>" in text


def test_without_matplotlib_one_line_and_exit_69(tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name, *a))
    assert main(["report", "x.log", "--out", str(tmp_path)]) == 69
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'motoekf[plot]'" in err


def _chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


@pytest.mark.skipif(_chromium() is None, reason="no headless Chromium installed (Debian: apt-get install chromium)")
def test_page_in_a_real_browser(page, tmp_path):
    """Headless Chromium opens the page from disk: a screenshot is taken, the DOM has the five decoded images,
    and the console has no error."""
    html_path = page[0]
    shot = tmp_path / "shot.png"
    base = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0",
            f"--user-data-dir={tmp_path / 'profile'}"]
    p = subprocess.run([*base, f"--screenshot={shot}", "--window-size=1200,4000", html_path.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert shot.exists() and shot.read_bytes().startswith(PNG_SIGNATURE) and shot.stat().st_size > 20000
    dom = subprocess.run([*base, "--dump-dom", html_path.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.stdout.count('src="data:image/png;base64,') == 5
    console = [line for line in (p.stderr + dom.stderr).splitlines() if "CONSOLE" in line]
    assert not [line for line in console if "error" in line.lower()], console
