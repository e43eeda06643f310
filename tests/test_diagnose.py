"""Diagnosis on synthetic records with hidden effects (issue #5, item 7).

Records: 2 h at 2 Hz of the ideal single pendulum (seed-reproducible, peterfmu.synth), swings of
~3e-5 rad and a torsion of 2e-4 rad ringing, white force noise, the synth's sensor noise. The
candidate list is cut to the hidden effect and three others of different signature to keep the
suite fast; the full catalogue runs in the CLI test and the README example.
"""
import math

import numpy as np
import pytest

from peterfmu.diagnose import diagnose
from peterfmu.effects import resolve
from peterfmu.fitting import fit
from peterfmu.synth import as_measurement, synthesize

START = dict(theta_start=3e-5, eta_start=-2e-5, phi_start=2e-4, theta_dot_start=4e-5)
FORCE = (3e-11, 3e-11, 1e-12, 1e-14, 1e-14, 1e-14)
CANDIDATES = ["swing_anisotropy", "damping", "kappa_t", "l0"]


def record(hidden=None, effects=(), seed=7, channels=None, duration=7200.0):
    syn = synthesize("single", {**START, **(hidden or {})}, resolve(effects), duration=duration, fs=2.0,
                     seed=seed, force_asd=FORCE)
    return as_measurement(syn, **({"channels": channels} if channels else {}))


@pytest.fixture(scope="module")
def anisotropic():
    hidden = dict(aniso_eps=0.05, aniso_alpha=math.radians(-13))
    return hidden, record(hidden, ["swing_anisotropy"])


def test_hidden_swing_anisotropy_is_selected_first_and_halves_the_error(anisotropic):
    """A 14 mHz swing doublet tilted by -13 deg (the paper's observation, here from an anisotropic
    clamp): the ideal model fails, swing_anisotropy is selected first, the error falls by more than
    half, and nothing else pays for its parameters."""
    hidden, m = anisotropic
    d = diagnose(m, names=CANDIDATES, workers=2)
    assert d.baseline.error > 2.0
    assert d.selected and d.selected[0].name == "swing_anisotropy"
    assert d.selected[0].error < 0.5 * d.baseline.error
    assert [s.name for s in d.selected] == ["swing_anisotropy"]
    assert d.unexplained == []


def test_fitted_anisotropy_matches_the_truth_within_its_uncertainty(anisotropic):
    """peterfmu fit: eps and alpha within 4 sigma of the values hidden (sigma from the profile
    likelihood's curvature), and the sigmas are small (the doublet is resolved by 20 bins)."""
    hidden, m = anisotropic
    res = fit(m, ["swing_anisotropy"])
    for name, truth in hidden.items():
        assert abs(res.values[name] - truth) < 4 * res.errors[name], (name, res.values[name], res.errors[name])
    assert res.errors["aniso_eps"] < 1e-3 and res.errors["aniso_alpha"] < math.radians(1)


def test_null_record_selects_nothing():
    """Nothing hidden: the baseline explains the record (error ~1) and no candidate pays for its
    parameters (in particular no spurious damping of the undamped lines, and no zero-size
    anisotropy that only turns the degenerate swing pair's basis: the unresolved pair's carried-in
    amplitudes are correlated, :class:`peterfmu.likelihood.NuisanceFit`)."""
    d = diagnose(record(seed=11), names=CANDIDATES, workers=2)
    assert d.baseline.error < 1.3
    assert d.selected == []


def test_missing_theta_channel_still_finds_the_anisotropy():
    """PETER lost theta: the same diagnosis on x, y, z, eta, phi only."""
    hidden = dict(aniso_eps=0.05, aniso_alpha=math.radians(-13))
    m = record(hidden, ["swing_anisotropy"], channels=("x", "y", "z", "eta", "phi"))
    d = diagnose(m, names=CANDIDATES, workers=2)
    assert d.selected and d.selected[0].name == "swing_anisotropy"


