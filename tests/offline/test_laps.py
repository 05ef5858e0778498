"""Laps of a closed track from the heading and the distance (``motoekf report``'s per-lap table)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from motoekf.cli import main
from motoekf.offline.laps import NO_LAPS, Track, dead_reckon, lap_rows, lap_table_html, split_laps
from motoekf.sim import ride_simulator
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv
from motoekf.sim.ride_tracks import _Builder

DT = 0.01  # s


def oval_rate(length_straight: float, radius: float, v: float, laps: float, lead_s: float = 0.0):
    """Time (s) and yaw rate (rad/s) of riding an oval (two straights, two left half circles) at v (m/s)
    for a number of laps, after lead_s seconds of straight."""
    t_straight, t_turn = length_straight / v, math.pi * radius / v
    lap_s = 2 * (t_straight + t_turn)
    t = np.arange(0.0, lead_s + laps * lap_s, DT)
    phase = np.mod(t - lead_s, lap_s)
    turning = ((phase >= t_straight) & (phase < t_straight + t_turn)) | (phase >= 2 * t_straight + t_turn)
    return t, np.where(turning & (t >= lead_s), v / radius, 0.0), lap_s


def test_oval_laps_found_with_their_times_and_lengths():
    t, psi_dot, lap_s = oval_rate(400.0, 60.0, 25.0, 4.2, lead_s=3.0)
    track = dead_reckon(t, psi_dot, np.full_like(t, 25.0))
    laps = split_laps(track)
    lap_m = 2 * (400.0 + math.pi * 60.0)
    assert len(laps) == 4  # the out-lap (to the middle of the first hairpin) and 3 full laps
    for i, j in laps[1:]:
        assert t[j] - t[i] == pytest.approx(lap_s, abs=2 * DT)
        assert track.dist[j] - track.dist[i] == pytest.approx(lap_m, rel=1e-3)
    assert laps[0][0] == 0 and all(a[1] == b[0] for a, b in zip(laps, laps[1:], strict=False))


def test_right_hand_track_too():
    t, psi_dot, lap_s = oval_rate(300.0, 50.0, 20.0, 3.5)
    laps = split_laps(dead_reckon(t, -psi_dot, np.full_like(t, 20.0)))
    assert len(laps) == 3 and t[laps[1][1]] - t[laps[1][0]] == pytest.approx(lap_s, abs=2 * DT)


def test_open_road_has_no_laps():
    """A winding road (left and right bends, net heading 0) never turns 2 pi: no laps."""
    t = np.arange(0.0, 600.0, DT)
    psi_dot = 0.4 * np.sin(2 * math.pi * t / 20.0) + 0.2 * np.sin(2 * math.pi * t / 7.0)
    assert split_laps(dead_reckon(t, psi_dot, np.full_like(t, 15.0))) == []


def test_turning_without_coming_back_is_no_lap():
    """Loops along a road (a full circle of 100 m radius, then 300 m straight on, again and again): every 2 pi
    turn is as long as the one before, but the position never comes back, so no laps."""
    t_straight, t_circle = 300.0 / 20.0, 2 * math.pi * 100.0 / 20.0
    t = np.arange(0.0, 8.2 * (t_straight + t_circle), DT)
    psi_dot = np.where(np.mod(t, t_straight + t_circle) >= t_straight, 20.0 / 100.0, 0.0)
    track = dead_reckon(t, psi_dot, np.full_like(t, 20.0))
    assert abs(track.psi[-1]) > 7 * 2 * math.pi
    assert len(split_laps(track, closure=1e9)) >= 3  # by heading and length alone: laps
    assert split_laps(track) == []


def test_a_lap_of_another_length_ends_the_splitting():
    """Laps of 1000 m (a straight, then a 2 pi turn in its last 40 m), then one of 1500 m: the laps before it."""
    n = 110_000
    dist = np.linspace(0.0, 5500.0, n)
    edges = np.cumsum([500.0, 1000.0, 1000.0, 1500.0, 1000.0])
    psi = np.zeros(n)
    for edge in edges:
        psi += 2 * math.pi * np.clip((dist - (edge - 40.0)) / 40.0, 0.0, 1.0)
    track = Track(psi, dist, np.zeros(n), np.zeros(n))
    laps = split_laps(track)
    lengths = [round(track.dist[j] - track.dist[i]) for i, j in laps]
    assert lengths[1:] == [1000, 1000] and 460 <= lengths[0] <= 500  # the out-lap ends in the first turn


def test_lap_rows_and_table():
    t = np.arange(0.0, 10.0, 1.0)
    est = {"t": t, "roll_deg": np.array([0, 10, -20, 5, 0, 30, 0, 0, 0, 0], float)}
    track = Track(np.zeros(10), t * 10.0, np.zeros(10), np.zeros(10))
    valid = np.array([1, 1, 0, 1, 1, 1, 1, 1, 1, 1], bool)
    truth = {"t": t, "roll_deg": est["roll_deg"] - np.array([0, 1, 6, 0, 0, 0, 0, 0, 0, 0], float)}
    rows = lap_rows(est, [(0, 4), (4, 8)], valid, track, truth)
    assert rows[0] == ["1", "0.0", "4.00", "40", "20.0", "75.0", f"{math.sqrt(37 / 4):.3f}", "6.000", "0.00"]
    assert rows[1][:6] == ["2", "4.0", "4.00", "40", "30.0", "100.0"]
    html = lap_table_html(rows, True)
    assert html.count("<tr>") == 3 and "roll RMSE [deg]" in html
    assert lap_table_html([], False) == f"<p class='laps'>{NO_LAPS}</p>"


def _oval():
    """A closed oval (1237 m): half a straight, a left hairpin, the other straight, a hairpin, half a straight."""
    b = _Builder()
    b.straight(200).corner(60, 180, left=True, l_in=30, l_out=30).straight(400)
    b.corner(60, 180, left=True, l_in=30, l_out=30).straight(200)
    return b.build("oval", v_top=60.0, a_lat_max=10.5, a_acc_max=5.0, a_brk_max=9.0)


def _report(tmp_path, name, sim) -> str:
    log, truth = tmp_path / f"{name}.log", tmp_path / f"{name}.truth.csv"
    write_candump(sim, log)
    write_truth_csv(sim, truth)
    assert main(["report", str(log), "--truth", str(truth), "--out", str(tmp_path / "out")]) == 0
    return (tmp_path / "out" / "report.html").read_text(encoding="utf-8")


def test_simulated_closed_track_laps_match_the_truth(tmp_path, monkeypatch):
    """120 s on a closed oval (a standing start, then about 37 s a lap): the out-lap and two full laps, each
    full lap within 5 % of the lap times from the truth's unwrapped yaw (a full 2 pi each, after the out-lap)."""
    pytest.importorskip("matplotlib")
    monkeypatch.setitem(ride_simulator.TRACKS, "circuit", _oval)
    sim = simulate("circuit", duration_s=120.0, seed=3)
    text = _report(tmp_path, "oval", sim)
    table = re.search(r"<table class='laps'>(.*?)</table>", text).group(1)
    rows = re.findall(r"<tr><td>(\d+)</td><td>[\d.]+</td><td>([\d.]+)</td>", table)
    yaw = np.abs(np.unwrap(sim.yaw) - sim.yaw[0])
    ends = [sim.t[np.argmax(yaw >= 2 * math.pi * k)] for k in range(1, int(yaw.max() / (2 * math.pi)) + 1)]
    true_s = np.diff(np.r_[sim.t[0], ends])
    assert [int(n) for n, _ in rows] == [1, 2, 3] and len(true_s) == 3
    for (_, dur), ref in zip(rows[1:], true_s[1:], strict=True):
        assert float(dur) == pytest.approx(ref, rel=0.05)
    assert "roll RMSE [deg]" in table


def test_simulated_urban_ride_has_no_laps(tmp_path):
    pytest.importorskip("matplotlib")
    text = _report(tmp_path, "urban", simulate("urban", duration_s=90.0, seed=2))
    assert NO_LAPS in text and "<table class='laps'>" not in text
