"""Issue 19.1: forecast metrics that say what comes next and when, against hand-computed values."""

import numpy as np
import pytest
import torch

from surgformer.forecasts import (
    NONE,
    change_accuracy,
    choose_hypotheses,
    coverage,
    duration_oracles,
    ece,
    endpoint_nll,
    median_remaining,
    min_of_k,
    next_from_probs,
    pace,
    segments_of,
    survival_baseline,
    switch_forecast,
)
from surgformer.tasks.prediction import mixture_logprobs


def test_segments_know_their_past_their_rest_and_what_follows():
    labels = np.array([3, 3, 3, 5, 5, 2, 7, 7])  # two trials: [3 3 3 5 5] and [2 7 7]
    elapsed, remaining, nxt = segments_of(labels, np.array([0, 5, 8]))
    assert elapsed.tolist() == [0, 1, 2, 0, 1, 0, 0, 1]
    assert remaining.tolist() == [3, 2, 1, 2, 1, 1, 2, 1]  # to the next gesture, or the trial's end
    assert nxt.tolist() == [5, 5, 5, NONE, NONE, 7, NONE, NONE]  # a trial's last gesture is followed by none


def test_change_windows_are_the_windows_where_the_gesture_changes():
    current = np.array([1, 1, 2])
    target = np.array([[1, 1, 1], [1, 4, 4], [2, 2, 3]])
    pred = np.array([[1, 1, 1], [1, 1, 4], [2, 3, 3]])
    acc, n = change_accuracy(pred, target, current)
    assert n == 2 and acc == pytest.approx(4 / 6)  # windows 1 and 2 (2 of 3 right each), not window 0
    assert np.isnan(change_accuracy(pred[:1], target[:1], current[:1])[0])


def test_the_next_gesture_is_the_most_likely_other_one_even_when_it_never_wins_a_step():
    probs = np.zeros((1, 3, 4))
    probs[0, :, 1] = 0.7  # the current gesture wins every step
    probs[0, :, 2] = [0.1, 0.1, 0.1]
    probs[0, :, 3] = [0.2, 0.2, 0.0]
    assert next_from_probs(probs, np.array([1])).tolist() == [3]  # mass 0.4 against 0.3, never above 0.7


def test_median_remaining_from_a_survival_curve():
    # a constant hazard h = 0.2 per step: S_j = 0.8^j <= 1/2 from j = 4 on, inside a 5-step horizon or past a
    # 2-step one (continued at the last step's hazard)
    h = 0.2
    assert median_remaining((1 - h) ** np.arange(1, 6)[None])[0] == 4
    assert median_remaining((1 - h) ** np.arange(1, 3)[None])[0] == 4
    assert median_remaining(np.array([[1.0, 0.0, 0.0]]))[0] == 2  # certain to end at step 2
    assert median_remaining(np.array([[0.9, 0.9, 0.9]]))[0] > 1000  # no hazard at the end: far beyond any cap
    # the duration head's mixture gives its survival as the current gesture's probability per step
    P = 5
    hazard = torch.full((1, P + 4), 0.0)
    hazard[0, :P] = torch.logit(torch.tensor(h))
    lp = mixture_logprobs(hazard, torch.tensor([1]), P)
    assert np.allclose(lp[0, :, 1].exp().numpy(), (1 - h) ** np.arange(1, P + 1), atol=1e-6)