def test_a_line_outside_the_catalogue_is_reported_unexplained():
    """An external 0.3 Hz disturbance in x (no mode there): it stays in the unexplained list with a
    hint, whatever is selected."""
    m = record(seed=5)
    t = np.arange(m.n) / m.fs
    m.channels["x"] = m.channels["x"] + 2e-7 * np.sin(2 * np.pi * 0.3 * t)
    d = diagnose(m, names=CANDIDATES, workers=2)
    near = [u for u in d.unexplained if abs(u["frequency_hz"] - 0.3) < 2e-3]
    assert near and "x" in near[0]["channels"] and near[0]["hint"]


# -- each catalogue effect hidden at a detectable size (issue #5, item 7) --------------------------
# (effect, hidden values, overrides of the model, candidates it competes with). Detectability ends
# (README, "Where detectability ends"): misalignment in the consistent model (no splitting; only
# channel content), damping below loss ~ 1/(f T_segment), inertia_asymmetry always in 2 h records.
HIDDEN = [
    ("misalignment", dict(theta0=0.036, eta0=-0.0084), {"paper_eq1": True},
     ["misalignment", "swing_anisotropy", "sensor_crosstalk", "damping"]),
    ("damping", dict(loss_swing=0.01), {}, ["damping", "swing_anisotropy", "kappa_t", "l0"]),
    pytest.param("sensor_crosstalk", dict(xtalk_rx=0.02, xtalk_ry=-0.01), {},
                 ["sensor_crosstalk", "lever_coupling", "misalignment", "damping"]),
    ("lever_coupling", dict(lever_kx=5.0, lever_ky=-3.0), {},
     ["lever_coupling", "sensor_crosstalk", "misalignment", "damping"]),
]
LOCAL = {"damping"}
"""Effects that change only a few bins around a line: the error, an average over every bin, barely
moves (a Q = 100 swing: baseline error 1.1), so only the selection and the fit are checked (README,
"What is there, and what is not yet")."""


def _vertical_seen_by_sensor(values):
    """The inertial vertical as the rotated sensor reads it, (x, y) of exp(-[r]x) e_z: what a tilt
    of the sensor changes and the record fixes. With an isotropic pendulum, excitation and sensor
    noise, turning the pendulum about the inertial z is a symmetry, so the readout exp(-[r]x) and
    exp(-[r]x) R_z(gamma) explain a record alike: (rx, ry, rz) are fixed only up to that family,
    the sensor's own z axis (a row of the matrix) turns with gamma, this column does not. (Checking
    the row instead made this case look 10 % off while the fit was right to 4e-5: an xfail until
    2026-12-15.)"""
    from peterfmu.effects import rotation
    return rotation(np.array([values.get(f"xtalk_r{a}", 0.0) for a in "xyz"]))[:2, 2]


@pytest.mark.parametrize("effect, hidden, overrides, names", HIDDEN,
                         ids=["misalignment", "damping", "sensor_crosstalk", "lever_coupling"])
def test_each_hidden_effect_is_selected_first_halves_the_error_and_is_fitted_right(effect, hidden, overrides,
                                                                                   names):
    """The effect hidden in a 2 h, 2 Hz record: the ideal model fails (error > 2), the effect is
    selected first, the error falls by at least half, and each fitted parameter is within 4 sigma
    of the truth (sigma from peterfmu fit's curvature; 4 sigma: a 1e-4 false alarm per parameter).
    sensor_crosstalk: the vertical as the sensor reads it (the combination the record fixes, see
    _vertical_seen_by_sensor) within 1 %."""
    m = record({**hidden, **overrides}, [effect] if effect != "misalignment" else [], seed=21)
    d = diagnose(m, overrides=overrides, names=names, workers=2)
    assert d.selected and d.selected[0].name == effect
    if effect not in LOCAL:
        assert d.baseline.error > 2.0
        assert d.selected[0].error < 0.5 * d.baseline.error
    if effect == "sensor_crosstalk":
        got, want = _vertical_seen_by_sensor(d.selected[0].parameters), _vertical_seen_by_sensor(hidden)
        assert np.max(np.abs(got - want)) < 0.01 * np.max(np.abs(want)), (got, want)
        return
    res = fit(m, [effect], overrides=overrides)
    for name, truth in hidden.items():
        # (theta0, eta0) and (-theta0, -eta0) differ only in phases the record does not fix
        est = res.values[name] if effect != "misalignment" else abs(res.values[name]) * np.sign(truth)
        assert abs(est - truth) < 4 * res.errors[name], (name, res.values[name], res.errors[name])


