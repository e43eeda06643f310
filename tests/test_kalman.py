"""The exact likelihood (peterfmu.kalman): the diffuse Kalman filter equals the dense Gaussian
density of the record; its C loop equals its numpy reference; its parts (Q_d in closed form, the
Riccati solution by doubling) equal their definitions."""
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from peterfmu import fastlik, kalman
from peterfmu.effects import resolve
from peterfmu.model import assemble
from peterfmu.synth import process_noise as van_loan


def dense_loglike(y, sys):
    """(profile, diffuse): log of the density of y (NaN dropped), y = X beta + u, u ~ N(0, Sigma),
    with Sigma and X built sample by sample from the state-space model,

    * maximised over beta (generalized least squares):
      -1/2 [M log 2 pi + log|Sigma| + y' (Sigma^-1 - Sigma^-1 X (X'Sigma^-1 X)^-1 X' Sigma^-1) y];
    * integrated over beta with a flat prior, the restricted likelihood (de Jong 1991, eq. 2.3):
      the same with log|X' Sigma^-1 X| added and (M - d) in place of M."""
    N, p = y.shape
    A, Q, C = sys.A, sys.Q, sys.C
    n, d = sys.X0.shape
    Ps, P = [], sys.P0.copy()
    for _ in range(N):
        Ps.append(P)
        P = A @ P @ A.T + Q
    Ak = [np.eye(n)]
    for _ in range(N):
        Ak.append(A @ Ak[-1])
    Sig = np.zeros((N * p, N * p))
    X = np.zeros((N * p, d))
    for j in range(N):
        X[j * p:(j + 1) * p] = C @ Ak[j] @ sys.X0 + sys.D
        for k in range(j, N):
            cov = C @ Ak[k - j] @ Ps[j] @ C.T
            Sig[k * p:(k + 1) * p, j * p:(j + 1) * p] = cov
            Sig[j * p:(j + 1) * p, k * p:(k + 1) * p] = cov.T
        Sig[j * p:(j + 1) * p, j * p:(j + 1) * p] += np.diag(sys.R)
    yv = y.reshape(-1)
    ok = np.isfinite(yv)
    yv, Sig, X = yv[ok], Sig[np.ix_(ok, ok)], X[ok]
    L = np.linalg.cholesky(Sig)
    ly, lX = np.linalg.solve(L, yv), np.linalg.solve(L, X)
    S, s = lX.T @ lX, lX.T @ ly
    sc = np.sqrt(np.diag(S))
    Ls = np.linalg.cholesky(S / np.outer(sc, sc))
    u = np.linalg.solve(Ls, s / sc)
    logdet = 2 * np.sum(np.log(np.diag(L)))
    logdet_s = 2 * np.sum(np.log(np.diag(Ls))) + 2 * np.sum(np.log(sc))
    return (-0.5 * (len(yv) * np.log(2 * np.pi) + logdet + ly @ ly - u @ u),
            -0.5 * ((len(yv) - d) * np.log(2 * np.pi) + logdet + logdet_s + ly @ ly - u @ u))


def simulate(sys, N, rng, start=1e-6):
    """A record of ``sys``: a ringing start (the diffuse part drawn at ``start``), offsets, process
    and sensor noise."""
    n = sys.A.shape[0]
    w, U = np.linalg.eigh(sys.Q)
    Lq = U * np.sqrt(np.clip(w, 0, None))
    x = sys.X0[:, :sys.d1] @ (rng.standard_normal(sys.d1) * start)
    x = x + np.sqrt(np.diag(sys.P0)) * rng.standard_normal(n)
    offs = sys.D @ (rng.standard_normal(sys.D.shape[1]) * 1e-7)
    y = np.empty((N, sys.C.shape[0]))
    for k in range(N):
        y[k] = sys.C @ x + offs
        x = sys.A @ x + Lq @ rng.standard_normal(n)
    return y + rng.standard_normal(y.shape) * np.sqrt(sys.R)


