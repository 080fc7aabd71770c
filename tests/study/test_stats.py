"""``moedrive.study.stats.analyse`` on hand-made score arrays: known numbers, REML against statsmodels, the
degenerate rows, Holm, power, the U(x) clip bootstrap."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from moedrive.study import mixed_model, power, spearman, stats

NAMES = ["single_expert", "vanilla_moe", "scenario_moe", "geminus"]


def _design(rng, v=4, s=5, r=40, t=4, model=4.0, route=100.0, rv=20.0, res=50.0, shift=None):
    codes = np.repeat(np.arange(t), r // t)
    shift = np.zeros(v) if shift is None else np.asarray(shift, float)
    y = (
        60.0
        + shift[:, None, None]
        + 5.0 * codes[None, None, :]
        + rng.normal(0, np.sqrt(route), (1, 1, r))
        + rng.normal(0, np.sqrt(rv), (v, 1, r))
        + rng.normal(0, np.sqrt(model), (v, s, 1))
        + rng.normal(0, np.sqrt(res), (v, s, r))
    )
    return y, codes


def test_analyse_returns_the_documented_dict():
    y, codes = _design(np.random.default_rng(0), shift=[0, 0, 0, -6])
    out = stats.analyse(y, NAMES, codes)
    assert set(out) == {"variants", "pairs", "contrasts", "components", "design", "power"}
    assert set(out["pairs"]) == {f"{a}-{b}" for a, b in stats.pair_keys(NAMES)}
    for name, row in out["variants"].items():
        assert row["mean"] == pytest.approx(y[NAMES.index(name)].mean())
        assert row["lo"] < row["mean"] < row["hi"] and row["df"] > 1
        assert set(row["components"]) == {"model", "route", "route_x_variant", "residual"}
        assert "Satterthwaite" in row["method"] and "within scenario types" in row["method"]
    pair = out["pairs"]["geminus-single_expert"]
    assert set(pair) >= {"mean", "lo", "hi", "df", "p", "p_holm", "significant", "method"}
    assert pair["mean"] == pytest.approx(y[3].mean() - y[0].mean())
    assert pair["p_holm"] >= pair["p"] and pair["significant"] == (pair["p_holm"] < 0.05)
    primary = out["contrasts"]["scenario_routed"]
    assert primary["mean"] == pytest.approx((y[2].mean() + y[3].mean() - y[0].mean() - y[1].mean()) / 2)
    assert set(out["contrasts"]) == {"scenario_routed", "geminus-single_expert"}
    assert out["contrasts"]["geminus-single_expert"]["mean"] == pytest.approx(pair["mean"])
    assert out["design"]["stratified"] and out["design"]["types"] == 4
    assert out["power"]["detectable_difference"] > 0


def test_pair_variance_is_the_closed_form_of_the_mean_squares():
    """Var(a - b) = 2 (MS_model + MS_rv - MS_res) / (S R), Satterthwaite df from those three."""
    y, codes = _design(np.random.default_rng(1))
    ms = mixed_model.design_mean_squares(y, codes)
    (m, dm), (rv, drv), (e, de) = ms["model"], ms["rv"], ms["res"]
    assert (dm, drv, de) == (4 * 4, 3 * 36, 4 * 4 * 39)
    assert m > e and rv > e  # no truncation in this draw
    var = 2 * (m + rv - e) / (5 * 40)
    df = (m + rv - e) ** 2 / (m**2 / dm + rv**2 / drv + e**2 / de)
    pair = stats.analyse(y, NAMES, codes)["pairs"]["geminus-single_expert"]
    assert pair["se"] == pytest.approx(np.sqrt(var)) and pair["df"] == pytest.approx(df)
    from scipy.stats import t

    q = t.ppf(0.975, df)
    assert (pair["lo"], pair["hi"]) == pytest.approx(
        (pair["mean"] - q * pair["se"], pair["mean"] + q * pair["se"])
    )


def test_components_match_statsmodels_reml():
    """The closed form of the balanced design equals statsmodels' MixedLM REML fit of the same model."""
    pd = pytest.importorskip("pandas")
    smf = pytest.importorskip("statsmodels.formula.api")
    rng = np.random.default_rng(3)
    v, s, r, t = 3, 3, 12, 2
    y, codes = _design(rng, v=v, s=s, r=r, t=t, model=9.0, route=64.0, rv=16.0, res=25.0, shift=[0, 3, -2])
    vi, si, ri = np.meshgrid(range(v), range(s), range(r), indexing="ij")
    frame = pd.DataFrame(
        {
            "y": y.ravel(), "variant": vi.ravel(), "model": (vi * s + si).ravel(), "route": ri.ravel(),
            "rv": (vi * r + ri).ravel(), "type": codes[ri.ravel()], "g": 1,
        }
    )  # fmt: skip
    vc = {"route": "0 + C(route)", "rv": "0 + C(rv)", "model": "0 + C(model)"}
    fit = smf.mixedlm("y ~ C(variant) * C(type)", frame, groups="g", re_formula="0", vc_formula=vc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fit.fit(reml=True, method=["lbfgs"])
    reml = dict(zip(fit.exog_vc.names, result.vcomp))
    ours = stats.analyse(y, ["a", "b", "c"], codes)["components"]
    assert min(reml.values()) > 0.5  # an interior solution: REML and the truncated moments coincide
    assert ours["model"] == pytest.approx(reml["model"], rel=1e-3)
    assert ours["route"] == pytest.approx(reml["route"], rel=1e-3)
    assert ours["route_x_variant"] == pytest.approx(reml["rv"], rel=1e-3)
    assert ours["residual"] == pytest.approx(result.scale, rel=1e-3)
    # the one-matrix fit (a variant's own components, the tau curve's differences) against MixedLM too
    one = frame[frame.variant == 0]
    fit1 = smf.mixedlm(
        "y ~ C(type)",
        one,
        groups="g",
        re_formula="0",
        vc_formula={"route": "0 + C(route)", "model": "0 + C(model)"},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result1 = fit1.fit(reml=True, method=["lbfgs"])
    reml1 = dict(zip(fit1.exog_vc.names, result1.vcomp))
    own = mixed_model.fit(y[0], codes)
    assert float(own["seed"]) == pytest.approx(reml1["model"], rel=1e-3, abs=1e-3)
    assert float(own["route"]) == pytest.approx(reml1["route"], rel=1e-3)
    assert float(own["residual"]) == pytest.approx(result1.scale, rel=1e-3)


def test_a_negative_component_is_truncated_and_widens_nothing_to_zero():
    rng = np.random.default_rng(4)
    y, codes = _design(rng, model=0.0, rv=0.0)
    y[:, :, :] -= y.mean(axis=2, keepdims=True) - y.mean()  # no model effect at all: MS_model = 0 < MS_res
    out = stats.analyse(y, NAMES, codes)
    assert out["components"]["model"] == 0.0
    for row in [*out["variants"].values(), *out["pairs"].values()]:
        assert row["hi"] - row["lo"] > 0


def test_one_seed_is_route_only_and_labelled_conditional():
    rng = np.random.default_rng(5)
    y, codes = _design(rng, s=1)
    out = stats.analyse(y, NAMES, codes)
    assert out["design"]["basis"].startswith("route-only")
    row = out["pairs"]["geminus-single_expert"]
    assert "conditional on these trained models" in row["method"]
    assert row["df"] == pytest.approx(3 * 36)  # the route x variant mean square alone
    assert "power" not in out


def test_rows_at_0_or_100_percent_get_a_wilson_interval_never_zero_width():
    rng = np.random.default_rng(6)
    codes = np.repeat([0, 1], 10)
    success = 100.0 * (rng.random((3, 5, 20)) < 0.6)
    success[0] = 100.0  # every route succeeds for every seed
    success[1] = 0.0
    out = stats.analyse(success, ["all", "none", "some"], codes)
    full, empty = out["variants"]["all"], out["variants"]["none"]
    assert full["mean"] == 100.0 and full["hi"] == 100.0 and "Wilson" in full["method"]
    assert (
        full["lo"] == pytest.approx(mixed_model.wilson(100.0, 20)[0]) and 80.0 < full["lo"] < 86.0
    )  # n = 20 routes
    assert empty["lo"] == 0.0 and 14.0 < empty["hi"] < 20.0
    some = out["variants"]["some"]
    assert 0.0 <= some["lo"] < some["mean"] < some["hi"] <= 100.0 and "Satterthwaite" in some["method"]
    for row in out["pairs"].values():
        assert row["hi"] > row["lo"]
    # every row constant: the pair has no variance of its own and takes the MOVER interval of the two Wilsons
    both = stats.analyse(np.stack([np.full((2, 20), 100.0), np.full((2, 20), 100.0)]), ["a", "b"], codes)
    pair = both["pairs"]["b-a"]
    assert pair["mean"] == 0.0 and pair["p"] == 1.0 and "MOVER" in pair["method"]
    assert pair["lo"] == pytest.approx(-(100.0 - mixed_model.wilson(100.0, 20)[0])) and pair["hi"] > 0


def test_wilson_bounds_hold_their_estimate_at_every_n():
    # the study's zero policy (0% success over 100 routes) got lo = 3.5e-16 > its mean from rounding, and the
    # report's error bars refused the negative length: a bound at 0% (100%) is exactly 0 (100), never past it
    for n in range(1, 301):
        assert mixed_model.wilson(0.0, n)[0] == 0.0 and mixed_model.wilson(100.0, n)[1] == 100.0
        for pct in (0.0, 100.0 / n, 50.0, 100.0 - 100.0 / n, 100.0):
            lo, hi = mixed_model.wilson(pct, n)
            assert 0.0 <= lo <= pct <= hi <= 100.0 and hi > lo
    codes = np.repeat(np.arange(10), 10)
    out = stats.analyse(np.zeros((1, 1, 100)), ["zero_policy"], codes)["variants"]["zero_policy"]
    assert out["lo"] == 0.0 <= out["mean"] < out["hi"]


def test_holm_adjustment():
    adjusted = mixed_model.holm([0.01, 0.04, 0.03, 0.5])
    assert adjusted == pytest.approx([0.04, 0.09, 0.09, 0.5])
    batch = mixed_model.holm(np.array([[0.01, 0.02], [0.2, 0.01]]))
    assert batch == pytest.approx(np.array([[0.02, 0.02], [0.2, 0.02]]))


def test_reference_pairs_and_custom_contrasts():
    y, codes = _design(np.random.default_rng(7))
    out = stats.analyse(
        y, NAMES, codes, reference="single_expert", contrasts={"g-v": {"geminus": 1, "vanilla_moe": -1}}
    )
    assert set(out["pairs"]) == {
        "vanilla_moe-single_expert",
        "scenario_moe-single_expert",
        "geminus-single_expert",
    }
    assert set(out["contrasts"]) == {"g-v"}
    with pytest.raises(ValueError, match="reference 'nope'"):
        stats.analyse(y, NAMES, codes, reference="nope")


def test_bad_input_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"\[variant, seed, route\]"):
        stats.analyse(np.zeros((3, 4)), ["a", "b", "c"])
    with pytest.raises(ValueError, match="NaN"):
        stats.analyse(np.full((1, 2, 3), np.nan), ["a"])
    with pytest.raises(ValueError, match="variants"):
        stats.analyse(np.zeros((2, 2, 3)), ["a"])
    with pytest.raises(ValueError, match="unequal routes per scenario type"):
        stats.analyse(np.random.default_rng(0).random((2, 2, 5)), ["a", "b"], [0, 0, 0, 1, 1])


def test_power_from_the_components():
    comps = stats.DEFAULT_COMPONENTS
    plan = power.power_analysis(comps, 5, 100, 10)
    # at the detectable difference the power is 80%, and more seeds lower it
    assert power.power_of(plan["detectable_difference"], plan["pair_se"], plan["pair_df"]) == pytest.approx(
        0.8
    )
    assert power.power_analysis(comps, 10, 100, 10)["detectable_difference"] < plan["detectable_difference"]
    need5 = plan["seeds_needed"]["5"]
    assert need5 is not None and need5 >= 2
    assert power.power_of(5.0, *power._pair_se_df(comps, need5, 100, 10)) >= 0.8
    assert power.power_of(5.0, *power._pair_se_df(comps, need5 - 1, 100, 10)) < 0.8
    # the route x variant term does not shrink with seeds: a tiny difference is out of reach
    assert power.power_analysis(comps, 5, 100, 10, targets=(0.5,))["seeds_needed"]["0.5"] is None


def test_rank_correlation_bootstraps_clips_not_frames():
    rng = np.random.default_rng(8)
    clips = np.repeat(np.arange(10), 50)
    clip_effect = rng.normal(0, 1, 10)[clips]  # frames of a clip share a value: 10 independent units, not 500
    x = clip_effect + rng.normal(0, 0.1, 500)
    y = clip_effect + rng.normal(0, 0.1, 500)
    out = spearman.clustered_spearman(x, y, clips, n_resamples=300)
    assert out["rho"] > 0.8 and out["clips"] == 10 and "p_value" not in out
    assert 0.5 < out["lo"] < out["hi"] <= 1.0
    unrelated = rng.normal(0, 1, 10)[clips] + rng.normal(0, 0.1, 500)  # clustered too, independent of x
    independent = spearman.clustered_spearman(x, unrelated, clips, n_resamples=300)
    # a frame-level interval would be ~+-0.09; clips make it far wider
    assert independent["hi"] - independent["lo"] > 0.3


def test_seed_spread_and_pair_keys():
    spread = stats.seed_spread([[10.0, 20.0], [30.0, 40.0]])
    assert spread["per_seed"] == [15.0, 35.0] and spread["min"] == 15.0 and spread["max"] == 35.0
    assert spread["std"] == pytest.approx(np.std([15.0, 35.0], ddof=1))
    assert stats.pair_keys(["single_expert", "vanilla_moe", "geminus"]) == [
        ("vanilla_moe", "single_expert"),
        ("geminus", "single_expert"),
        ("geminus", "vanilla_moe"),
    ]


def test_a_row_varying_only_by_type_is_no_zero_width_interval():
    """The privileged expert's MultiAbility shares: 100% success, weights that differ by type only (some above
    100): no variance within types, so no t interval; Wilson on the mean, which is a percentage."""
    codes = np.repeat([0, 1], 10)
    shares = np.where(codes == 0, 150.0, 50.0)[None, None, :]  # mean 100
    row = stats.analyse(shares, ["expert"], codes)["variants"]["expert"]
    assert row["mean"] == pytest.approx(100.0) and "Wilson" in row["method"]
    assert row["lo"] == pytest.approx(mixed_model.wilson(100.0, 20)[0]) and row["hi"] == pytest.approx(100.0)


def test_type_weighted_shares_with_rounding_are_no_zero_width_interval():
    """The eleven-type suite: abilities of 2 and 3 types, so the MultiAbility shares (110 / 5 / routes of the
    ability, as a percentage) are not exact in floating point; their mean is 100 + 1e-14 and the fitted variance a
    rounding residue. That is still a row without variance: Wilson, never a zero-width t interval."""
    codes = np.repeat(np.arange(11), 10)
    ability_routes = np.array([20, 20, 20, 20, 20, 20, 20, 20, 30, 30, 30])[codes]
    shares = (100.0 * 110 / (5 * ability_routes))[None, None, :]
    assert shares.mean() != 100.0  # the rounding this test is about
    row = stats.analyse(shares, ["expert"], codes)["variants"]["expert"]
    assert "Wilson" in row["method"] and row["hi"] - row["lo"] > 1.0
    assert row["lo"] == pytest.approx(mixed_model.wilson(100.0, 110)[0]) and row["hi"] == pytest.approx(100.0)


def test_the_clip_bootstrap_rho_is_spearman_of_the_resampled_frames():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(9)
    x, y = rng.integers(0, 20, 60).astype(float), rng.normal(0, 1, 60)  # ties in x on purpose
    clips = np.repeat(np.arange(6), 10)
    counts = np.array([[2, 0, 1, 0, 3, 0], [1, 1, 1, 1, 1, 1]])
    ours = spearman._weighted_spearman(x, y, counts[:, clips].astype(float))
    for row, value in zip(counts, ours):
        pick = np.concatenate([np.flatnonzero(clips == c) for c, k in enumerate(row) for _ in range(k)])
        assert value == pytest.approx(spearmanr(x[pick], y[pick]).statistic)