def test_two_hidden_effects_are_both_selected():
    """The bundled story's mechanism minus its weakest part (swing_anisotropy + lever_coupling,
    peterfmu.story.RECIPE): both are selected, the error falls at each step, and misalignment is not
    selected."""
    from peterfmu.story import RECIPE
    hidden = {k: v for k, v in RECIPE["values"].items() if not k.startswith("xtalk_")}
    m = record(hidden, ["swing_anisotropy", "lever_coupling"], seed=23)
    d = diagnose(m, names=["swing_anisotropy", "lever_coupling", "misalignment", "damping"], workers=2)
    names = [s.name for s in d.selected]
    assert set(names) == {"swing_anisotropy", "lever_coupling"}
    errs = [d.baseline.error] + [s.error for s in d.selected]
    assert all(b < a for a, b in zip(errs, errs[1:]))


def test_pulls_of_the_anisotropy_fit_have_unit_width():
    """peterfmu fit's sigma is right where the likelihood's model holds: aniso_eps = 0.05 and
    alpha = -13 deg hidden in 6 records (seeds 200..205, 2 h at 2 Hz) whose lines are driven by
    white forces (10 x the other tests' level) and carry no ringing in from the start; the pulls
    (estimate - truth) / sigma of each parameter have |mean| < 1.3 (3 sigma of a 6-sample mean) and a
    standard deviation between 0.4 and 2 (a 6-sample std scatters by ~30 %). Measured: eps -0.09 +-
    0.67, alpha -0.24 +- 1.0. (A ringing line is one coherent sinusoid through every segment, not
    the Wishart scatter the Whittle likelihood assumes: there the sigmas are conservative, pulls
    ~0.2 wide on the other tests' records; README. kappa_t is no good here: its profile
    likelihood is nearly flat, 0.07 per 1 %, and the fit takes its value from the torsion line.)"""
    hidden = dict(aniso_eps=0.05, aniso_alpha=math.radians(-13))
    pulls = []
    for seed in range(200, 206):
        syn = synthesize("single", dict(hidden), resolve(["swing_anisotropy"]), duration=7200.0, fs=2.0,
                         seed=seed, force_asd=tuple(10 * f for f in FORCE))
        res = fit(as_measurement(syn), ["swing_anisotropy"])
        pulls.append([(res.values[n] - hidden[n]) / res.errors[n] for n in ("aniso_eps", "aniso_alpha")])
    pulls = np.array(pulls)
    assert np.all(np.abs(pulls.mean(axis=0)) < 1.3), pulls
    assert np.all((0.4 < pulls.std(axis=0, ddof=1)) & (pulls.std(axis=0, ddof=1) < 2.0)), pulls


def test_pulls_of_a_noise_driven_swing_loss_have_unit_width_and_no_bias():
    """A swing of Q = 200 (loss_swing 0.005) driven only by the synth's default white forces, from
    rest, in 6 records (seeds 400..405, 2 h at 2 Hz; its amplitude decays by e^-14 within a 1600 s
    segment, so every segment starts in the stationary state): the fit is unbiased and its sigma
    right, |mean pull| < 1.3 and pull std in 0.4..2 (as the anisotropy pulls above). Measured: loss
    0.00498 +- 0.00042, pulls -0.11 +- 0.76. Before the stationary start
    (likelihood.Whittle.stationary) the free carried-in power let a too-wide line fit the core:
    0.0091 +- 0.0027 (README)."""
    truth, pulls = 0.005, []
    for seed in range(400, 406):
        syn = synthesize("single", {"loss_swing": truth}, resolve(["damping"]), duration=7200.0, fs=2.0, seed=seed)
        res = fit(as_measurement(syn), ["damping"])
        pulls.append((res.values["loss_swing"] - truth) / res.errors["loss_swing"])
    assert abs(np.mean(pulls)) < 1.3, pulls
    assert 0.4 < np.std(pulls, ddof=1) < 2.0, pulls