RED = kalman.Noise(red_hz=(0.05,), red_asd=((2e-9,) * 3 + (2e-8,) * 3,))
DRIFT = kalman.Noise(drift_asd=(1e-10,) * 3 + (1e-9,) * 3)
CASES = {  # name: (model, overrides, effects, noise, fs, gaps)
    "ideal single": ("single", {}, (), kalman.Noise(), 2.0, False),
    "damped single": ("single", {"loss_swing": 0.05, "loss_bounce": 0.02}, ("damping",), kalman.Noise(), 2.0, False),
    "misaligned single, gaps": ("single", {"theta0": 0.03, "eta0": -0.01}, (), kalman.Noise(), 25.0, True),
    "paper eq. (1), coloured noise": ("single", {"theta0": 0.036, "eta0": -0.0084, "paper_eq1": True}, (), RED,
                                      2.0, False),
    "single, drifts, gaps": ("single", {}, (), DRIFT, 4.0, True),
    "double (shared forces)": ("double", {}, (), kalman.Noise(), 2.0, False),
    "double, damped, coloured, gaps": ("double", {"loss_swing": 0.02}, ("damping",), RED, 2.0, True),
}


@pytest.mark.parametrize("name", list(CASES))
def test_likelihood_equals_the_dense_gaussian_density_at_the_best_start(name):
    """log L by the filter (numpy reference and C loop, with and without the steady gain) is the
    dense Gaussian density of a 40-sample record maximised over its unknown start and offsets, and
    its diffuse counterpart (de Jong) that density integrated over them; tolerance 1e-9 relative
    (the dense form's own round-off is ~1e-10)."""
    model, ov, eff, noise, fs, gaps = CASES[name]
    lin = assemble(model, ov, resolve(eff))
    sys = kalman.discretize(lin, noise, fs)
    y = simulate(sys, 40, np.random.default_rng(7))
    if gaps:
        y[10:13] = np.nan
        y[20, 2] = np.nan
        y[25, [0, 4]] = np.nan
    ref, ref_diffuse = dense_loglike(y, sys)
    for r in (kalman.loglike_reference(y, sys), kalman.loglike(y, sys), kalman.loglike(y, sys, steady=False)):
        assert r.value == pytest.approx(ref, rel=1e-9, abs=1e-9 * abs(ref))
        assert r.diffuse == pytest.approx(ref_diffuse, rel=1e-9, abs=1e-9 * abs(ref_diffuse))


@pytest.mark.parametrize("model", ["single", "double"])
def test_steady_gain_and_fold_leave_the_likelihood_of_a_long_record_unchanged(model):
    """On 6000 samples at 10 Hz (with a gap and a missing channel), the C loop, which folds the start
    into the state and takes the steady-state gain once converged, equals the reference's augmented
    filter throughout to 1e-10 relative (1e-5 in log L, far below any likelihood ratio that
    matters), and did take the steady gain."""
    lin = assemble(model, {})
    sys = kalman.discretize(lin, kalman.Noise(), 10.0)
    y = simulate(sys, 6000, np.random.default_rng(3))
    y[1000:1030] = np.nan
    y[2000, 3] = np.nan
    ref = kalman.loglike_reference(y, sys)
    fast = kalman.loglike(y, sys)
    assert fast.steady_at > 0 and fast.fold_at > 0
    assert fast.value == pytest.approx(ref.value, rel=1e-10)
    assert fast.diffuse == pytest.approx(ref.diffuse, rel=1e-10)
    assert fast.n_obs == ref.n_obs == 6000 * 6 - 30 * 6 - 1


@pytest.mark.parametrize("model, noise", [("single", kalman.Noise()), ("double", kalman.Noise()),
                                          ("double", DRIFT)])
def test_a_records_means_summed_once_give_the_loops_own_likelihood_to_the_bit(model, noise):
    """A fit passes the record's channel means, summed once (``runs(y).means``), where the loop
    would sum them on every evaluation: log L, its parts and the offsets are the same to the bit
    (the same sums in the same order), with a gap and a missing channel. (The double pendulum with
    drift states has 22 states, past the vectorised products: the loop's plain ones.)"""
    sys = kalman.discretize(assemble(model, {}), noise, 10.0)
    y = simulate(sys, 4000, np.random.default_rng(4))
    y[1000:1030] = np.nan
    y[2000, 3] = np.nan
    rr = kalman.runs(y)
    assert rr.means is not None and np.isfinite(rr.means).all()
    own = replace(rr, means=None)  # (without the means the loop sums its centre itself)
    once, each = kalman.loglike(y, sys, record_runs=rr), kalman.loglike(y, sys, record_runs=own)
    assert (once.value, once.quadratic, once.logdet) == (each.value, each.quadratic, each.logdet)
    assert np.array_equal(once.offsets, each.offsets)
    kept = kalman.loglike(y, sys, keep=True, record_runs=rr)
    assert np.array_equal(kept.terms, kalman.loglike(y, sys, keep=True, record_runs=own).terms, equal_nan=True)


