"""MR.CLAM loader, keyframe/time-offset handling, team C-SAM builder and the experiment.

Synthetic data sets in the MR.CLAM format are written by the tests: robots driving with
piecewise-constant commands, exact constant-turn ground truth (textbook closed form,
independent of jaxsam), range-bearing rows at arbitrary times. The real Dataset 6 is used
when present (``$JAXSAM_DATA`` or ``../shared/data``).
"""

import json
import os
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import argparse

from jaxsam.datasets import mrclam as E
from jaxsam.experiments import mrclam as X
from jaxsam.horizontal.csam import NoiseParams
from jaxsam.horizontal.motion import body_increment
from jaxsam.horizontal.team import (equivalent_control, integrate_controls, team_problem,
                                    umeyama_se2)
from jaxsam.datasets.mrclam import MrclamError, load_mrclam, read_table

HEADER = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# synthetic\n# {}\n# cols\n"
T0 = 1248444175.0


def _data_root() -> Path:
    env = os.environ.get("JAXSAM_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


REAL = _data_root() / "mrclam" / "MRCLAM_Dataset6"


def _exact(x, v, w, tau):
    """Textbook constant-turn motion for time ``tau`` (closed form, not jaxsam's code)."""
    if abs(w) < 1e-12:
        return np.array([x[0] + v * tau * np.cos(x[2]), x[1] + v * tau * np.sin(x[2]), x[2]])
    th = x[2] + w * tau
    return np.array([x[0] + v / w * (np.sin(th) - np.sin(x[2])),
                     x[1] - v / w * (np.cos(th) - np.cos(x[2])), th])


def _pose_at(odo, start, t):
    """True pose at time t: commands held until the next odometry row."""
    x = np.array(start, float)
    for k in range(len(odo)):
        t_next = odo[k + 1, 0] if k + 1 < len(odo) else np.inf
        if t <= t_next:
            return _exact(x, odo[k, 1], odo[k, 2], t - odo[k, 0])
        x = _exact(x, odo[k, 1], odo[k, 2], t_next - odo[k, 0])
    raise AssertionError


LANDMARKS = {6: (0.0, 2.5), 7: (2.5, 0.0), 8: (-2.0, -2.0), 9: (1.5, -2.5)}
BARCODES = {1: 5, 2: 14, 3: 41, 6: 63, 7: 81, 8: 7, 9: 70}


def write_dataset(folder: Path, *, duration=24.0, robots=(1, 2, 3), gt_robots=None, seed=0,
                  noise=0.0, spurious=True):
    """Write a small MR.CLAM-format folder; returns the true trajectories {subject: (times, poses)}."""
    rng = np.random.default_rng(seed)
    gt_robots = robots if gt_robots is None else gt_robots
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "Barcodes.dat").write_text(HEADER.format("Barcodes") + "".join(
        f" {s} \t {b} \n" for s, b in BARCODES.items() if s in robots or s >= 6))
    (folder / "Landmark_Groundtruth.dat").write_text(HEADER.format("Landmarks") + "".join(
        f" {s} \t {x:.8f} \t {y:.8f} \t 0.0001 \t 0.0001 \n" for s, (x, y) in LANDMARKS.items()))
    starts = {1: (-1.0, 0.0, 0.3), 2: (1.0, 1.0, -2.0), 3: (0.5, -1.2, 1.5)}
    truth = {}
    for r in robots:
        t_odo = np.round(np.arange(0.0, duration, 0.05) + 0.013 * r, 4)
        v = np.round(0.12 + 0.03 * np.sin(0.3 * t_odo + r), 4)
        w = np.round(0.25 * np.sin(0.2 * t_odo + 2 * r), 4)
        odo = np.stack([t_odo, v, w], 1)
        truth[r] = (odo, starts[r])
    meas_rows = {r: [] for r in robots}
    for r in robots:
        odo, st = truth[r]
        for t in np.round(np.arange(0.5, duration - 0.5, 0.7) + 0.1 * r, 4):
            x = _pose_at(odo, st, t)
            targets = [(s, np.array(p)) for s, p in LANDMARKS.items()]
            targets += [(o, _pose_at(truth[o][0], truth[o][1], t)[:2]) for o in robots if o != r]
            for s, p in targets:
                d = p - x[:2]
                rr = np.hypot(*d) + noise * rng.normal()
                bb = np.arctan2(d[1], d[0]) - x[2] + 0.1 * noise * rng.normal()
                bb = (bb + np.pi) % (2 * np.pi) - np.pi
                meas_rows[r].append((t, BARCODES[s], rr, bb))
        if spurious and r == robots[0]:
            meas_rows[r].append((meas_rows[r][3][0], 99, 3.0, 0.1))
            meas_rows[r].sort(key=lambda row: row[0])
    for r in robots:
        odo, st = truth[r]
        noisy = odo.copy()
        noisy[:, 1] = noisy[:, 1] * (1 + noise) + noise * 0.5 * rng.normal(size=len(odo))
        noisy[:, 2] += noise * (0.5 * (-1) ** r + rng.normal(size=len(odo)))  # bias + noise
        (folder / f"Robot{r}_Odometry.dat").write_text(HEADER.format("Odometry") + "".join(
            f"{T0 + t:.4f} \t {a:.9f} \t {b:.9f} \n" for t, a, b in noisy))
        (folder / f"Robot{r}_Measurement.dat").write_text(HEADER.format("Measurement") + "".join(
            f"{T0 + t:.4f} \t {b} \t {rr:.9f} \t {bb:.9f} \n" for t, b, rr, bb in meas_rows[r]))
        if r in gt_robots:
            t_gt = np.round(np.arange(-2.0, duration, 0.04) + 0.007, 4)
            rows = []
            for t in t_gt:
                x = _pose_at(odo, st, t) if t >= odo[0, 0] else np.array(st)
                rows.append(f"{T0 + t:.4f} \t {x[0]:.9f} \t {x[1]:.9f} \t {x[2]:.9f} \n")
            (folder / f"Robot{r}_Groundtruth.dat").write_text(HEADER.format("Groundtruth") + "".join(rows))
    return truth


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mrclam") / "MRCLAM_Synthetic"
    truth = write_dataset(folder)
    return folder, truth