def test_survival_baseline_uses_the_segments_that_outlast_the_time_spent():
    durations = {4: np.array([2, 5, 10]), 6: np.array([3])}
    current, elapsed = np.array([4, 4, 4, 6, 9]), np.array([0, 3, 10, 5, 0])
    rem, p = survival_baseline(durations, current, elapsed, cap=6, horizon=2)
    # G4, nothing spent: remaining 2, 5, 10 -> capped 2, 5, 6
    assert rem[0] == pytest.approx(13 / 3) and p[0] == pytest.approx(1 / 3)
    assert rem[1] == pytest.approx((2 + 6) / 2) and p[1] == pytest.approx(1 / 2)  # 5-3=2, 10-3=7 -> cap 6
    assert rem[2] == 1 and p[2] == 1  # past every G4 seen: ends at the next sample
    assert rem[3] == 1 and rem[4] == 1  # G6 longer than any seen; G9 never seen
    # pace 1 is the plain baseline; pace 2 stretches every G4 to 4, 10, 20 samples
    same = survival_baseline(durations, current, elapsed, cap=6, horizon=2, pace=np.ones(5))
    assert np.allclose(same[0], rem) and np.allclose(same[1], p)
    slow, p2 = survival_baseline(durations, current[:2], elapsed[:2], cap=6, horizon=2, pace=np.array([2.0, 2.0]))
    assert slow[0] == pytest.approx((4 + 6 + 6) / 3) and p2[0] == 0  # nothing ends within 2 samples now
    assert slow[1] == pytest.approx((1 + 6 + 6) / 3) and p2[1] == pytest.approx(1 / 3)  # 4-3, 10-3, 20-3
    # level: a quantile of the same remaining durations instead of their mean (G4, nothing spent: 2, 5, 6)
    med, p3 = survival_baseline(durations, current[:2], elapsed[:2], cap=6, horizon=2, level=0.5)
    assert med.tolist() == [5, 4] and np.allclose(p3, p[:2])  # the chance of a change stays the share
    q = survival_baseline(durations, current[:2], elapsed[:2], cap=6, horizon=2, level=np.array([0.25, 1.0]))[0]
    assert q.tolist() == [3.5, 6]  # between 2 and 5 a quarter of the way (linear); the largest, 7 capped at 6
    # all windows at once give what the definition gives window by window (mean, numpy's quantiles, paces)
    rng = np.random.default_rng(0)
    durations = {g: rng.integers(1, 60, rng.integers(1, 30)) for g in range(5)}
    current, elapsed, pace = rng.integers(0, 6, 400), rng.integers(0, 80, 400), rng.uniform(0.5, 2, 400)
    level = np.where(rng.random(400) < 0.5, np.nan, rng.uniform(0, 1, 400))
    rem, p = survival_baseline(durations, current, elapsed, 40, 10, pace, level)
    for i in range(400):
        d = pace[i] * durations.get(current[i], np.zeros(0))
        left = np.minimum(d[d > elapsed[i]] - elapsed[i], 40)
        want = (left.mean() if np.isnan(level[i]) else np.quantile(left, level[i])) if len(left) else 1
        assert rem[i] == pytest.approx(want, rel=1e-12)
        assert p[i] == (pytest.approx((left <= 10).mean()) if len(left) else 1)


def test_time_to_change_is_the_median_of_the_curve_continued_by_the_training_durations():
    """Inside the horizon the curve's median; past it S(P + x) = S_P S_tail(x), whose median is the tail's
    (1 - 1/(2 S_P)) quantile: with S_P = 1 the tail's median, with S_P = 0.8 its 0.375 quantile."""
    from surgformer.forecasts import time_to_change

    durations = {1: np.array([1, 4, 10])}  # 2 samples spent + a 2-step horizon: the 4 and 10 outlast it
    stay = np.array([[0.6, 0.4], [1.0, 1.0], [0.9, 0.8]])
    got = time_to_change(stay, np.array([1, 1, 1]), np.zeros(3, int), np.ones(3), durations, cap=20)
    # tail past step 2: 4-2 = 2 and 10-2 = 8 samples; the 0.375 quantile 2 + 0.375 * 6 = 4.25
    assert got.tolist() == [2, 2 + 5, 2 + 4.25]
    assert time_to_change(stay[1:2], np.array([1]), np.zeros(1, int), np.ones(1), durations, cap=6)[0] == 6