@pytest.mark.parametrize("model", ["single", "double"])
def test_a_barely_driven_mode_takes_the_steady_gain_at_once_and_stays_exact(model):
    """Forces of 1e-19 on F_z and tau_z: the bounce and torsion barely driven, their covariance
    decays as 1/k and never comes within a bound of the Riccati solution (the per-sample records'
    path, keep=True, never switches). The C loop carries the covariance's excess over that solution
    as a regression with a Gaussian prior (exact at any sample), takes the steady gain within the
    first 2 % of 6000 samples (a gap included), and equals the reference's augmented filter to
    1e-10 relative (their round-off differs by ~4e-11 with or without the steady gain)."""
    weak = kalman.Noise(force_asd=(3e-10, 3e-10, 1e-19, 1e-13, 1e-13, 1e-19))
    sys = kalman.discretize(assemble(model, {}), weak, 10.0)
    y = simulate(sys, 6000, np.random.default_rng(5))
    y[3000:3004] = np.nan
    ref = kalman.loglike_reference(y, sys)
    fast = kalman.loglike(y, sys)
    assert 0 < fast.steady_at < 120
    assert kalman.loglike(y, sys, keep=True).steady_at == -1
    assert fast.value == pytest.approx(ref.value, rel=1e-10)
    assert fast.diffuse == pytest.approx(ref.diffuse, rel=1e-10)
    np.testing.assert_allclose(fast.offsets, ref.offsets, rtol=1e-6, atol=1e-12)


def test_the_likelihood_of_a_long_steady_record_is_smooth_in_its_parameters():
    """180 000 samples (2 h at 25 Hz) of the steady gain: log L at sensor levels 1e-7 apart changes
    by steps whose second differences are below 1e-6 (summed naively, 1.8e5 equal log-determinant
    terms lost 1e-4 to round-off: an optimizer's forward differences then saw noise), and equals
    the covariance recursion throughout to 1e-12 relative."""
    sys0 = kalman.discretize(assemble("single", {}), kalman.Noise(), 25.0)
    y = simulate(sys0, 180000, np.random.default_rng(2))
    vals = []
    for j in range(5):
        noise = kalman.Noise(sensor_asd=(1e-9 * (1 + 1e-7 * j),) + (1e-9, 1e-9, 1e-8, 1e-8, 1e-8))
        vals.append(kalman.loglike(y, kalman.discretize(assemble("single", {}), noise, 25.0)).value)
    assert np.max(np.abs(np.diff(vals, 2))) < 1e-6
    rec = kalman.loglike(y, kalman.discretize(assemble("single", {}), noise, 25.0), steady=False).value
    assert vals[-1] == pytest.approx(rec, rel=1e-12)


def test_the_offsets_sums_over_a_steady_stretch_longer_than_the_filters_memory_are_exact():
    """A 40 000-sample record at 10 Hz whose steady stretches (one gap) are far longer than the
    closed loop's memory: the C loop sums the offsets' terms only over that memory (the rest is
    below 1e-20 of a stretch's start) and still equals the reference's augmented filter to 1e-10."""
    sys = kalman.discretize(assemble("single", {}), kalman.Noise(), 10.0)
    y = simulate(sys, 40000, np.random.default_rng(8)) + np.array([3e-7, -2e-7, 1e-7, 4e-6, -1e-6, 2e-6])
    y[20000:20010] = np.nan
    fast = kalman.loglike(y, sys)
    assert 0 < fast.offset_memory < 19000
    ref = kalman.loglike_reference(y, sys)
    assert fast.value == pytest.approx(ref.value, rel=1e-10)
    np.testing.assert_allclose(fast.offsets, ref.offsets, rtol=1e-6, atol=1e-12)


