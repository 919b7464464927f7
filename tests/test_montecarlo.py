"""Monte Carlo consistency: chi-square bounds, EKF vs exact Kalman filter, masked SAM, runner."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxsam.horizontal.problem import Values, make_problem
from jaxsam.horizontal import factors as F
from jaxsam.horizontal.solver import LevenbergMarquardt, marginal_covariances, solve
from jaxsam.montecarlo.chi2 import anees_bounds, chi2_ppf, chi2_quantile
from jaxsam.montecarlo.ekf import ekf_slam, kalman_predict, kalman_update
from jaxsam.montecarlo.metrics import consistency_summary, pose_nees, point_nees
from jaxsam.montecarlo.runner import monte_carlo, seed_share
from jaxsam.montecarlo.sam import dead_reckoning_init, sam_at_epochs
from jaxsam.montecarlo.scenarios import SlamTrial, make_layout, make_scenario


# --- chi-square -------------------------------------------------------------------------

@pytest.mark.parametrize("dof", [1, 2, 3, 7, 40, 300, 1500, 30000])
def test_chi2_quantile_matches_scipy(dof):
    p = np.array([1e-5, 0.001, 0.025, 0.2, 0.5, 0.8, 0.975, 0.999, 1 - 1e-5])
    q = np.asarray(chi2_quantile(p, dof))
    np.testing.assert_allclose(q, stats.chi2.ppf(p, dof), rtol=1e-10)


@pytest.mark.parametrize("n,d", [(1, 3), (50, 3), (500, 2), (64, 6)])
def test_anees_bounds_match_scipy(n, d):
    lo, hi = anees_bounds(n, d)
    np.testing.assert_allclose([lo, hi], [stats.chi2.ppf(0.025, n * d) / n, stats.chi2.ppf(0.975, n * d) / n],
                               rtol=1e-10)


def test_chi2_ppf_floats_and_arrays_match_scipy():
    # the host-side quantile of the association gates and MR.CLAM's outlier gate
    q = chi2_ppf(0.999, 2)
    assert isinstance(q, float)
    assert q == pytest.approx(stats.chi2.ppf(0.999, 2), rel=1e-12)  # 13.8155...
    p, d = np.array([0.9, 0.99, 0.999]), np.array([[1], [3]])
    np.testing.assert_allclose(chi2_ppf(p, d), stats.chi2.ppf(p, d), rtol=1e-10)
    with pytest.raises(ValueError, match="0 < prob < 1"):
        chi2_ppf(1.0, 2)
    # a constant inside a jitted function too
    assert float(jax.jit(lambda x: x * chi2_ppf(0.95, 4))(1.0)) == pytest.approx(stats.chi2.ppf(0.95, 4), rel=1e-12)


def test_bounds_bad_input():
    with pytest.raises(ValueError, match="num_runs"):
        anees_bounds(0, 3)
    with pytest.raises(ValueError, match="level"):
        anees_bounds(10, 3, level=1.5)


def test_nees_closed_forms_match_solve():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3, 3))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    e = rng.normal(size=(5, 3)) * 0.1
    ref = np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])
    np.testing.assert_allclose(pose_nees(jnp.asarray(e), jnp.zeros((5, 3)), jnp.asarray(P)), ref, rtol=1e-10)
    P2 = P[:, :2, :2]
    ref2 = np.einsum("ki,ki->k", e[:, :2], np.linalg.solve(P2, e[:, :2, None])[..., 0])
    np.testing.assert_allclose(point_nees(jnp.asarray(e[:, :2]), jnp.zeros((5, 2)), jnp.asarray(P2)), ref2, rtol=1e-10)


# --- Kalman steps on a linear model against NumPy ---------------------------------------

def _numpy_kf(F, Q, H, R, m0, P0, zs):
    m, P, out = m0.copy(), P0.copy(), []
    for z in zs:
        m, P = F @ m, F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        m, P = m + K @ (z - H @ m), (np.eye(len(m)) - K @ H) @ P
        out.append((m, P))
    return out


def test_kalman_steps_equal_exact_kf():
    rng = np.random.default_rng(1)
    n, q, T = 4, 2, 15
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    Q = np.diag(rng.uniform(0.01, 0.1, n))
    H = rng.normal(size=(q, n))
    R = np.diag(rng.uniform(0.1, 0.5, q))
    zs = rng.normal(size=(T, q))
    m0, P0 = rng.normal(size=n), np.eye(n)

    def step(c, z):
        m, P = kalman_predict(c[0], c[1], F, Q)
        m, P, _ = kalman_update(m, P, z - H @ m, jnp.asarray(H), jnp.asarray(R))
        return (m, P), (m, P)

    _, (ms, Ps) = jax.lax.scan(step, (jnp.asarray(m0), jnp.asarray(P0)), jnp.asarray(zs))
    ref = _numpy_kf(F, Q, H, R, m0, P0, zs)
    np.testing.assert_allclose(ms, np.stack([r[0] for r in ref]), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Ps, np.stack([r[1] for r in ref]), rtol=1e-9, atol=1e-12)


def _linear_slam(key, K=12, M=4, repeat_first=False):
    """Heading known and noise-free: the SLAM problem is linear-Gaussian in positions.
    ``repeat_first``: every landmark is observed twice in the epoch of its first sighting
    (two independent measurements) and landmark 1 a third time."""
    lm = np.array([[2.0, 1.5], [4.0, -1.0], [6.5, 1.0], [9.0, -0.5]])[:M]
    truth = np.stack([np.arange(K) * 1.0, 0.1 * np.sin(np.arange(K)), np.zeros(K)], 1)
    d = np.hypot(lm[None, :, 0] - truth[:, None, 0], lm[None, :, 1] - truth[:, None, 1])
    vis = d < 3.0
    vis[0] = False
    p, l = np.nonzero(vis)
    if repeat_first:
        first = np.array([np.nonzero(l == i)[0][0] for i in range(M)])
        extra = np.concatenate([first, first[1:2]])
        order = np.argsort(np.concatenate([np.arange(p.size), extra]), kind="stable")
        p, l = np.concatenate([p, p[extra]])[order], np.concatenate([l, l[extra]])[order]
    layout = make_layout(np.zeros(3), lm, p, l, K, 1.0)
    k1, k2 = jax.random.split(key)
    s_inc = np.array([0.1, 0.05])
    Sig = np.diag([s_inc[0] ** 2, s_inc[1] ** 2, 0.0])
    inc_true = np.diff(truth, axis=0)
    inc = inc_true + np.concatenate([np.asarray(jax.random.normal(k1, (K - 1, 2))) * s_inc, np.zeros((K - 1, 1))], 1)
    Rz = np.array([[0.04, 0.01], [0.01, 0.02]])
    zt = lm[layout.obs_landmark] - truth[layout.obs_pose, :2]
    z = zt + np.asarray(jax.random.normal(k2, zt.shape)) @ np.linalg.cholesky(Rz).T
    trial = SlamTrial(jnp.asarray(truth), jnp.asarray(inc), jnp.asarray(np.broadcast_to(Sig, (K - 1, 3, 3))),
                      jnp.asarray(z), jnp.asarray(np.broadcast_to(Rz, (len(z), 2, 2))))
    return layout, trial, Sig, Rz


def _batch_linear_posterior(layout, trial, Sig, Rz, k):
    """NumPy information-form posterior of (p_k, landmarks seen by k) given data up to k."""
    M = layout.num_landmarks
    seen = np.nonzero(layout.first_seen <= k)[0]
    n = 2 * k + 2 * len(seen)                      # positions p_1..p_k, then landmarks
    col = {i: 2 * k + 2 * j for j, i in enumerate(seen)}
    rows, rhs, W = [], [], []
    inc = np.asarray(trial.increments)
    for j in range(k):                             # p_{j+1} - p_j = inc_j
        A = np.zeros((2, n))
        A[:, 2 * j:2 * j + 2] = np.eye(2)
        b = inc[j, :2].copy()
        if j > 0:
            A[:, 2 * (j - 1):2 * j] = -np.eye(2)
        rows.append(A), rhs.append(b), W.append(np.linalg.inv(Sig[:2, :2]))
    for o in np.nonzero(layout.obs_pose <= k)[0]:  # l - p_e = z
        e, l = layout.obs_pose[o], layout.obs_landmark[o]
        A = np.zeros((2, n))
        A[:, col[l]:col[l] + 2] = np.eye(2)
        A[:, 2 * (e - 1):2 * e] = -np.eye(2)
        rows.append(A), rhs.append(np.asarray(trial.obs_z[o])), W.append(np.linalg.inv(Rz))
    Hm = sum(A.T @ w @ A for A, w in zip(rows, W))
    g = sum(A.T @ w @ b for A, w, b in zip(rows, W, rhs))
    C = np.linalg.inv(Hm)
    x = C @ g
    lm = np.zeros((M, 2))
    lmc = np.zeros((M, 2, 2))
    for i in seen:
        lm[i] = x[col[i]:col[i] + 2]
        lmc[i] = C[col[i]:col[i] + 2, col[i]:col[i] + 2]
    return x[2 * k - 2:2 * k], C[2 * k - 2:2 * k, 2 * k - 2:2 * k], lm, lmc, seen


@pytest.mark.parametrize("fej,repeat,sequential", [(False, False, False), (True, False, False), (False, True, False),
                                                   (True, True, False), (False, True, True)])
def test_ekf_slam_on_linear_model_equals_exact_posterior(fej, repeat, sequential):
    """Also with a landmark seen several times in the epoch of its first sighting (the
    first row initialises it, the others update it: the exact posterior uses them all), and
    with the slots processed one at a time (``sequential``: exact too for a linear model)."""
    layout, trial, Sig, Rz = _linear_slam(jax.random.PRNGKey(3), repeat_first=repeat)
    if repeat:
        assert np.all(layout.slot_first.sum() == layout.num_landmarks)
        assert np.bincount(layout.obs_landmark[layout.obs_pose == layout.first_seen[layout.obs_landmark]]).min() >= 2
    M = layout.num_landmarks

    def outputs(k, st, nis, dof):
        return dict(m=st.mean, P=st.cov)

    _, out = jax.jit(lambda t: ekf_slam(layout, t, fej=fej, outputs=outputs, sequential=sequential))(trial)
    for k in (1, 4, 7, layout.num_epochs - 1):
        p, Pp, lm, lmc, seen = _batch_linear_posterior(layout, trial, Sig, Rz, k)
        m, P = np.asarray(out["m"][k - 1]), np.asarray(out["P"][k - 1])
        np.testing.assert_allclose(m[:2], p, atol=1e-10)
        np.testing.assert_allclose(P[:2, :2], Pp, atol=1e-12)
        assert abs(m[2]) < 1e-14 and abs(P[2, 2]) < 1e-14
        for i in seen:
            np.testing.assert_allclose(m[3 + 2 * i:5 + 2 * i], lm[i], atol=1e-10)
            np.testing.assert_allclose(P[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i], lmc[i], atol=1e-12)
        unseen = np.setdiff1d(np.arange(M), seen)
        assert np.all(m[3 + 2 * unseen] == 0.0)


def _dense_numpy_ekf(layout, trial, fej):
    """Textbook dense EKF SLAM in NumPy (full F, H, G matrices, one epoch at a time):
    predict; update with the landmarks seen before; augment with first sightings; update
    with further sightings in that epoch. Returns the means and covariances per epoch."""
    M = layout.num_landmarks
    n = 3 + 2 * M
    m, P = np.zeros(n), np.zeros((n, n))
    m[:3] = np.asarray(layout.x0)
    prev, first = m[:3].copy(), np.zeros((M, 2))
    inc, Sig = np.asarray(trial.increments), np.asarray(trial.increment_cov)
    Z, RZ = np.asarray(trial.obs_z), np.asarray(trial.obs_cov)
    rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    seen = np.zeros(M, bool)
    out = []

    def update(m, P, rows):
        if not rows:
            return m, P
        x = m[:3]
        H = np.zeros((2 * len(rows), n))
        nu = np.zeros(2 * len(rows))
        R = np.zeros((2 * len(rows), 2 * len(rows)))
        for r, o in enumerate(rows):
            i = layout.obs_landmark[o]
            li = m[3 + 2 * i:5 + 2 * i]
            lin = first[i] if fej else li
            Rt = rot(x[2]).T
            d = lin - x[:2]
            H[2 * r:2 * r + 2, :2] = -Rt
            H[2 * r:2 * r + 2, 2] = [-np.sin(x[2]) * d[0] + np.cos(x[2]) * d[1], -(np.cos(x[2]) * d[0] + np.sin(x[2]) * d[1])]
            H[2 * r:2 * r + 2, 3 + 2 * i:5 + 2 * i] = Rt
            nu[2 * r:2 * r + 2] = Z[o] - Rt @ (li - x[:2])
            R[2 * r:2 * r + 2, 2 * r:2 * r + 2] = RZ[o]
        S = H @ P @ H.T + R
        Kg = P @ H.T @ np.linalg.inv(S)
        m = m + Kg @ nu
        m[2] = (m[2] + np.pi) % (2 * np.pi) - np.pi
        return m, P - Kg @ S @ Kg.T

    for k in range(1, layout.num_epochs):
        x = m[:3].copy()
        c, s_ = np.cos(x[2]), np.sin(x[2])
        xn = np.array([x[0] + c * inc[k - 1, 0] - s_ * inc[k - 1, 1], x[1] + s_ * inc[k - 1, 0] + c * inc[k - 1, 1],
                       x[2] + inc[k - 1, 2]])
        xn[2] = (xn[2] + np.pi) % (2 * np.pi) - np.pi
        ref = prev if fej else x
        Fm = np.eye(n)
        Fm[0, 2], Fm[1, 2] = -(xn[1] - ref[1]), xn[0] - ref[0]
        R3 = np.eye(3)
        R3[:2, :2] = rot(x[2])
        Qm = np.zeros((n, n))
        Qm[:3, :3] = R3 @ Sig[k - 1] @ R3.T
        P = Fm @ P @ Fm.T + Qm
        m[:3] = xn
        prev = xn.copy()
        obs = list(np.nonzero(layout.obs_pose == k)[0])
        old = [o for o in obs if seen[layout.obs_landmark[o]]]
        m, P = update(m, P, old)
        rest = []
        for o in obs:
            i = layout.obs_landmark[o]
            if seen[i]:
                if o not in old:
                    rest.append(o)
                continue
            x = m[:3]
            Rw = rot(x[2])
            G = np.zeros((2, n))
            G[:, :2] = np.eye(2)
            G[:, 2] = [-np.sin(x[2]) * Z[o, 0] - np.cos(x[2]) * Z[o, 1], np.cos(x[2]) * Z[o, 0] - np.sin(x[2]) * Z[o, 1]]
            m[3 + 2 * i:5 + 2 * i] = x[:2] + Rw @ Z[o]
            first[i] = m[3 + 2 * i:5 + 2 * i]
            GP = G @ P
            P[3 + 2 * i:5 + 2 * i, :] = GP
            P[:, 3 + 2 * i:5 + 2 * i] = GP.T
            P[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i] = GP @ G.T + Rw @ RZ[o] @ Rw.T
            seen[i] = True
        m, P = update(m, P, rest)
        out.append((m.copy(), P.copy()))
    return out


@pytest.mark.parametrize("sequential", [False, True])
def test_ekf_gate_rejects_an_outlier_and_nothing_else(tiny_bailey, sequential):
    """One re-observation moved 10 m: the gated EKF equals the ungated EKF run without that
    row (the gate, the 1 - 1e-9 quantile, rejects nothing else of a consistent simulation)."""
    sc, trial = tiny_bailey
    L = sc.layout
    o = int(np.flatnonzero(L.obs_pose > L.first_seen[L.obs_landmark])[5])   # a re-observation
    bad = trial._replace(obs_z=trial.obs_z.at[o].add(jnp.array([10.0, 0.0])))
    keep = np.arange(L.obs_pose.size) != o
    L2 = make_layout(L.x0, L.landmarks, L.obs_pose[keep], L.obs_landmark[keep], L.num_epochs, L.dt)
    assert L2.num_landmarks == L.num_landmarks
    ref_trial = trial._replace(obs_z=trial.obs_z[keep], obs_cov=trial.obs_cov[keep])
    fin = lambda lay, t, g: ekf_slam(lay, t, sequential=sequential, gate=g)[0].mean  # noqa: E731
    gate = chi2_ppf(1 - 1e-9, 2)                                            # 41.4, a float
    gated = jax.jit(lambda t: fin(L, t, gate))(bad)
    np.testing.assert_allclose(gated, jax.jit(lambda t: fin(L2, t, None))(ref_trial), rtol=0, atol=1e-10)
    assert np.max(np.abs(np.asarray(jax.jit(lambda t: fin(L, t, None))(bad)) - np.asarray(gated))) > 0.05


@pytest.fixture(scope="module")
def tiny_bailey():
    sc = make_scenario("bailey", max_epochs=40)
    return sc, jax.jit(sc.simulate)(jax.random.PRNGKey(4))


@pytest.mark.parametrize("fej", [False, True])
@pytest.mark.parametrize("repeat", [False, True])
def test_ekf_equals_dense_numpy_ekf(tiny_bailey, fej, repeat):
    """The gather/scatter EKF equals the dense textbook EKF on a small Bailey case to 1e-10
    (``repeat``: every observation of one epoch in three duplicated, as repeated sightings)."""
    sc, trial = tiny_bailey
    L = sc.layout
    if repeat:
        rng = np.random.default_rng(0)
        dup = np.sort(rng.choice(L.obs_pose.size, L.obs_pose.size // 3, replace=False))
        idx = np.sort(np.concatenate([np.arange(L.obs_pose.size), dup]), kind="stable")
        L = make_layout(L.x0, L.landmarks, L.obs_pose[idx], L.obs_landmark[idx], L.num_epochs, L.dt)
        z = trial.obs_z[idx] + 0.01 * jnp.asarray(rng.normal(size=(idx.size, 2)))
        trial = trial._replace(obs_z=z, obs_cov=trial.obs_cov[idx])
    out = jax.jit(lambda t: ekf_slam(L, t, fej=fej, outputs=lambda k, st, a, b: (st.mean, st.cov))[1])(trial)
    ref = _dense_numpy_ekf(L, trial, fej)
    np.testing.assert_allclose(out[0], np.stack([r[0] for r in ref]), rtol=0, atol=1e-10)
    np.testing.assert_allclose(out[1], np.stack([r[1] for r in ref]), rtol=0, atol=1e-10)
    assert np.max(np.abs(out[1])) > 1e-3   # not trivially zero


def test_make_layout_one_first_sighting_per_landmark():
    """A landmark seen twice in its first epoch has exactly one first-sighting slot (the
    first row); the other is a repeat that the EKF applies as an update."""
    from jaxsam.montecarlo.ekf import repeat_slots
    L = make_layout(np.zeros(3), np.array([[1.0, 0.0], [2.0, 1.0], [5.0, 5.0]]),
                    [1, 1, 1, 2, 2, 2], [0, 1, 0, 1, 2, 2], 4, 1.0)
    np.testing.assert_array_equal(L.first_seen, [1, 1, 2])
    np.testing.assert_array_equal(L.slot_first[1], [True, True, False])
    np.testing.assert_array_equal(L.slot_first[2], [False, True, False])
    np.testing.assert_array_equal(repeat_slots(L)[1], [False, False, True])
    np.testing.assert_array_equal(repeat_slots(L)[2], [False, False, True])
    assert L.slot_first.sum() == L.num_landmarks
    init = dead_reckoning_init(L, SlamTrial(jnp.zeros((4, 3)), jnp.zeros((3, 3)), jnp.zeros((3, 3, 3)),
                                            jnp.arange(12.0).reshape(6, 2), jnp.zeros((6, 2, 2))))
    np.testing.assert_allclose(init.points, [[0.0, 1.0], [2.0, 3.0], [8.0, 9.0]])   # rows 0, 1, 4


def test_linear_gaussian_nees_averages_to_dimension():
    """A correctly specified linear-Gaussian model (constant velocity, position fixes):
    ANEES over N runs stays within the chi-square bounds of N * 4 dof."""
    dt, T, N = 0.5, 25, 400
    Fm = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    Q = np.diag([1e-3, 1e-3, 2e-2, 2e-2])
    H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    R = np.diag([0.3, 0.2])
    P0 = np.diag([1.0, 1.0, 0.5, 0.5])
    Lq, Lr, L0 = (np.linalg.cholesky(a) for a in (Q, R, P0))

    def run(key):
        k0, kq, kr = jax.random.split(key, 3)
        x0 = L0 @ jax.random.normal(k0, (4,))

        def step(c, ks):
            x, m, P, mb, Pb = c
            x = Fm @ x + Lq @ jax.random.normal(ks[0], (4,))
            z = H @ x + Lr @ jax.random.normal(ks[1], (2,))
            m, P = kalman_predict(m, P, Fm, Q)
            m, P, _ = kalman_update(m, P, z - H @ m, jnp.asarray(H), jnp.asarray(R))
            mb, Pb = kalman_predict(mb, Pb, Fm, Q / 4)        # over-confident filter
            mb, Pb, _ = kalman_update(mb, Pb, z - H @ mb, jnp.asarray(H), jnp.asarray(R / 4))
            e, eb = x - m, x - mb
            return (x, m, P, mb, Pb), (e @ jnp.linalg.solve(P, e), eb @ jnp.linalg.solve(Pb, eb))

        ks = jnp.stack([jax.random.split(kq, T), jax.random.split(kr, T)], 1)
        P0j = jnp.asarray(P0)
        _, (nees, nees_bad) = jax.lax.scan(step, (x0, jnp.zeros(4), P0j, jnp.zeros(4), P0j), ks)
        return dict(nees=nees, nees_bad=nees_bad)

    res = monte_carlo(run, jax.random.PRNGKey(11), N, batch_per_device=200, progress=False)
    a = res["nees"].mean(0)
    assert a.shape == (T,)
    lo99, hi99 = (stats.chi2.ppf([0.005, 0.995], N * 4) / N)
    assert lo99 < a.mean() < hi99          # time average: within one step's 99% spread
    lo, hi = anees_bounds(N, 4)
    assert np.mean((a >= lo) & (a <= hi)) >= 0.8
    # the same bounds catch an over-confident filter
    assert np.mean(res["nees_bad"].mean(0) > hi) > 0.9


# --- runner -----------------------------------------------------------------------------

def test_seed_share_partitions():
    parts = [seed_share(10, p, 3) for p in range(3)]
    np.testing.assert_array_equal(np.concatenate(parts), np.arange(10))
    with pytest.raises(ValueError, match="process_index"):
        seed_share(10, 3, 3)


@pytest.fixture(scope="module")
def tiny_csam():
    return make_scenario("csam", num_steps=30)


def test_runner_independent_of_batch_and_process_split(tiny_csam):
    from jaxsam.montecarlo.estimators import make_trial_fn
    fn = make_trial_fn(tiny_csam, "ekf")
    key = jax.random.PRNGKey(5)
    full = monte_carlo(fn, key, 6, batch_per_device=4, progress=False, chunk=1)
    parts = [monte_carlo(fn, key, 6, batch_per_device=3, progress=False, process_index=p, process_count=2,
                         gather=False, chunk=1) for p in range(2)]
    wide = monte_carlo(fn, key, 6, batch_per_device=6, progress=False)     # one vmap of 6
    for name in ("nees_pose", "nees_landmarks", "ate", "nis"):
        # the same vmap width per run: bitwise; another width: equal to rounding
        np.testing.assert_array_equal(np.concatenate([p[name] for p in parts]), full[name])
        np.testing.assert_allclose(wide[name], full[name], rtol=1e-9, atol=1e-12)
    assert full["nees_pose"].shape == (6, 29)
    with pytest.raises(ValueError, match="num_runs"):
        monte_carlo(fn, key, 0)


_SHARD_SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    import jaxsam
    from jaxsam.montecarlo.scenarios import make_scenario
    from jaxsam.montecarlo.estimators import make_trial_fn
    from jaxsam.montecarlo.runner import monte_carlo
    assert len(jax.devices()) == 2, jax.devices()
    sc = make_scenario("csam", num_steps=25)
    fn = make_trial_fn(sc, "fej")
    key = jax.random.PRNGKey(7)
    one = monte_carlo(fn, key, 6, batch_per_device=2, devices=jax.devices()[:1], progress=False)
    two = monte_carlo(fn, key, 6, batch_per_device=2, progress=False)
    out = {k: [np.asarray(one[k]).tolist(), np.asarray(two[k]).tolist()] for k in ("nees_pose", "ate", "nis")}
    print("RESULT" + json.dumps(out))
""")