# --------------------------------------------------------------------------- loader

def test_loader_synthetic(synth):
    folder, truth = synth
    ds = load_mrclam(folder)
    assert ds.robot_subjects == (1, 2, 3)
    assert list(ds.landmark_subjects) == [6, 7, 8, 9]
    np.testing.assert_allclose(ds.landmark_truth[1], LANDMARKS[7])
    assert ds.spurious == {1: 1, 2: 0, 3: 0}
    assert ds.t0 == pytest.approx(T0 + 0.013)
    r1 = ds.robots[0]
    # robot-robot rows carry the observed robot's subject, landmark rows the landmark's
    subj = set(r1.measurements[:, 1].astype(int))
    assert subj == {2, 3, 6, 7, 8, 9}
    np.testing.assert_allclose(r1.odometry[0, 0], 0.0, atol=1e-6)
    assert r1.groundtruth.shape[1] == 4


def _swap_rows(text):
    lines = text.splitlines(True)
    return "".join(lines[:5] + [lines[6], lines[5]] + lines[7:])


def _corrupt(src: Path, dst: Path, name: str, edit):
    dst.mkdir()
    for f in src.iterdir():
        text = f.read_text()
        (dst / f.name).write_text(edit(text) if f.name == name else text)


@pytest.mark.parametrize("name,edit,line,what", [
    ("Robot2_Odometry.dat", lambda t: t[:t.rstrip().rfind("\t")], None, "expected 3 columns"),
    ("Robot1_Measurement.dat", lambda t: t.replace("\t 14 \t", "\t 1x4 \t", 1), None, "is not a number"),
    ("Robot3_Groundtruth.dat", lambda t: "".join(t.splitlines(True)[:4]), 4, "no data rows"),
    ("Robot1_Odometry.dat", _swap_rows, 7, "earlier"),
    ("Barcodes.dat", lambda t: t + " 9 \t 70.5 \n", None, "must be an integer"),
])
def test_loader_rejects_malformed(synth, tmp_path, name, edit, line, what):
    folder, _ = synth
    bad = tmp_path / "bad"
    _corrupt(folder, bad, name, edit)
    with pytest.raises(ValueError) as e:
        load_mrclam(bad)
    msg = str(e.value)
    assert name in msg and what in msg
    lineno = int(msg.split(name + ":")[1].split(":")[0])
    if line is not None:
        assert lineno == line
    else:  # the line the message names really is the bad one
        text = (bad / name).read_text().splitlines()
        assert 5 <= lineno <= len(text)