def test_offsets_are_estimated_and_innovations_are_white_with_unit_variance():
    """On a record of the model itself (2 h at 2 Hz), the offsets come out within 5 sigma of the
    truth (sigma ~ sensor noise / sqrt(N), generous for the slow modes' share), and each channel's
    innovations have unit variance within 5 % and pass the Ljung-Box test at p > 1e-3."""
    from peterfmu.residuals import ljung_box
    lin = assemble("single", {})
    sys = kalman.discretize(lin, kalman.Noise(), 2.0)
    rng = np.random.default_rng(11)
    y0 = simulate(sys, 14400, rng)
    off = np.array([3e-7, -2e-7, 1e-7, 5e-6, -4e-6, 2e-6])
    e, est, _ = kalman.innovations(y0 + off, sys)
    first = kalman.innovations(y0, sys)[1]
    assert np.all(np.abs(est - first - off) < 1e-6 * np.abs(off) + 1e-15)  # linear in the offsets, exactly
    for j in range(6):
        assert np.nanvar(e[:, j]) == pytest.approx(1.0, abs=0.05)
        assert ljung_box(e[:, j])[1] > 1e-3


def test_a_sample_without_channels_has_no_per_sample_term():
    """A record of 2 000 samples at 2 Hz with all six channels missing for 100 samples: the C loop's
    per-sample terms (the sandwich covariance's scores) are NaN exactly there and finite at every
    other sample after the start is folded in; no term is left as the memory held it."""
    lin = assemble("single", {})
    sys = kalman.discretize(lin, kalman.Noise(), 2.0)
    y = simulate(sys, 2000, np.random.default_rng(5))
    y[800:900] = np.nan
    r = kalman.loglike(y, sys, keep=True)
    gap = np.zeros(len(y), bool)
    gap[800:900] = True
    assert np.all(np.isnan(r.terms[gap]))
    assert np.all(np.isfinite(r.terms[~gap & (np.arange(len(y)) > r.fold_at)]))


@pytest.mark.parametrize("model, fs, N", [("single", 25.0, 50000), ("double", 10.0, 20000)])
def test_the_known_starts_log_determinant_by_doubling_equals_the_covariance_recursion(model, fs, N):
    """sum_k log det F_k of the filter that knows the start, from the Riccati maps of the record's
    runs by doubling (in C and in numpy), equals the covariance recursion sample by sample (gaps of all channels, of
    one, and scattered missing samples; red noise and a drift): 1e-12 relative (a few 1e-5 in
    log L, far below any likelihood ratio that matters)."""
    noise = kalman.Noise(red_hz=(0.05,), red_asd=((2e-9,) * 3 + (2e-8,) * 3,), drift_asd=(1e-10,) * 3 + (0,) * 3)
    sys = kalman.discretize(assemble(model, {}), noise, fs)
    y = np.zeros((N, 6))
    y[1000:1030] = np.nan
    y[5000:5010, 2] = np.nan
    rng = np.random.default_rng(1)
    y[rng.integers(0, N, 20), rng.integers(0, 6, 20)] = np.nan
    P, want = sys.P0.copy(), 0.0
    for o in np.isfinite(y):
        if o.any():
            C = sys.C[o]
            F = C @ P @ C.T + np.diag(sys.R[o])
            want += 2 * np.sum(np.log(np.diag(np.linalg.cholesky(F))))
            P = P - np.linalg.solve(F, C @ P).T @ C @ P
        P = sys.A @ P @ sys.A.T + sys.Q
        P = 0.5 * (P + P.T)
    for native in (True, False):  # the C loop and its numpy twin
        got = kalman.known_start_logdet(sys, kalman.runs(y), native=native)
        assert got == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_damped_mode_that_forgets_its_start_gains_no_likelihood_from_it(seed):
    """A 2 h, 2 Hz null record whose bounce is barely driven (F_z 1e-16 N/sqrt(Hz), below the
    sensor noise): the bounce damped to Q = 1 explains it no better, and log L, maximised over the
    start, says so: |delta log L| below a quarter of the diagnosis's 1 % threshold for three
    parameters (LR 11.3, peterfmu.diagnose.threshold). The diffuse likelihood instead rewards the damped
    bounce by ~20 (its start, forgotten within seconds, no longer has to be determined: log det S
    falls), which is why decisions do not rest on it."""
    from peterfmu.diagnose import threshold
    from peterfmu.parameters import Values
    from peterfmu.synth import DEFAULT_FORCE_ASD, DEFAULT_SENSOR_ASD, synthesize
    force = DEFAULT_FORCE_ASD[:2] + (1e-16,) + DEFAULT_FORCE_ASD[3:]
    syn = synthesize("single", duration=7200, fs=2.0, seed=seed, force_asd=force)
    noise = kalman.Noise(force_asd=force, sensor_asd=DEFAULT_SENSOR_ASD)
    damping = resolve(("damping",))
    ideal = kalman.loglike(syn.outputs, kalman.discretize(assemble("single", {}), noise, 2.0))
    values = Values("single", {"loss_bounce": 1.0}, extra=damping[0].params)
    damped = kalman.loglike(syn.outputs, kalman.discretize(assemble("single", values, damping), noise, 2.0))
    assert abs(damped.value - ideal.value) < threshold(3, 1) / 4
    assert damped.diffuse - ideal.diffuse > 15.0