def test_sharded_over_two_host_devices_equals_unsharded(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT], env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    line = [s for s in p.stdout.splitlines() if s.startswith("RESULT")][0]
    out = json.loads(line[len("RESULT"):])
    for k, (a, b) in out.items():
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=k)
        assert np.all(np.isfinite(a))


# --- SAM --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_huang():
    sc = make_scenario("huang", max_epochs=24)
    trial = jax.jit(sc.simulate)(jax.random.PRNGKey(2))
    return sc, trial


def test_masked_sam_equals_truncated_problem(tiny_huang):
    sc, trial = tiny_huang
    L = sc.layout
    t = 14
    est = jax.jit(lambda tr: sam_at_epochs(L, tr, np.array([t, L.num_epochs - 1])))(trial)
    # the truncated problem, built directly: poses 0..t, landmarks seen by t
    seen = np.nonzero(L.first_seen <= t)[0]
    ren = -np.ones(L.num_landmarks, int)
    ren[seen] = np.arange(seen.size)
    obs = np.nonzero(L.obs_pose <= t)[0]
    from jaxsam.montecarlo.sam import _between_cov
    cov = jax.vmap(_between_cov)(trial.increments[:t], trial.increment_cov[:t])
    groups = [F.between_factors(np.arange(t), np.arange(1, t + 1), trial.increments[:t], covariance=cov),
              F.point_factors(L.obs_pose[obs], ren[L.obs_landmark[obs]], trial.obs_z[obs],
                              covariance=trial.obs_cov[obs])]
    prob = make_problem(t + 1, seen.size, groups, fixed_poses=[0])
    init = dead_reckoning_init(L, trial)
    sol = solve(prob, Values(init.poses[:t + 1], init.points[seen]),
                LevenbergMarquardt(max_iters=60, rtol=1e-14, atol=1e-14))
    assert int(sol.status) == 0
    pc, lc = marginal_covariances(prob, sol.values, poses=[t], points=np.arange(seen.size))
    np.testing.assert_allclose(est.pose[0], sol.values.poses[t], atol=1e-7)
    np.testing.assert_allclose(est.landmarks[0][seen], sol.values.points, atol=1e-7)
    np.testing.assert_allclose(est.pose_cov[0], pc[0], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(est.landmark_cov[0][seen], lc, rtol=1e-6, atol=1e-12)
    # landmarks not yet seen stay at their initial value
    unseen = np.setdiff1d(np.arange(L.num_landmarks), seen)
    np.testing.assert_allclose(est.landmarks[0][unseen], init.points[unseen], atol=1e-9)


@pytest.mark.slow
def test_masked_sam_chain_solver_equals_dense(tiny_huang):
    pytest.importorskip("jaxsam.horizontal.structured")
    from jaxsam.montecarlo.sam import default_linear_solver
    sc, trial = tiny_huang
    L = sc.layout
    ep = np.array([9, L.num_epochs - 1])
    d = jax.jit(lambda tr: sam_at_epochs(L, tr, ep))(trial)
    ls = default_linear_solver(L, "chain")
    c = jax.jit(lambda tr: sam_at_epochs(L, tr, ep, linear_solver=ls))(trial)
    np.testing.assert_allclose(c.pose, d.pose, atol=1e-8)
    np.testing.assert_allclose(c.pose_cov, d.pose_cov, rtol=1e-7, atol=1e-14)
    np.testing.assert_allclose(c.landmark_cov, d.landmark_cov, rtol=1e-7, atol=1e-14)


def test_summary_fraction_and_bounds():
    rng = np.random.default_rng(0)
    nees = rng.chisquare(3, size=(200, 50))
    s = consistency_summary(nees)
    lo, hi = anees_bounds(200, 3)
    assert s["bounds_pose"] == (lo, hi)
    assert s["fraction_of_steps_inside_bounds"] == np.mean((nees.mean(0) >= lo) & (nees.mean(0) <= hi))
    s2 = consistency_summary(1.5 * nees)   # over-confident by 1.5x: mostly above the bound
    assert s2["fraction_of_steps_above_upper"] > 0.9


def test_layout_validation():
    with pytest.raises(ValueError, match="sorted"):
        make_layout(np.zeros(3), np.zeros((2, 2)), [2, 1], [0, 1], 4, 1.0)
    with pytest.raises(ValueError, match="epochs must be in"):
        make_layout(np.zeros(3), np.zeros((2, 2)), [0, 1], [0, 1], 4, 1.0)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("nope")


def test_consistency_command_tiny(tmp_path):
    from jaxsam.cli import main
    rc = main(["consistency", "--scenario", "csam", "--epochs", "20", "--runs", "4", "--batch", "2",
               "--sam-runs", "2", "--sam-mode", "grid", "--sam-steps", "2", "--sam-batch", "2", "--no-progress",
               "--linear-solver", "dense", "--out", str(tmp_path)])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    for est in ("ekf", "fej", "sam"):
        for k in ("anees_pose_final", "fraction_of_steps_inside_bounds", "ate", "runs_per_s"):
            assert k in m[est] and m[est][k] is not None, (est, k)
        assert 0.0 <= m[est]["fraction_of_steps_inside_bounds"] <= 1.0
        assert 0.0 < m[est]["ate"] < 1.0
    for f in ("nees_pose.png", "nees_landmarks.png", "heading.png", "scenario.png"):
        assert (tmp_path / f).stat().st_size > 1000