def test_read_table_names_truncated_last_line(tmp_path):
    f = tmp_path / "t.dat"
    f.write_text(HEADER.format("x") + "1.0 2.0 3.0\n2.0 2.5 3.5\n3.0 2.")
    with pytest.raises(ValueError, match=r"t\.dat:7: expected 3 columns, got 2"):
        read_table(f, 3)


# --------------------------------------------------------------------------- geometry helpers

def test_equivalent_control_round_trip():
    rng = np.random.default_rng(1)
    U = rng.normal(size=(50, 3)) * np.array([0.5, 0.1, 0.8])
    U[:5, 2] = [0.0, 1e-7, -1e-6, 3e-5, -2e-4]
    dt = rng.uniform(0.1, 4.0, size=50)
    u = equivalent_control(jnp.asarray(U), jnp.asarray(dt))
    np.testing.assert_allclose(body_increment(u, jnp.asarray(dt)), U, atol=1e-12)
    np.testing.assert_allclose(E._equivalent_control(U, dt), u, atol=1e-12)


def test_umeyama_recovers_transform():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 2)) * 3
    T = np.array([1.2, -0.7, 2.5])
    c, s = np.cos(T[2]), np.sin(T[2])
    dst = src @ np.array([[c, s], [-s, c]]) + T[:2]
    np.testing.assert_allclose(umeyama_se2(src, dst), T, atol=1e-12)


def test_odometry_track_matches_scan_and_closed_form(synth):
    folder, truth = synth
    ds = load_mrclam(folder)
    odo = ds.robots[1].odometry
    t, u, X = E.odometry_track(odo)
    Xj = integrate_controls(u[:-1], np.diff(t))
    np.testing.assert_allclose(X[:, :2], Xj[:, :2], atol=1e-10)
    # against the independent closed form, from the robot's own start
    odo_true, st = truth[2]
    tq = np.array([3.3333, 10.0101, 17.77])
    ref = np.array([_pose_at(odo_true, np.zeros(3), q + ds.t0 - T0) for q in tq])
    np.testing.assert_allclose(E.track_pose((t, u, X), tq), ref, atol=1e-9)


# --------------------------------------------------------------------------- time offsets

def _kf_truth(ds, P, truth, i):
    """True keyframe poses of robot i in the world."""
    s = ds.robots[i].subject
    odo, st = truth[s]
    return np.array([_pose_at(odo, st, t + ds.t0 - T0) for t in P["kf_t"][i]])


def test_time_offset_compensation_is_exact_without_noise(synth):
    """Landmark and rendezvous rows moved to keyframes equal the keyframe-to-keyframe geometry."""
    folder, truth = synth
    ds = load_mrclam(folder)
    P = E.prepare(ds, rate=0.5)
    kf_true = [_kf_truth(ds, P, truth, i) for i in range(3)]
    # offsets really are non-zero
    kt = np.array([P["kf_t"][a][k] for a, k in zip(P["lm_robot"], P["lm_pose"])])
    assert np.abs(P["lm_time"] - kt).max() > 0.5
    for k in range(len(P["lm_robot"])):
        x = kf_true[P["lm_robot"][k]][P["lm_pose"][k]]
        lm = np.array(LANDMARKS[int(ds.landmark_subjects[P["lm_point"][k]])])
        d = lm - x[:2]
        r_ref = np.hypot(*d)
        b_ref = np.arctan2(d[1], d[0]) - x[2]
        assert P["lm_range"][k] == pytest.approx(r_ref, abs=1e-7)
        assert np.cos(P["lm_bearing"][k] - b_ref) == pytest.approx(1.0, abs=1e-12)
    heads = [k[:, 2] for k in kf_true]
    rr, rb = E.rendezvous_rows(P, heads)
    assert len(rr) > 20
    tb = np.array([P["kf_t"][b][k] for b, k in zip(P["rdv_b"], P["rdv_pose_b"])])
    assert np.abs(P["rdv_time"] - tb).max() > 0.5
    for k in range(len(rr)):
        xa = kf_true[P["rdv_a"][k]][P["rdv_pose_a"][k]]
        xb = kf_true[P["rdv_b"][k]][P["rdv_pose_b"][k]]
        d = xb[:2] - xa[:2]
        assert rr[k] == pytest.approx(np.hypot(*d), abs=1e-7)
        assert np.cos(rb[k] - (np.arctan2(d[1], d[0]) - xa[2])) == pytest.approx(1.0, abs=1e-12)
    # without the heading correction the observed robot's motion is mis-rotated: error visible
    rr0, _ = E.rendezvous_rows(P, None)
    assert np.abs(rr0 - rr).max() > 1e-3