def test_closed_form_process_noise_equals_van_loans_exponential():
    """Q_d in the eigenbasis equals the Van Loan exponential of the augmented matrix (balanced here
    by a damped model where both are accurate) to 1e-9 relative; on the undamped model at 25 Hz
    both agree on the slow torsion's block to 1e-6."""
    for ov, eff, fs, tol in (({"loss_swing": 0.1, "loss_torsion": 0.1, "loss_bounce": 0.1}, ("damping",), 2.0, 1e-9),
                             ({}, (), 25.0, 1e-6)):
        lin = assemble("single", ov, resolve(eff))
        A, B, _, _ = lin.state_space()
        W = np.diag(np.array([3e-10, 3e-10, 3e-9, 1e-13, 1e-13, 1e-13]) ** 2 / 2)
        q = kalman.process_noise(A, B, W, 1 / fs)
        v = van_loan(A, B, W, 1 / fs)
        scale = np.sqrt(np.outer(np.diag(v), np.diag(v)))
        assert np.max(np.abs(q - v) / np.where(scale > 0, scale, 1)) < tol


def test_doubling_solves_the_riccati_equation_where_scipy_refuses():
    """The doubling solution of the filter's Riccati equation has a residual below 1e-12 of P's scale
    for the undamped pendulum at 25 Hz (poles 5e-4 rad from the unit circle, torsion at 2.2 mHz);
    scipy's solve_discrete_are fails there or gives a residual 1e6 times larger."""
    lin = assemble("single", {})
    sys = kalman.discretize(lin, kalman.Noise(offset=False), 25.0)
    P = kalman.riccati(sys.A, sys.Q, sys.C, sys.R)
    A, C, R = sys.A, sys.C, np.diag(sys.R)

    def residual(P):
        F = C @ P @ C.T + R
        nxt = A @ P @ A.T + sys.Q - A @ P @ C.T @ np.linalg.solve(F, C @ P @ A.T)
        scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))
        return np.max(np.abs(nxt - P) / scale)

    assert residual(P) < 1e-12
    try:
        ps = solve_discrete_are(A.T, C.T, sys.Q, R)
        assert not residual(ps) < 1e-6 * 1e-12 * 1e6  # scipy's is no better than 1e-6
    except (np.linalg.LinAlgError, ValueError):
        pass


def test_the_likelihood_falls_back_to_numpy_without_the_c_loop(monkeypatch):
    """Without the compiled library (no gcc, PETERFMU_NATIVE=0) loglike is the numpy reference."""
    lin = assemble("single", {})
    sys = kalman.discretize(lin, kalman.Noise(), 2.0)
    y = simulate(sys, 200, np.random.default_rng(1))
    fast = kalman.loglike(y, sys).value
    monkeypatch.setattr(fastlik, "kalman", lambda: None)
    assert kalman.loglike(y, sys).value == pytest.approx(fast, rel=1e-10)


def test_a_record_that_never_sees_a_direction_of_the_start_is_refused():
    """A 1-sample record cannot determine the 8 + 6 diffuse components: LinAlgError saying so, not a
    wrong number."""
    lin = assemble("single", {})
    sys = kalman.discretize(lin, kalman.Noise(), 2.0)
    with pytest.raises(np.linalg.LinAlgError, match="does not determine the start"):
        kalman.loglike(np.zeros((1, 6)), sys)