def test_a_ringdown_keeps_its_carried_in_power_free_and_a_stationary_line_does_not():
    """Whittle.stationary: a damped swing (loss 0.01, amplitude down e^-28 per 1600 s segment)
    that rings down from 3e-5 rad at the start (this module's records) is a ringdown, its line
    ~9e4 times the median segment's power in the first segment (Spectra.ringing), so its carried-in
    power stays a free nuisance parameter; the same swing driven by the synth's white forces from
    rest is stationary (ratio below RINGING_RATIO = 10), its carried-in power held: zero above the
    stationary state. The undamped torsion and the bounce never are (they do not forget their start)."""
    from peterfmu.compare import Problem
    from peterfmu.likelihood import RINGING_RATIO
    hidden = {"loss_swing": 0.01}
    driven = as_measurement(synthesize("single", hidden, resolve(["damping"]), duration=7200.0, fs=2.0, seed=400))
    for m, swing_held in ((record(hidden, ["damping"], seed=21), False), (driven, True)):
        pb = Problem(m)
        md = pb.modal(("damping",), hidden)
        swing = np.abs(md.freqs_hz - 0.5705) < 0.01
        assert np.all(pb.whittle.stationary(md)[swing] == swing_held), (pb.whittle.stationary(md), md.freqs_hz)
        assert not np.any(pb.whittle.stationary(md)[~swing])
        b = int(round(md.freqs_hz[swing][0] / pb.spectra.df)) - pb.spectra.first_bin
        assert (pb.spectra.ringing[b] <= RINGING_RATIO) == swing_held, pb.spectra.ringing[b]
        held = pb.whittle.held(md, (len(md.poles), len(m.channels), pb.whittle.pairs(md).shape[1]))
        assert np.array_equal(held[:len(md.poles)], pb.whittle.stationary(md))


def test_a_search_never_starts_twice_from_the_same_line_positions():
    """Problem._starts: two grid points apart can be moved by the line matching onto the same
    point. On this record (the anisotropy of the first test, seed 21) a misalignment's two starts
    came out 3e-7 rad apart (3e-4 grid steps), and kappa_t's too, and each repeated its search (for
    the misalignment 280 cold fits on the 25 Hz benchmark record, to the same optimum). Tolerance:
    starts are distinct when they differ by more than 0.01 grid steps (1/120 of the search range)
    in some parameter."""
    from peterfmu.compare import Problem
    pb = Problem(record(dict(aniso_eps=0.05, aniso_alpha=math.radians(-13)), ["swing_anisotropy"], seed=21))
    for effects, names in ((("misalignment",), ("theta0", "eta0")), ((), ("kappa_t",))):
        starts = pb._starts(effects, names, {})
        step = np.array([(hi - lo) / 120 for lo, hi in pb._ranges(effects, names, {}).values()])
        x = np.array([[s[n] for n in names] for s in starts])
        for i in range(len(x)):
            for j in range(i):
                assert np.any(np.abs(x[i] - x[j]) > 0.01 * step), (names, x)


def test_a_tie_of_an_exactly_degenerate_pair_names_the_usual_suspect():
    """kappa_t and I33 fix the torsion line only through sqrt(kappa_t / I33) (compare.EXACTLY_DEGENERATE):
    their fits tie to round-off, and the diagnosis names kappa_t (a fibre constant is the less well
    known of the two) unless I33 is better by more than TIE_LOGLIKE; order otherwise kept."""
    from types import SimpleNamespace as NS

    from peterfmu.diagnose import TIE_LOGLIKE, prefer

    def row(name, ll):
        return (NS(name=name), NS(loglike=ll))

    tie = [row("I33", 100.0), row("damping", 99.9), row("kappa_t", 100.0 - 0.5 * TIE_LOGLIKE)]
    assert [t[0].name for t in prefer(tie)] == ["kappa_t", "I33", "damping"]
    clear = [row("I33", 100.0), row("kappa_t", 100.0 - 2 * TIE_LOGLIKE)]
    assert [t[0].name for t in prefer(clear)] == ["I33", "kappa_t"]
    assert [t[0].name for t in prefer(list(reversed(tie)))] == ["kappa_t", "damping", "I33"]