# --------------------------------------------------------------------------- team problem

@pytest.fixture(scope="module")
def synth_meas(synth):
    folder, truth = synth
    ds = load_mrclam(folder)
    P = E.prepare(ds, rate=0.5)
    kf_true = [_kf_truth(ds, P, truth, i) for i in range(3)]
    meas = E.team_measurements(P, [k[:, 2] for k in kf_true])
    return ds, P, meas, kf_true


NOISE = NoiseParams(*(jnp.asarray(x) for x in (0.01, 0.005, 0.01, 0.02, 0.005)))


def test_team_csam_recovers_truth_without_noise(synth_meas):
    ds, P, meas, kf_true = synth_meas
    tp = team_problem(meas, NOISE)
    assert [g.kind for g in tp.problem.groups] == ["between", "point", "anchored_point", "rendezvous"]
    assert tp.problem.num_poses == sum(meas.num_poses) + 3
    # initial values: keyframes in each robot's own frame, anchors separate. From the true
    # local keyframes and true anchors the noise-free cost is zero.
    ref = kf_true[0][0]
    local = [E._between(np.broadcast_to(k[0], k.shape), k) for k in kf_true]
    anchors = np.stack([E._between(ref, k[0]) for k in kf_true])
    tp_true = team_problem(meas, NOISE, poses_local=local, anchors0=anchors)
    np.testing.assert_allclose(tp_true.init.poses[:int(meas.num_poses[0])], local[0], atol=1e-12)
    chi2 = eqx.filter_jit(lambda prob, v: jnp.sum(jnp.stack([jnp.sum(g.whitened(v) ** 2) for g in prob.groups])))
    assert float(chi2(tp_true.problem, tp_true.init)) < 1e-6  # file rounding
    sol, _, _ = E.solve_timed(tp.problem, tp.init, E.lm_solver("dense"))  # shared with the run below
    assert float(sol.cost) < 1e-8 * float(sol.initial_cost) + 1e-8
    world = E.world_poses(tp, sol)
    # common frame = robot 1's first keyframe: express truth there
    for i in range(3):
        exp = E._between(np.broadcast_to(ref, kf_true[i].shape), kf_true[i])
        np.testing.assert_allclose(world[i][:, :2], exp[:, :2], atol=1e-6)
    lm = np.array([LANDMARKS[s] for s in ds.landmark_subjects])
    lm_ref = E._between(np.broadcast_to(ref, (4, 3)), np.concatenate([lm, np.zeros((4, 1))], 1))[:, :2]
    np.testing.assert_allclose(sol.values.points, lm_ref, atol=1e-6)


def test_team_single_robot_and_errors(synth_meas):
    ds, P, meas, kf_true = synth_meas
    tp = team_problem(meas, NOISE, robots=[1])
    assert [g.kind for g in tp.problem.groups] == ["between", "point"]
    assert tp.anchors == () and tp.problem.num_poses == meas.num_poses[1]
    with pytest.raises(ValueError, match="distinct"):
        team_problem(meas, NOISE, robots=[0, 0])
    # two robots with no shared landmark and no rendezvous cannot be aligned
    cut = meas._replace(lm_point=np.where(meas.lm_robot == 1, 0, 1),
                        rdv_robot_a=meas.rdv_robot_a[:0], rdv_pose_a=meas.rdv_pose_a[:0],
                        rdv_robot_b=meas.rdv_robot_b[:0], rdv_pose_b=meas.rdv_pose_b[:0],
                        rdv_range=meas.rdv_range[:0], rdv_bearing=meas.rdv_bearing[:0])
    with pytest.raises(ValueError, match="cannot be aligned"):
        team_problem(cut, NOISE, robots=[0, 1])
    bad = meas._replace(lm_pose=meas.lm_pose + 1000)
    with pytest.raises(ValueError, match="keyframe"):
        team_problem(bad, NOISE)