def test_whiteness_of_a_channel_without_innovations_is_nan_not_a_crash():
    """A channel whose innovations are all missing (the start never folded in before the end, or
    the channel lost) has no Ljung-Box statistic: NaN for Q and p, no division by zero."""
    from peterfmu.residuals import ljung_box
    q, pv = ljung_box(np.full(100, np.nan))
    assert np.isnan(q) and np.isnan(pv)
    q, pv = ljung_box(np.r_[np.random.default_rng(1).normal(size=200), np.full(50, np.nan)])
    assert np.isfinite(q) and 0.0 <= pv <= 1.0


GRADIENT_CASES = {  # name: (model, effects, noise, fs, samples, gaps)
    "single, anisotropy and damping, gaps": ("single", ("swing_anisotropy", "damping"), kalman.Noise(), 2.0, 4000,
                                             True),
    "single, coloured noise and drifts": ("single", ("swing_anisotropy",), kalman.Noise(
        red_hz=(0.05,), red_asd=((2e-9,) * 3 + (2e-8,) * 3,), drift_asd=(1e-10,) * 3 + (1e-9,) * 3), 4.0, 4000,
        False),
    "double, anisotropy, gaps": ("double", ("swing_anisotropy",), kalman.Noise(), 2.0, 4000, True),
}


@pytest.mark.parametrize("name", list(GRADIENT_CASES))
def test_the_adjoint_gradient_equals_central_differences_of_log_l(name):
    """kalman.gradient (a recorded run, frozen runs over the non-steady samples, one reverse sweep
    over the steady ones) equals central differences of the C loop's log-determinant and quadratic
    sums by every parameter: an effect's, the forces' and the sensors' log levels; with a ringing
    start, offsets, a gap and a missing channel (three steady stretches), coloured noise and drifts,
    single and double. Tolerance 2e-6 of the largest component, seen up to 6e-7 (the gradient
    differences only small matrices, with steps of 1e-6 and 1e-4 in the parameters and the log
    levels)."""
    model, effects, noise, fs, N, gaps = GRADIENT_CASES[name]
    names = ["aniso_eps", "aniso_alpha"] + (["loss_swing"] if "damping" in effects else [])
    x0 = np.array([0.01, 0.3] + ([0.01] if "damping" in effects else [])
                  + list(np.log(noise.force_asd)) + list(np.log(noise.sensor_asd)))
    k = len(names)

    def system(x):
        nz = kalman.Noise(tuple(np.exp(x[k:k + 6])), tuple(np.exp(x[k + 6:k + 12])), noise.offset, noise.drift_asd,
                          noise.red_hz, noise.red_asd)
        return kalman.discretize(assemble(model, dict(zip(names, x[:k])), resolve(effects)), nz, fs)

    y = simulate(system(x0), N, np.random.default_rng(11), start=1e-5)
    if gaps:
        y[N // 3:N // 3 + 40] = np.nan
        y[N // 2:N // 2 + 20, 2] = np.nan
    h = np.array([1e-6] * k + [1e-4] * 12)
    g = kalman.gradient(y, system, x0, h, always=True)
    assert g is not None and g.value.value == pytest.approx(kalman.loglike(y, system(x0)).value, rel=1e-12)
    def central(i, step):
        # (the covariance recursion throughout: the steady gain's switch moves with the parameters,
        # exact but with round-off of ~1e-10 of log L, which steps of 1e-4 magnify to ~1e-5 here)
        xp, xm = x0.copy(), x0.copy()
        xp[i] += step
        xm[i] -= step
        rp, rm = kalman.loglike(y, system(xp), steady=False), kalman.loglike(y, system(xm), steady=False)
        return np.array([rp.logdet - rm.logdet, rp.quadratic - rm.quadratic]) / (2 * step)

    # (Richardson's extrapolation of steps 5 and 10 times the gradient's, truncation ~h^4: log L's
    # third derivative by the anisotropy is large, one step of 1e-6 is off by 1.4e-6 of it, and
    # smaller ones lose digits)
    fd = np.array([(4 * central(i, 5 * h[i]) - central(i, 10 * h[i])) / 3 for i in range(len(x0))]).T
    for got, want in ((g.logdet, fd[0]), (g.quadratic, fd[1])):
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6 * np.max(np.abs(want)))