def test_a_stiffer_torsion_fibre_is_named_kappa_t_and_fitted_right():
    """kappa_t 10.8 % above the table (7.5e-9 N m/rad; the torsion line 5.3 % higher, 0.2 bins in
    2 h): kappa_t is selected first, with I33 named as indistinguishable, and its fit is within 4
    sigma of the truth with sigma under 5 % (sigma from peterfmu fit's curvature; measured 7.485e-9
    +- 0.21e-9)."""
    m = record({"kappa_t": 7.5e-9}, seed=21)
    d = diagnose(m, names=["I33", "kappa_t", "l0", "damping"], workers=2)
    assert d.selected and d.selected[0].name == "kappa_t", [(s.name, s.lr) for s in d.selected]
    assert "I33" in d.selected[0].note
    res = fit(m, params=["kappa_t"])
    assert abs(res.values["kappa_t"] - 7.5e-9) < 4 * res.errors["kappa_t"], (res.values, res.errors)
    assert res.errors["kappa_t"] < 0.05 * 7.5e-9, res.errors


STORY_STEP2_OPT = dict(aniso_eps=0.05219871307543314, aniso_alpha=-0.22933549200444361,
                       lever_kx=11.727960699195807, lever_ky=-2.2372398716854534)
"""The bundled story's consistent second step (swing_anisotropy + lever_coupling) as the diagnosis
fitted it on 2026-12-18: the polish tests' optimum."""


def test_the_polish_reaches_a_sharp_optimum_beside_models_without_an_equilibrium(monkeypatch):
    """Problem.polish on the bundled story (swing_anisotropy + lever_coupling, the consistent path's
    second step): the full likelihood is sharp in the lever coupling (1e6 per search unit), and a
    start 4e-4 rad/m off in lever_kx costs 256 in log-likelihood (22 sigma). L-BFGS-B's first step
    is the gradient itself, 1e3 units here; where that step lands on a model without an equilibrium
    (as there, from the search's nuisance) the line search gave up at once and the polish returned
    its start (a round-off-level change of the kernels made the story end at error 0.977 instead of
    0.959). Here every model more than 10 rad/m (10 search units) from the start has no
    equilibrium. ``opt`` is the diagnosis' fit of that step (:data:`STORY_STEP2_OPT`). Tolerance:
    the polish ends within 0.1 of the optimum's log-likelihood, lever_kx within 1e-5 rad/m of it
    (sigma ~2e-5)."""
    from peterfmu.compare import Fit, Problem
    from peterfmu.measurement import read_hdf5
    from peterfmu.parameters import ParameterError
    from peterfmu.story import DATA
    pb = Problem(read_hdf5(DATA), "single", None)
    effects = ("swing_anisotropy", "lever_coupling")
    opt = STORY_STEP2_OPT
    ll_opt = pb.profile(effects, opt)[0]
    off = dict(opt, lever_kx=11.727552299058413, lever_ky=-2.237088156671493)
    ll_off, nf = pb.profile(effects, off)
    assert ll_off < ll_opt - 200.0
    profile = pb.profile

    def near_only(effects, params=None, **kw):
        if abs(params["lever_kx"] - off["lever_kx"]) > 10 or abs(params["lever_ky"] - off["lever_ky"]) > 10:
            raise ParameterError("no static equilibrium found near the untilted pendulum")
        return profile(effects, params, **kw)
    monkeypatch.setattr(pb, "profile", near_only)
    fit = pb.polish(Fit(effects, off, ll_off, nf, 4), tuple(opt))
    assert fit.loglike > ll_opt - 0.1
    assert abs(fit.parameters["lever_kx"] - opt["lever_kx"]) < 1e-5