def test_pace_is_the_surgeons_speed_over_the_finished_segments_so_far():
    mean = np.array([np.inf, 4.0, 2.0, np.inf])  # G1 takes 4 samples, G2 2 on the training users; G3 never seen
    labels = np.array([1] * 8 + [2] * 4 + [3] * 2 + [1, 1] + [2] * 3)
    r = pace(labels, np.array([0, 16, 19]), mean, prior=4.0)
    # trial 1: G1 (8 samples, expected 4), then G2 (4, expected 2), then G3 (unseen: not counted), then G1
    assert np.allclose(r[:8], 1.0)  # nothing finished yet
    assert np.allclose(r[8:12], (8 + 4) / (4 + 4))
    assert np.allclose(r[12:14], (12 + 4) / (6 + 4))
    assert np.allclose(r[14:16], (12 + 4) / (6 + 4))  # G3 is not counted
    assert np.allclose(r[16:], 1.0)  # a new trial starts afresh
    unlabelled = labels.copy()
    unlabelled[:8] = NONE  # no estimate yet: not counted
    assert np.allclose(pace(unlabelled, np.array([0, 16, 19]), mean, 4.0)[8:12], 1.0)
    assert np.array_equal(pace(labels, np.array([0, 19]), mean, prior=np.inf), np.ones(19))
    # no later sample changes a sample's pace
    later = labels.copy()
    later[10:] = 2
    one = np.array([0, 19])
    assert np.array_equal(pace(later, one, mean, 4.0)[:10], pace(labels, one, mean, 4.0)[:10])


def test_a_switch_forecast_holds_until_its_step_then_takes_the_next_gesture():
    out = switch_forecast(np.array([3, 4, 5]), np.array([2, 1, 9]), np.array([7, NONE, 6]), 3)
    assert out.tolist() == [[3, 7, 7], [4, 4, 4], [5, 5, 5]]  # NONE: holds; a change past the horizon: holds


def test_duration_oracles_against_hand_computed_values():
    # window 0: gesture 0 just started, ends after 2 samples (a change window: [0, 1]); window 1: gesture 1, one
    # sample in, 5 to go (no change within the 2-step horizon)
    w = {"current": np.array([0, 1]), "elapsed": np.array([0, 1]), "remaining": np.array([2, 5]),
         "next": np.array([1, 0]), "target": np.array([[0, 1], [1, 1]]), "pace": np.array([0.5, 1.0])}
    train, own = {0: np.array([4]), 1: np.array([2, 6])}, {0: np.array([2]), 1: np.array([6])}
    follow = np.array([[0, 3], [2, 0]])  # 1 always follows 0, 0 follows 1
    out = duration_oracles(w, train, own, follow, horizon=2, cap=10)
    # survival mean: [4] -> 4 (truth 2); [2, 6] outlasting 1 sample -> [1, 5], mean 3 (truth 5): both off by 2
    assert out["time_to_change/survival"] == pytest.approx(2.0)
    assert out["time_to_change/survival_median"] == pytest.approx(2.0)  # medians 4 and 3
    assert out["time_to_change/true_pace"] == pytest.approx(2.0)  # (2 + 6) / (4 + 4) = 1: no stretch
    assert out["time_to_change/pace"] == pytest.approx(1.0)  # window 0 at pace 0.5: [2] -> 2, exact
    assert out["time_to_change/true_gesture_pace"] == 0.0  # 2/4 and 6/4: [2] -> 2, [3, 9] - 1 -> median 5
    assert out["time_to_change/own_durations"] == 0.0
    assert out["change/hold"] == 0.5  # the one change window, [0, 0] against [0, 1]
    assert out["change/next_known+survival_median"] == 0.5  # the change predicted at 4 samples: holds
    assert out["change/next_known+own_durations"] == 1.0 and out["change/next_known+pace"] == 1.0
    assert out["change/time_known+grammar"] == 1.0  # the grammar's successor of 0 is 1
    # a surgeon twice as fast as the training users ((2 + 2) / (4 + 4)): [4] -> [2], exact; [1, 3] - 1 -> 2 (truth 5)
    faster = duration_oracles(w, train, {0: np.array([2]), 1: np.array([2])}, follow, horizon=2, cap=10)
    assert faster["time_to_change/true_pace"] == pytest.approx(1.5)


