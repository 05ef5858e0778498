"""The RTS smoother of ``replay --smooth`` (offline/smoother.py): closed form, a simulated ride, the CSV."""

from __future__ import annotations

import io

import numpy as np
import pytest

from motoekf.cli import main
from motoekf.config import DEFAULT_CONFIG, load_config
from motoekf.offline import smoother as sm
from motoekf.offline.accuracy import accuracy, load_csv_columns, match_times
from motoekf.offline.replay import replay_log
from motoekf.sim.ride_simulator import simulate, write_candump, write_truth_csv

TRIU = np.triu_indices(5)


def random_transition(rng) -> tuple[np.ndarray, np.ndarray]:
    """The 8 attitude-row coefficients of the filter's F ([[A, B], [0, I]]) and F itself."""
    f8 = rng.normal(0.0, 0.3, 8)
    f8[2] += 1.0  # a11 near 1
    return f8, sm.transition_matrices(f8[None])[0]


def linear_records(rng, n: int, starts: set[int], holds: set[int], skipped: set[int]):
    """A linear-Gaussian system in the filter's structure, Kalman-filtered in numpy: records (spill layout) and,
    per interval, what the closed form needs (x0 prior, F, Q, measurements)."""
    h = rng.normal(0.0, 1.0, (3, 5))
    r = np.diag(rng.uniform(0.5, 2.0, 3))
    records, intervals = [], []
    x_true = rng.normal(0.0, 1.0, 5)
    for k in range(n):
        row = np.zeros(sm.RECORD_WIDTH)
        row[sm.I_T] = float(k)
        if k == 0 or k in starts:
            x = rng.normal(0.0, 1.0, 5)
            p = np.diag(rng.uniform(0.5, 2.0, 5))
            row[sm.I_KIND] = sm.KIND_START
            intervals.append({"k0": k, "x0": x.copy(), "p0": p.copy(), "steps": []})
        elif k in holds:
            row[sm.I_KIND] = sm.KIND_HOLD
            intervals[-1]["steps"].append(("hold",))
        else:
            f8, f = random_transition(rng)
            q = np.diag(rng.uniform(0.01, 0.2, 5))
            x_true = f @ x_true + rng.multivariate_normal(np.zeros(5), q)
            x, p = f @ x, f @ p @ f.T + q
            row[sm.I_KIND] = sm.KIND_PREDICT
            row[sm.X_PRIOR:sm.X_PRIOR + 5], row[sm.P_PRIOR:sm.P_PRIOR + 15] = x, p[TRIU]
            row[sm.F_ROWS:sm.F_ROWS + 8] = f8
            z = None
            if k not in skipped:  # an update skipped (gated) is a prediction only
                z = h @ x_true + rng.multivariate_normal(np.zeros(3), r)
                k_gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
                x, p = x + k_gain @ (z - h @ x), (np.eye(5) - k_gain @ h) @ p
            intervals[-1]["steps"].append(("predict", f, q, z))
        row[sm.X_POST:sm.X_POST + 5], row[sm.P_POST:sm.P_POST + 15] = x, p[TRIU]
        records.append(row)
    return records, intervals, h, r