def test_ekf_slam_tracks_truth_without_noise(synth_meas):
    ds, P, meas, kf_true = synth_meas
    poses, lms = E.ekf_slam(meas, 2, NOISE, pad=E.ekf_pad(meas))
    exp = E._between(np.broadcast_to(kf_true[2][0], kf_true[2].shape), kf_true[2])
    np.testing.assert_allclose(poses[:, :2], exp[:, :2], atol=1e-6)


# --------------------------------------------------------------------------- experiment

def test_experiment_end_to_end(tmp_path):
    folder = tmp_path / "MRCLAM_Noisy"
    write_dataset(folder, gt_robots=(1, 2), noise=0.02, seed=3)  # same structure as `synth`
    out = tmp_path / "out"
    args = argparse.Namespace(dataset=str(folder), out=str(out), rate=0.5, t_max=None, robots=None,
                                train_fraction=0.5, linear_solver="dense", no_figures=False)
    assert X.run(args) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    for k in ("ate_dead_reckoning", "ate_single_sam", "ate_ekf", "ate_csam", "landmark_rmse", "solve_s"):
        assert k in m
    assert set(m["ate_csam"]) == {"1", "2", "3"}
    assert m["ate_csam"]["3"] is None and m["robots_without_ground_truth"] == ["3"]
    assert m["noise"]["3"]["from"].startswith("pooled")
    assert m["setup"]["spurious_dropped"]["1"] == 1
    for r in ("1", "2"):
        assert 0 < m["ate_csam"][r] < m["ate_dead_reckoning"][r]
    for f in ("mrclam_csam_map.png", "mrclam_trajectories.png", "mrclam_ate.png"):
        assert (out / f).stat().st_size > 10_000


# --------------------------------------------------------------------------- real data

@pytest.mark.skipif(not REAL.exists(), reason=f"MR.CLAM Dataset 6 not found at {REAL} "
                    "(set JAXSAM_DATA to the folder holding mrclam/)")
def test_real_dataset6_loads():
    ds = load_mrclam(REAL)
    assert ds.robot_subjects == (1, 2, 3, 4, 5)
    assert ds.landmark_subjects.size == 15 and np.isfinite(ds.landmark_truth).all()
    # spurious counts against an independent parse
    bc = np.loadtxt(REAL / "Barcodes.dat", comments="#").astype(int)
    for r in ds.robots:
        raw = np.loadtxt(REAL / f"Robot{r.subject}_Measurement.dat", comments="#")
        assert r.spurious == int((~np.isin(raw[:, 1].astype(int), bc[:, 1])).sum())
        assert len(r.measurements) + r.spurious + r.self_observations == len(raw)
    # Robot 1's ground truth ends ~128 s before the others' (the README's quirk)
    ends = [r.groundtruth[-1, 0] for r in ds.robots]
    assert 100 < max(ends[1:]) - ends[0] < 160


# --------------------------------------------------------------------------- hostile folders (issue 16)

def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_missing_robot_file_is_named(synth, tmp_path):
    """A robot without its odometry file must not silently become a landmark."""
    bad = _copy(synth[0], tmp_path / "bad")
    (bad / "Robot2_Odometry.dat").unlink()
    with pytest.raises(MrclamError, match=r"Robot2_Odometry\.dat: missing \(subject 2 is in "
                                          r"Barcodes\.dat but not in Landmark_Groundtruth\.dat"):
        load_mrclam(bad)
    # all its files gone: still a robot (it is not a surveyed landmark)
    for f in bad.glob("Robot2_*"):
        f.unlink()
    with pytest.raises(MrclamError, match=r"Robot2_Odometry\.dat: missing"):
        load_mrclam(bad)
    with pytest.raises(MrclamError, match="is a landmark, not a robot"):
        load_mrclam(synth[0], robots=[1, 6])