def test_ece_of_a_calibrated_and_an_overconfident_forecast():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=20000)
    outcome = rng.uniform(size=20000) < p  # events happen as often as predicted
    err, points = ece(p, outcome)
    assert err < 0.02 and len(points) == 10 and all(abs(a - b) < 0.05 for a, b, _ in points)
    err, points = ece(np.full(100, 0.9), np.r_[np.ones(50), np.zeros(50)])  # says 90%, happens half the time
    assert err == pytest.approx(0.4) and points == [(pytest.approx(0.9), 0.5, 100)]


def test_best_of_k_with_one_hypothesis_is_ade_and_fde():
    rng = np.random.default_rng(0)
    true, pred = rng.normal(size=(7, 4, 6)), rng.normal(size=(7, 4, 6))
    ade, fde = min_of_k(pred[:, None], true)
    err = (np.linalg.norm((pred - true)[..., :3], axis=-1) + np.linalg.norm((pred - true)[..., 3:], axis=-1)) / 2
    assert np.allclose(ade, err.mean(1)) and np.allclose(fde, err[:, -1])
    # a second hypothesis that is exact wins on every window
    ade, fde = min_of_k(np.stack([pred, true], 1), true)
    assert np.allclose(ade, 0) and np.allclose(fde, 0)
    # best-of-1 over the most likely: the exact hypothesis counts only on the windows where it is the likelier
    logw = np.log(np.where(np.arange(7)[:, None] < 3, [[0.3, 0.7]], [[0.6, 0.4]]))
    top, top_w = choose_hypotheses(np.stack([pred, true], 1), logw, np.ones((7, 2, 6)), 1, "top")
    ade, fde = min_of_k(top, true)
    assert np.allclose(fde[:3], 0) and np.allclose(fde[3:], err[3:, -1]) and np.allclose(ade[3:], err[3:].mean(1))
    assert np.allclose(top_w[:, 0], np.log(np.where(np.arange(7) < 3, 0.7, 0.6)))


def test_covering_hypotheses_find_separate_modes_and_spread_over_one():
    P, ramp = 5, (np.arange(1, 6) / 5)[:, None]
    # two tight modes far apart, one likely: cover keeps both (top-1 of them would be the likely one alone)
    ends = np.array([[[10.0, 0, 0, 0, 0, 0], [-10.0, 0, 0, 0, 0, 0]]])
    paths = ends[:, :, None] * ramp
    logw = np.log([[0.8, 0.2]])
    h, hw = choose_hypotheses(paths, logw, np.full((1, 2, 6), 0.01), 2, "cover")
    order = np.argsort(-h[0, :, -1, 0])
    assert np.allclose(h[0, order], paths[0], atol=0.01)  # each hypothesis is one mode's path, as it was
    assert np.allclose(np.exp(hw[0, order]), [0.8, 0.2], atol=0.1)  # weighted by the draws in its cell
    # one broad Gaussian, two equal modes at its centre: the two most likely are one guess twice; two that cover
    # it sit apart, and under the forecast itself (its own draws) their best-of-2 is smaller
    rng = np.random.default_rng(0)
    paths, logw, sigma = np.zeros((300, 2, P, 6)), np.log(np.full((300, 2), 0.5)), np.full((300, 2, 6), 3.0)
    h, _ = choose_hypotheses(paths, logw, sigma, 2, "cover")
    true = rng.normal(0, 3.0, (300, 6))[:, None] * ramp
    assert min_of_k(h, true)[1].mean() < 0.97 * min_of_k(paths, true)[1].mean()
    assert np.allclose(h[:, :, 0], h[:, :, -1] / P)  # the paths reach their endpoints linearly from the centre
    assert (np.abs(h[:, 0, -1] - h[:, 1, -1]).sum(-1) > 1.0).all()