def closed_form(interval, h, r) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of every state of an interval given all its data: the joint Gaussian's information form
    (x0 prior, x_k = F x_(k-1) + w, z = H x + v), solved at once. A hold repeats the state (no noise)."""
    states = [0]  # the index of each record's state in the joint vector
    for s in interval["steps"]:
        states.append(states[-1] if s[0] == "hold" else states[-1] + 1)
    m = states[-1] + 1
    info, vec = np.zeros((5 * m, 5 * m)), np.zeros(5 * m)
    p0i = np.linalg.inv(interval["p0"])
    info[:5, :5] += p0i
    vec[:5] += p0i @ interval["x0"]
    ri = np.linalg.inv(r)
    for k, s in enumerate(interval["steps"], start=1):
        if s[0] == "hold":
            continue
        _, f, q, z = s
        i, j = 5 * states[k - 1], 5 * states[k]
        a = np.zeros((5, 5 * m))
        a[:, i:i + 5], a[:, j:j + 5] = -f, np.eye(5)
        info += a.T @ np.linalg.inv(q) @ a
        if z is not None:
            info[j:j + 5, j:j + 5] += h.T @ ri @ h
            vec[j:j + 5] += h.T @ ri @ z
    cov = np.linalg.inv(info)
    mean = cov @ vec
    return (np.array([mean[5 * s:5 * s + 5] for s in states]),
            np.array([cov[5 * s:5 * s + 5, 5 * s:5 * s + 5] for s in states]))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_backward_pass_equals_the_closed_form_on_a_linear_gaussian_system(seed, monkeypatch, tmp_path):
    monkeypatch.setattr(sm, "BLOCK_ROWS", 7)  # many blocks, intervals across their edges
    rng = np.random.default_rng(seed)
    n = 60
    records, intervals, h, r = linear_records(rng, n, starts={23, 41}, holds={5, 30, 31}, skipped={8, 9, 10, 44})
    spill = sm.RecordSpill(tmp_path)
    for row in records:
        spill.append(row)
    xs, ps = np.zeros((n, 5)), np.zeros((n, 5, 5))

    def take(lo, x, p):
        xs[lo:lo + x.shape[0]], ps[lo:lo + x.shape[0]] = x, p

    sm.backward_pass(spill, take)
    spill.close()
    for interval in intervals:
        mean, cov = closed_form(interval, h, r)
        k0 = interval["k0"]
        np.testing.assert_allclose(xs[k0:k0 + len(mean)], mean, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ps[k0:k0 + len(mean)], cov, rtol=1e-7, atol=1e-9)


@pytest.fixture(scope="module")
def ride(tmp_path_factory):
    """A simulated race ride (60 s), replayed plain and with --smooth --truth."""
    root = tmp_path_factory.mktemp("smooth")
    log, truth = root / "race.log", root / "race.truth.csv"
    sim = simulate("race", duration_s=60.0, seed=11)
    write_candump(sim, log)
    write_truth_csv(sim, truth)
    plain, smooth = root / "plain.csv", root / "smooth.csv"
    assert main(["replay", str(log), "--out", str(plain)]) == 0
    assert main(["replay", str(log), "--smooth", "--truth", str(truth), "--out", str(smooth)]) == 0
    return log, truth, plain, smooth


def test_forward_columns_of_smooth_are_the_plain_replay_byte_for_byte(ride):
    _, _, plain, smooth = ride
    plain_lines = plain.read_text().splitlines()
    smooth_lines = smooth.read_text().splitlines()
    assert len(plain_lines) == len(smooth_lines) > 5000
    assert smooth_lines[0] == plain_lines[0] + sm.SMOOTH_HEADER
    for a, b in zip(plain_lines[1:], smooth_lines[1:], strict=True):
        assert b.startswith(a + ",") and b.count(",") == a.count(",") + len(sm.SMOOTH_COLUMNS)


def test_smoothed_roll_is_not_worse_than_causal_and_its_sigma_is_honest(ride):
    _, truth, _, smooth = ride
    e, tr = load_csv_columns(smooth, ("t",)), load_csv_columns(truth, ("t",))
    keep = e["t"] >= e["t"][0] + 5.0
    i, j = match_times(e["t"][keep], tr["t"])
    est = {k: v[keep][i] for k, v in e.items()}
    ref_roll, ref_pitch = tr["roll_deg"][j], tr["pitch_deg"][j]
    causal, smoothed = accuracy(est["roll_deg"], ref_roll), accuracy(est["roll_smooth_deg"], ref_roll)
    # measured 2026-12-21 (race, 60 s, seed 11): causal 0.522 deg, smoothed 0.258 deg, max 2.75 -> 0.92 deg
    assert smoothed.n == causal.n
    assert smoothed.rmse_deg <= causal.rmse_deg
    assert smoothed.max_abs_deg <= causal.max_abs_deg
    assert accuracy(est["pitch_smooth_deg"], ref_pitch).rmse_deg <= accuracy(est["pitch_deg"], ref_pitch).rmse_deg
    within = np.abs(est["roll_smooth_deg"] - ref_roll) <= 3.0 * est["roll_smooth_std_deg"]
    assert within.mean() >= 0.95  # measured 100 %


def test_recorded_prediction_is_the_filters_own(ride):
    """P_prior - F P_post(k-1) F^T is the process noise: diagonal, non-negative (F is predict_step's)."""
    log = ride[0]
    recorder = sm.ForwardRecorder()

    def observe(pipeline):
        recorder.attach(pipeline)
        return recorder.result

    replay_log(str(log), load_config(DEFAULT_CONFIG), io.StringIO(), "-", engine="python", observer=observe)
    spill = recorder.finish()
    rows = spill.read(0, spill.rows)
    spill.close()
    assert recorder.counts["predict"] > 5000 and recorder.counts["start"] == 1
    pred = rows[1:, sm.I_KIND] == sm.KIND_PREDICT
    pf = sm.unpack_covariance(rows[:-1, sm.P_POST:sm.P_POST + 15])[pred]
    pp = sm.unpack_covariance(rows[1:, sm.P_PRIOR:sm.P_PRIOR + 15])[pred]
    f = sm.transition_matrices(rows[1:, sm.F_ROWS:sm.F_ROWS + 8])[pred]
    q = pp - f @ pf @ np.transpose(f, (0, 2, 1))
    diag = np.einsum("nii->ni", q)
    assert np.abs(q - np.einsum("ni,ij->nij", diag, np.eye(5))).max() < 1e-15
    assert diag.min() > 0.0


def test_smooth_refuses_the_compiled_engine(ride, capsys):
    log = ride[0]
    assert main(["replay", str(log), "--smooth", "--engine", "numba", "--out", str(log.with_suffix(".x.csv"))]) == 64
    assert "--smooth" in capsys.readouterr().err


def test_a_ride_with_nothing_smoothed_to_compare_still_replays(tmp_path, capsys):
    """The faults scenario's first 6 s: after --skip 5 every step is rejected, so the smoothed estimate has nothing to
    compare with the truth. The replay (and the report and demo built on it) says so in a note and succeeds; it was
    a ReplayError, and inside ``motoekf demo`` an internal error (found by the argument fuzz test)."""
    ride = simulate("faults", duration_s=6.0, seed=1)
    log, truth = tmp_path / "f.log", tmp_path / "f.truth.csv"
    write_candump(ride, log)
    write_truth_csv(ride, truth)
    code = main(["replay", str(log), "--truth", str(truth), "--skip", "5", "--smooth",
                 "--out", str(tmp_path / "e.csv")])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "no smoothed accuracy" in err and "no estimate to compare with the truth after the first 5 s" in err, err
