"""Calibration of the study's inference on simulated studies whose truth is known (issue 17).

Each scenario draws 2000 studies of the default design (4 variants x 5 seeds x 100 routes, 10 scenario types x
10 routes) from the model of docs/study.md with given variance components, all at once (``[rep, variant, seed,
route]``), fits them with the vectorised closed form that :func:`moedrive.study.stats.analyse` uses, and checks
the error rates the report claims: 95% intervals cover the true means 93-97% of the time, a pair of equal
variants is called different at p < 0.05 at most 6% of the time, and Holm over the six pairs of four equal
variants flags at least one pair at most 6% of the time. Fixed RNG seeds: the test is deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from moedrive.study import mixed_model, power, stats

V, S, R, T = 4, 5, 100, 10
REPS = 2000
CODES = np.repeat(np.arange(T), R // T)
NAMES = ["single_expert", "vanilla_moe", "scenario_moe", "geminus"]
PAIRS = stats.pair_keys(range(V))

# variance components in DS^2: model (seed within variant), route (within type), route x variant, residual
SCENARIOS = {
    "route-dominated": dict(model=0.5, route=600.0, rv=20.0, res=100.0),
    "README split": dict(model=4.2, route=600.0, rv=60.0, res=220.0),  # stats.DEFAULT_COMPONENTS
    "seed-dominated": dict(model=40.0, route=300.0, rv=10.0, res=100.0),
    "stratified type effects": dict(model=4.2, route=300.0, rv=60.0, res=220.0, type_sd=25.0, vt_sd=8.0),
}


def _simulate(rng, model, route, rv, res, type_sd=5.0, vt_sd=0.0, shift=None):
    """Scores [REPS, V, S, R] and the true variant means (the fixed effects averaged over the fixed types)."""
    shift = np.zeros(V) if shift is None else np.asarray(shift, float)
    gamma = rng.normal(0.0, type_sd, T)
    vt = rng.normal(0.0, vt_sd, (V, T))
    vt -= vt.mean(axis=1, keepdims=True)  # variant x type effects that cancel over the types
    fixed = 70.0 + shift[:, None] + gamma[None, CODES] + vt[:, CODES]  # [V, R]
    y = (
        fixed[None, :, None, :]
        + rng.normal(0.0, np.sqrt(route), (REPS, 1, 1, R))
        + rng.normal(0.0, np.sqrt(rv), (REPS, V, 1, R))
        + rng.normal(0.0, np.sqrt(model), (REPS, V, S, 1))
        + rng.normal(0.0, np.sqrt(res), (REPS, V, S, R))
    )
    return y, fixed.mean(axis=1)


def _simulate_binary(rng, shift=None):
    """0/100 successes from a probit model: P(success) = Phi(mu_v + type + route + route x variant + model)."""
    shift = np.zeros(V) if shift is None else np.asarray(shift, float)
    gamma = rng.normal(0.0, 0.5, T)
    sd = {"route": 0.6, "rv": 0.3, "model": 0.15}
    latent = (
        0.6
        + shift[None, :, None, None]
        + gamma[None, None, None, CODES]
        + rng.normal(0.0, sd["route"], (REPS, 1, 1, R))
        + rng.normal(0.0, sd["rv"], (REPS, V, 1, R))
        + rng.normal(0.0, sd["model"], (REPS, V, S, 1))
    )
    y = 100.0 * (latent + rng.normal(0.0, 1.0, latent.shape) > 0)
    scale = np.sqrt(1.0 + sum(v**2 for v in sd.values()))
    truth = 100.0 * norm.cdf((0.6 + shift[:, None] + gamma[None, CODES]) / scale).mean(axis=1)
    return y, truth


def _intervals(y, weights):
    f = mixed_model.combination(y, np.asarray(weights, float), CODES)
    lo, hi, p = mixed_model.t_interval(f["mean"], f["se"], f["df"])
    return f, lo, hi, p


def _rates(y, truth):
    covered = []
    for v in range(V):
        _, lo, hi, _ = _intervals(y, np.eye(V)[v])
        covered.append((lo <= truth[v]) & (truth[v] <= hi))
    pair_cover, p_values = [], []
    for a, b in PAIRS:
        _, lo, hi, p = _intervals(y, np.eye(V)[a] - np.eye(V)[b])
        true = truth[a] - truth[b]
        pair_cover.append((lo <= true) & (true <= hi))
        p_values.append(p)
    p = np.stack(p_values, axis=-1)  # [REPS, pairs]
    return {
        "variant coverage": float(np.mean(covered)),
        "pair coverage": float(np.mean(pair_cover)),
        "type I": float(np.mean(p < 0.05)),
        "Holm FWE": float(np.mean((mixed_model.holm(p) < 0.05).any(axis=-1))),
    }


@pytest.mark.parametrize("name", [*SCENARIOS, "binary success"])
def test_intervals_cover_and_tests_hold_their_level(name):
    rng = np.random.default_rng(17 + list([*SCENARIOS, "binary success"]).index(name))
    y, truth = _simulate_binary(rng) if name == "binary success" else _simulate(rng, **SCENARIOS[name])
    rates = _rates(y, truth)
    assert 0.93 <= rates["variant coverage"] <= 0.97, (name, rates)
    assert 0.93 <= rates["pair coverage"] <= 0.97, (name, rates)
    assert rates["type I"] <= 0.06, (name, rates)
    assert rates["Holm FWE"] <= 0.06, (name, rates)
    # and the batch closed form is what analyse() reports, number for number
    for rep in range(2):
        out = stats.analyse(y[rep], NAMES, CODES, power=False)
        f, lo, hi, p = _intervals(y[rep : rep + 1], np.eye(V)[3] - np.eye(V)[0])
        pair = out["pairs"]["geminus-single_expert"]
        assert pair["mean"] == pytest.approx(float(f["mean"][0]))
        assert pair["df"] == pytest.approx(float(f["df"][0]))
        assert pair["p"] == pytest.approx(float(p[0]))
        if pair["method"].startswith("t,"):
            assert (pair["lo"], pair["hi"]) == pytest.approx((float(lo[0]), float(hi[0])))


def test_the_old_route_only_test_would_fail_where_the_model_does_not():
    """Seeds averaged before a route-wise test: with seed-dominated variation and no true difference the
    route-only t test rejects far more than 5%; the mixed model's does not (the failure issue 17 measured)."""
    rng = np.random.default_rng(99)
    y, truth = _simulate(rng, **SCENARIOS["seed-dominated"])
    d = y[:, 3].mean(axis=1) - y[:, 0].mean(axis=1)  # [REPS, R]: per-route differences, seeds averaged
    t = d.mean(axis=-1) / (d.std(axis=-1, ddof=1) / np.sqrt(R))
    route_only = float(np.mean(2 * norm.sf(np.abs(t)) < 0.05))
    assert route_only > 0.3
    assert _rates(y, truth)["type I"] <= 0.06


def test_a_true_difference_is_found_as_often_as_the_power_analysis_says():
    comps = {"model": 4.2, "route": 600.0, "route_x_variant": 60.0, "residual": 220.0}
    planned = power.power_analysis(comps, S, R, T)
    delta = planned["detectable_difference"]
    rng = np.random.default_rng(5)
    y, _ = _simulate(rng, 4.2, 600.0, 60.0, 220.0, shift=[0.0, 0.0, 0.0, delta])
    _, _, _, p = _intervals(y, np.eye(V)[3] - np.eye(V)[0])
    assert 0.76 <= float(np.mean(p < 0.05)) <= 0.84  # 80% planned