def test_likelihood_and_coverage_of_known_gaussians():
    rng = np.random.default_rng(0)
    n = 4000
    mu, sigma, logw = np.zeros((n, 1, 6)), np.full((n, 1, 6), 2.0), np.zeros((n, 1))
    end = rng.normal(0, 2.0, (n, 6))
    c = coverage(end, mu, sigma, logw)
    assert abs(c[0.5] - 0.5) < 0.03 and abs(c[0.9] - 0.9) < 0.02  # a calibrated forecast covers as it says
    assert coverage(end * 3, mu, sigma, logw)[0.9] < 0.5  # an overconfident one does not
    nll = endpoint_nll(end[:1], mu[:1], sigma[:1], logw[:1])[0]
    assert nll == pytest.approx(0.5 * (end[0] ** 2).sum() / 4 + 6 * np.log(2.0) + 3 * np.log(2 * np.pi))
    # a mixture of two equal modes: the likelihood halves each component's
    two = endpoint_nll(np.zeros((1, 6)), np.zeros((1, 2, 6)), np.ones((1, 2, 6)), np.log(np.full((1, 2), 0.5)))
    assert two[0] == pytest.approx(endpoint_nll(np.zeros((1, 6)), np.zeros((1, 1, 6)), np.ones((1, 1, 6)),
                                                np.zeros((1, 1)))[0])


@pytest.mark.parametrize("ensemble", [1, 2])
def test_a_k_mode_trajectory_model_streams_its_modes_as_offline(synthetic_root, ensemble):
    """Also an ensemble of two 3-mode models: its one mixture of 6 modes streams as it scores offline."""
    from surgformer.regimes import make_module
    from tests.test_long_context import MODELS, _offline_batch, _stream_equals_offline, _trial, true_futures

    trial = _trial(synthetic_root)
    torch.manual_seed(0)
    traj = make_module("traj_pred", model={"name": "mstcn", "causal": True, **MODELS["mstcn"]}, hz=10, arm="psm",
                       relative=True, damped=True, modes=3, ensemble=ensemble, point="mode", hypotheses="top").eval()
    traj.damping.fill_(0.8)
    outs, seqs = _stream_equals_offline(traj, trial, true_futures)
    with torch.no_grad():
        paths, logw, log_sigma = traj.trial_modes(_offline_batch(traj, seqs))[-1]
    modes = torch.from_numpy(np.stack([o["modes_mm"] for o in outs]))
    torch.testing.assert_close(modes, traj.to_mm(paths[0]), atol=1e-4, rtol=1e-5)
    weights = np.stack([o["mode_weights"] for o in outs])
    np.testing.assert_allclose(weights, logw[0].exp().numpy(), atol=1e-5)
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-5)
    best = weights.argmax(1)
    np.testing.assert_allclose(np.stack([o["future_positions_mm"] for o in outs]),
                               modes.numpy()[np.arange(len(best)), best], atol=1e-4)
    sigma = np.stack([o["mode_sigma_mm"] for o in outs])
    assert sigma.shape == (len(outs), 3 * ensemble, 10, 6) and "hypotheses_mm" not in outs[0]
    # hypotheses=cover: each frame also streams the 3 paths best-of-3 scores offline (from its mixture, its draws)
    traj.set_test_option("hypotheses", "cover")
    last = _stream_equals_offline(traj, trial, true_futures)[0][-1]
    want, want_w = traj.best_of_k(modes.numpy()[-1:], np.log(weights[-1:]), sigma[-1:, :, -1])
    np.testing.assert_allclose(last["hypotheses_mm"], want[0], atol=1e-3)
    np.testing.assert_allclose(last["hypothesis_weights"], np.exp(want_w[0]), atol=1e-6)