def test_a_polish_at_its_optimum_fits_each_point_once():
    """Problem.polish asks the full likelihood for each parameter point once: L-BFGS-B returns to
    points it has seen (its start, after a line search that failed), and a fresh warm start there
    gave another value each time, so a polish at the optimum chased round-off (22 full-band fits
    for 0.003 on the benchmark record). Started at the bundled story's second-step optimum
    (:data:`STORY_STEP2_OPT`). Tolerance: no point twice; the polish no lower than its start."""
    from peterfmu.compare import Fit, Problem
    from peterfmu.measurement import read_hdf5
    from peterfmu.story import DATA
    pb = Problem(read_hdf5(DATA), "single", None)
    effects = ("swing_anisotropy", "lever_coupling")
    opt = STORY_STEP2_OPT
    ll, nf = pb.profile(effects, opt)
    asked = []
    profile = pb.profile

    def counted(effects, params=None, start=None, core=False):
        if start is not None:
            asked.append(tuple(params[k] for k in opt))
        return profile(effects, params, start=start, core=core)
    pb.profile = counted
    fit = pb.polish(Fit(effects, opt, ll, nf, 4), tuple(opt))
    assert asked and len(set(asked)) == len(asked)
    assert fit.loglike >= ll


def test_a_polish_that_raises_the_error_is_not_kept():
    """The likelihood takes the bins away from every line as sensor noise alone, the error sees all
    bins. Under eq. (1), on the bundled story, misalignment at 36.3 / -6.9 mrad with its swing modes
    driven into a broadband floor in x and y scores 57 000 higher on the likelihood's bins than the
    line-core search's 36.0 / -8.4 mrad, but 20 000 lower on all bins (error 5.90 against 4.96): the
    polish, which found it, must keep its start. Points from the diagnosis of 2026-12-18; tolerance:
    the polished error within 1e-3 (relative) of the start's."""
    from peterfmu.compare import Problem
    from peterfmu.likelihood import Whittle
    from peterfmu.measurement import read_hdf5
    from peterfmu.story import DATA
    pb = Problem(read_hdf5(DATA), "single", {"paper_eq1": True})
    effects, search, other = ("misalignment",), dict(theta0=0.036019, eta0=-0.0084033), dict(theta0=0.036336, eta0=-0.0069274)
    everywhere = Whittle(pb.spectra, np.ones(len(pb.spectra.freqs), bool))
    (ll1, nf1), (ll2, nf2) = pb.profile(effects, search), pb.profile(effects, other)
    assert ll2 > ll1 + 5e4  # the likelihood's bins prefer the other point...
    md1, md2 = pb.modal(effects, search), pb.modal(effects, other)
    assert everywhere.loglike(md2, everywhere.kernels(md2), nf2) < everywhere.loglike(md1, everywhere.kernels(md1), nf1) - 1e4
    start = pb.fit(effects, ("theta0", "eta0"))  # ...all bins the search's, where it ends
    assert abs(start.parameters["eta0"] - search["eta0"]) < 1e-5
    fit = pb.polish(start, ("theta0", "eta0"))
    assert pb.evaluate(fit).error <= pb.evaluate(start).error * (1 + 1e-3)


def _counted(f):
    calls = []

    def g(u):
        calls.append(np.array(u, float))
        return f(np.asarray(u, float))
    return g, calls


def test_a_nelder_mead_restart_where_no_step_of_its_size_improves_costs_two_evaluations_per_axis():
    """compare.nelder_mead restarts with a smaller simplex only where a step of that size along
    some axis beats the point the last run stopped at (on a bowl, the first run's optimum): the
    restart then costs 2 n evaluations and changes nothing. Reference: the first run alone (same
    scipy options). Tolerance: exact."""
    from peterfmu.compare import nelder_mead
    bowl = lambda u: float(np.sum((u - np.array([0.3, -0.7])) ** 2 * np.array([1.0, 4.0])))
    one, calls_one = _counted(bowl)
    u1, f1 = nelder_mead(one, 2, (1.0,), xatol=1e-3, fatol=1e-6, maxfev=200)
    two, calls_two = _counted(bowl)
    u2, f2 = nelder_mead(two, 2, (1.0, 0.2), xatol=1e-3, fatol=1e-6, maxfev=200)
    assert np.array_equal(u1, u2) and f1 == f2
    assert len(calls_two) == len(calls_one) + 4