def test_duplicate_barcode_is_an_error(synth, tmp_path):
    bad = _copy(synth[0], tmp_path / "bad")
    f = bad / "Barcodes.dat"
    f.write_text(f.read_text().replace("\t 41 \n", "\t 14 \n"))  # robot 3 gets robot 2's barcode
    with pytest.raises(MrclamError, match=r"Barcodes\.dat:7: barcode 14 listed twice \(first on line 6\)"):
        load_mrclam(bad)


def test_corrupted_first_time_is_an_error_naming_the_line(synth, tmp_path):
    """A first odometry time of 0 would make prepare() build ~6e8 keyframes."""
    bad = _copy(synth[0], tmp_path / "bad")
    f = bad / "Robot1_Odometry.dat"
    lines = f.read_text().splitlines(True)
    lines[4] = "0.0 \t 0.1 \t 0.0 \n"
    f.write_text("".join(lines))
    with pytest.raises(MrclamError, match=r"Robot1_Odometry\.dat:5: time 0 is 1\.25e\+09 s from"):
        load_mrclam(bad)
    ds = load_mrclam(bad, max_span_s=1e10)  # the guard in prepare() catches it instead
    with pytest.raises(ValueError, match="keyframes at --rate 0.5 Hz.*lower --rate or set --t-max"):
        E.prepare(ds, 0.5)


def test_header_only_measurement_file_and_bom(synth, tmp_path):
    ok = _copy(synth[0], tmp_path / "ok")
    f = ok / "Robot3_Measurement.dat"
    f.write_text("".join(f.read_text().splitlines(True)[:4]))
    b = ok / "Barcodes.dat"
    b.write_bytes(b"\xef\xbb\xbf" + b.read_bytes())  # a BOM: same answer as without
    ds = load_mrclam(ok)
    ref = load_mrclam(synth[0])
    assert ds.robot_subjects == (1, 2, 3) and ds.barcodes == ref.barcodes
    assert ds.robots[2].measurements.shape == (0, 4)
    np.testing.assert_array_equal(ds.robots[2].odometry, ref.robots[2].odometry)
    P = E.prepare(ds, 0.5)
    assert len(P["kf_t"][2]) == len(E.prepare(ref, 0.5)["kf_t"][2])
    bad = _copy(synth[0], tmp_path / "latin1")
    (bad / "Robot1_Measurement.dat").write_bytes(b"# caf\xe9\n" + (synth[0] / "Robot1_Measurement.dat").read_bytes())
    with pytest.raises(MrclamError, match=r"Robot1_Measurement\.dat:1: not UTF-8 text"):
        load_mrclam(bad)


def test_robot_that_saw_nothing_gets_dead_reckoning_and_own_sam(synth, tmp_path):
    """Every measurement spurious, and nobody sees it: own SAM = dead reckoning, no crash."""
    bad = _copy(synth[0], tmp_path / "bad")
    f = bad / "Robot3_Measurement.dat"
    rows = [ln for ln in f.read_text().splitlines(True)]
    f.write_text("".join(ln if ln.startswith("#") else " ".join([ln.split()[0], "99"] + ln.split()[2:]) + "\n"
                         for ln in rows))
    for r in (1, 2):  # the others' rows observing robot 3 (barcode 41) dropped too
        g = bad / f"Robot{r}_Measurement.dat"
        g.write_text("".join(ln for ln in g.read_text().splitlines(True) if "\t 41 \t" not in ln))
    ds = load_mrclam(bad)
    assert ds.spurious[3] == len(rows) - 4 and len(ds.robots[2].measurements) == 0
    P = E.prepare(ds, 0.5)
    meas = E.team_measurements(P)
    assert E.linked_robots(meas) == [0, 1]
    T = [len(t) for t in P["kf_t"]]
    tp, sol, *_ = E.solve_gated(meas, [NOISE] * 3, [2], "dense")
    np.testing.assert_allclose(np.asarray(sol.values.poses)[:T[2]], P["kf_local"][2], atol=1e-9)
    poses, lms = E.ekf_slam_montecarlo(meas, 2, NOISE, pad=E.mc_ekf_pad(meas))
    np.testing.assert_allclose(poses[:, :2], P["kf_local"][2][:, :2], atol=1e-9)
    assert np.isnan(lms).all()