def test_a_nelder_mead_restart_still_runs_where_a_step_of_its_size_improves():
    """The restart is kept where it can gain: after a first run cut short (maxfev 6, far from the
    bowl's minimum) the restart, cut short alike, goes on toward it. Reference: the first run
    alone. Tolerance: the restarted result strictly lower."""
    from peterfmu.compare import nelder_mead
    bowl = lambda u: float(np.sum((u - np.array([0.3, -0.7])) ** 2 * np.array([1.0, 4.0])))
    u1, f1 = nelder_mead(bowl, 2, (1.0,), xatol=1e-4, fatol=1e-8, maxfev=6)
    u2, f2 = nelder_mead(bowl, 2, (1.0, 0.2), xatol=1e-4, fatol=1e-8, maxfev=6)
    assert f1 > 1e-2 and f2 < f1


def test_a_one_parameter_search_on_a_flat_profile_stops_once_its_best_values_agree():
    """compare.brent stops where its three lowest values lie within fatol, the lowest between the
    others: on a profile varying by 0.02 over the bracket, with a jitter of 2e-4 as the nuisance
    fits leave (a re-estimate the record hardly sees; scipy's bounded Brent took 22 evaluations at
    xatol 1e-4) it stops within 10 and ends within fatol of the true minimum. Tolerance: fatol =
    1e-3, the diagnosis' value."""
    from peterfmu.compare import BRENT_FATOL, brent
    flat = lambda u: 0.02 * (u + 0.8) ** 2 + 2e-4 * np.sin(300.0 * u)
    g, calls = _counted(flat)
    u, fun = brent(g, xatol=1e-4, fatol=BRENT_FATOL)
    assert len(calls) <= 10
    assert fun + 2e-4 < BRENT_FATOL and fun == flat(u)


def test_a_one_parameter_search_follows_a_slope_to_the_end_of_its_bracket():
    """On a gentle slope toward the bracket's end the lowest values crowd at that end and agree
    within fatol long before it: brent must not stop there (the inertia asymmetry of the benchmark
    record stopped 0.04 short in log-likelihood before this rule). Tolerance: within 1e-3 of the
    end, 1e-4 in value."""
    from peterfmu.compare import BRENT_FATOL, brent
    slope = lambda u: -0.05 * u
    u, fun = brent(slope, xatol=1e-4, fatol=BRENT_FATOL)
    assert u > 1.0 - 1e-3 and fun < slope(1.0) + 1e-4


def test_a_one_parameter_search_on_a_sharp_profile_still_reaches_its_tolerance():
    """A profile thousands of units deep over a hundredth of the bracket (a re-estimate that moves
    a resolved line) is not flat at any stage: brent places it to xatol as scipy's Brent does.
    Tolerance: 1e-4 (the diagnosis' xatol) of the optimum at 0.0045."""
    from peterfmu.compare import BRENT_FATOL, brent
    sharp = lambda u: 1e9 * (u - 0.0045) ** 2
    u, _ = brent(sharp, xatol=1e-4, fatol=BRENT_FATOL)
    assert abs(u - 0.0045) < 1e-4


def test_ranking_a_smooth_one_parameter_profile_finds_its_best_grid_point_in_twenty_evaluations():
    """Problem._rank_line (the likelihood's ranking of grid points the line positions cannot tell
    apart, along one parameter): coarse points, then halving the gaps beside the best, reaches the
    best of 122 grid points of a smooth profile with about 20 evaluations instead of ranking 60.
    Reference: the argmin over all 122. Tolerance: exact."""
    from peterfmu.compare import Problem
    line = list(range(100, 222))
    prof = {i: (i - 171.3) ** 2 + 3.0 * np.sin(i / 7.0) for i in line}
    seen = []
    ranked = Problem._rank_line(line, lambda i: seen.append(i) or prof[i])
    assert min(ranked, key=ranked.get) == min(line, key=prof.get)
    assert len(seen) <= 22 and len(set(seen)) == len(seen)
