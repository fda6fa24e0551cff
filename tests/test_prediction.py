"""Prediction and trajectory beyond the paper (issue 13): translation invariance, inputs that use no later frame,
FDE/ADE and every trivial baseline against its definition on small cases."""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from surgformer import forecasts
from surgformer.data.channels import Inputs
from surgformer.data.windows import Sequences, Split, WindowSpec
from surgformer.errors import ConfigError
from surgformer.metrics import trajectory_errors
from surgformer.regimes import make_module
from surgformer.tasks.context import ContextState, gesture_context
from surgformer.tasks.prediction import mixture_logprobs
from surgformer.tasks.trajectory import baseline_paths, damped_sum, fit_damping


def test_fde_and_ade_equal_hand_computed_values():
    true = torch.zeros(1, 2, 6)
    pred = torch.zeros(1, 2, 6)
    pred[0, 0, :3] = torch.tensor([3.0, 4.0, 0.0])  # left tooltip 5 mm off at step 1
    pred[0, 1, :3] = torch.tensor([0.0, 0.0, 2.0])  # 2 mm off at the last step
    pred[0, 1, 3:] = torch.tensor([1.0, 2.0, 2.0])  # right tooltip 3 mm off at the last step
    m = trajectory_errors(pred, true, "test/")
    assert m["test/fde1"] == pytest.approx(2.0) and m["test/fde2"] == pytest.approx(3.0)
    assert m["test/fde"] == pytest.approx(2.5)
    assert m["test/ade1"] == pytest.approx(3.5) and m["test/ade2"] == pytest.approx(1.5)
    assert m["test/ade"] == pytest.approx(2.5)
    # the paper's d is the distance from the camera: |d_pred - d_true| at the last step
    assert m["test/mae_d1"] == pytest.approx(2.0) and m["test/mae_d2"] == pytest.approx(3.0)
    assert m["test/mae_z1"] == pytest.approx(2.0) and m["test/rmse_y2"] == pytest.approx(2.0)


def _dm(pos, labels, obs=2, pred=3, train=None):
    """A minimal data module of one trial: every window of obs + pred samples is a test (and training) window."""
    seqs = Sequences(feats=np.zeros((len(labels), 1), np.float32), pos=np.asarray(pos, np.float32),
                     labels=np.asarray(labels), offsets=np.array([0, len(labels)]), names=["T_B001"], users=["B"],
                     numbers=[1])
    spec = WindowSpec(0, obs, pred)
    starts = seqs.starts(spec.span)
    split = Split(starts if train is None else train, starts[:0], starts, "one trial")
    trial_split = SimpleNamespace(train=[0], val=[], test=[0])
    return SimpleNamespace(seqs=seqs, spec=spec, split=split, trial_split=trial_split,
                           split_frames=lambda part: seqs.covered(getattr(split, part), spec.span))


def test_trajectory_baselines_equal_their_definitions():
    t = np.arange(8, dtype=np.float64)
    pos = np.stack([t ** 2, 2 * t, np.ones(8), -t, np.zeros(8), t], 1)  # mm
    dm = _dm(pos, np.zeros(8, int))
    true, guesses = baseline_paths(dm, "test", damping=0.5)
    # window 0: observed samples 0, 1 (last 1), predicted 2, 3, 4
    np.testing.assert_allclose(true[0].numpy(), pos[2:5])
    np.testing.assert_allclose(guesses["constant_position"][0].numpy(), np.repeat(pos[1:2], 3, 0))
    v = pos[1] - pos[0]
    np.testing.assert_allclose(guesses["constant_velocity"][0].numpy(), pos[1] + np.arange(1, 4)[:, None] * v)
    np.testing.assert_allclose(guesses["damped_velocity"][0].numpy(),
                               pos[1] + np.array([0.5, 0.75, 0.875])[:, None] * v)
    np.testing.assert_allclose(damped_sum(1.0, 3).numpy(), [1, 2, 3])
    np.testing.assert_allclose(damped_sum(0.0, 3).numpy(), [0, 0, 0])
    # on constant-velocity motion the fitted damping is 1 (constant velocity is exact)
    line = np.stack([t, t, t, -t, -t, -t], 1) * 0.7
    assert fit_damping(_dm(line, np.zeros(8, int))) == 1.0
    assert fit_damping(_dm(np.ones((8, 6)), np.zeros(8, int))) == 0.0  # nothing moves: constant position


def test_gesture_baselines_equal_their_definitions():
    # training transcription: 1 1 1 2 2 | 1 1 1 2 2 ... : G1 lasts 3 samples then G2 follows
    labels = np.array([1, 1, 1, 2, 2] * 4)
    dm = _dm(np.zeros((20, 6)), labels, obs=3, pred=3)
    m = make_module("gesture_pred", model={}, hz=10, t_obs=0.3, t_pred=0.3)
    follow, durations = m.training_segments(dm)
    nxt = follow.argmax(1)
    mean_dur = forecasts.mean_durations(durations, m.n_classes)
    assert nxt[1] == 2 and nxt[2] == 1 and mean_dur[1] == 3 and mean_dur[2] == 2
    assert follow[1, 2] == 4 and follow[2, 1] == 3 and follow.sum() == 7  # 8 segments: 1 2 1 2 1 2 1 2
    b = m.baselines(dm)
    starts = dm.split.test
    last = labels[starts + 2]
    fut = labels[starts[:, None] + 3 + np.arange(3)]
    assert b["baseline/previous_gesture/acc"] == pytest.approx((fut == last[:, None]).mean())
    since = forecasts.segments_of(labels, dm.seqs.offsets)[0][starts + 2]
    want = np.where(since[:, None] + 1 + np.arange(1, 4) > mean_dur[last][:, None], nxt[last][:, None],
                    last[:, None])
    assert b["baseline/grammar/acc"] == pytest.approx((want == fut).mean())
    # the grammar knows this task's durations: better than holding (it misses only two changes within a horizon)
    assert b["baseline/grammar/acc"] > b["baseline/previous_gesture/acc"] + 0.2
    assert b["baseline/majority/acc"] == pytest.approx((fut == 1).mean())  # G1 is the commonest training label


def test_grammar_weight_multiplies_the_next_gesture_by_the_training_grammar():
    """grammar_weight w: the next gesture maximises log q(c) + w log P(c | current), P the training users'
    transition counts plus one half, normalised; w = 0 is the model alone. Fitted by fit_to, offline = stream."""
    labels = np.array([1, 1, 1, 2, 2] * 4)  # training: 1 -> 2 four times, 2 -> 1 three times
    dm = _dm(np.zeros((20, 6)), labels, obs=3, pred=3)
    small = {"name": "mstcn", "stages": 1, "layers": 2, "width": 8, "dropout": 0.0}
    m = make_module("gesture_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, head="duration",
                    grammar_weight=2.0, hold_prior=False, baseline_prior=False)
    dm.feat_norm = SimpleNamespace(mean=np.zeros(m.n_feat), std=np.ones(m.n_feat))
    dm.pos_norm = SimpleNamespace(mean=np.zeros(6), std=np.ones(6))
    m.fit_to(dm)
    C = m.n_classes
    counts = np.full(C, 0.5)
    counts[2] += 4
    np.testing.assert_allclose(m.next_prior(np.array([1]))[0], 2 * np.log(counts / counts.sum()))
    # the model's mass: G3 0.30 against G2 0.25 over the horizon; the grammar's G2 (4.5 of 12 counts) against G3 (0.5)
    probs = np.zeros((1, 3, C))
    probs[0, :, 1] = 0.8
    probs[0, :, 3], probs[0, :, 2] = 0.1, [0.05, 0.1, 0.1]
    assert forecasts.next_from_probs(probs, np.array([1])).tolist() == [3]
    assert forecasts.next_from_probs(probs, np.array([1]), m.next_prior(np.array([1]))).tolist() == [2]
    m.options = replace(m.options, grammar_weight=0.0)
    assert forecasts.next_from_probs(probs, np.array([1]), m.next_prior(np.array([1]))).tolist() == [3]
    # the stream: the head's next-gesture logits favour G3 a little, the grammar turns it to G2
    m.options = replace(m.options, grammar_weight=2.0)
    y = torch.zeros(1, 3 + C)
    y[0, 3 + 3], y[0, 3 + 2] = 1.0, 0.0
    y[0, 3 + 4:] = -1.0
    assert m.stream_output(y, {"g": [1], "since": 0, "kept": {}})["gesture_after"] == 2
    m.options = replace(m.options, grammar_weight=0.0)
    assert m.stream_output(y, {"g": [1], "since": 0, "kept": {}})["gesture_after"] == 3
    with pytest.raises(ConfigError, match="grammar_weight"):
        m.set_test_option("grammar_weight", "-1")
    # a window model's next gesture is read the same way (forecast_scores), so evaluate may set it there too
    window = make_module("gesture_pred", model={"name": "transformer", "N": 1, "h_enc": 1, "h_dec": 1}, hz=10,
                         t_obs=0.3, t_pred=0.3)
    window.set_test_option("grammar_weight", "2")
    assert window.options.grammar_weight == 2.0
    with pytest.raises(ConfigError, match="switch_margin changes the whole-trial predictors' duration head"):
        window.set_test_option("switch_margin", "0.5")


def test_duration_and_history_inputs_use_no_later_frame():
    g = torch.tensor([[3, 3, 3, 5, 5, 1, 1, 1, 1, 4]])
    x = gesture_context(g, torch.tensor([7]), hz=10, n_classes=16)
    for t in range(g.shape[1]):
        later = g.clone()
        later[:, t + 1:] = (later[:, t + 1:] + 6) % 16
        torch.testing.assert_close(gesture_context(later, torch.tensor([7]), 10, 16)[:, : t + 1], x[:, : t + 1])
    # frame 6: gesture 1 began at frame 5 (lasted 1 sample = 0.1 s), the one before was 5, 13 samples into the trial
    assert x[0, 6, 1].item() == 1 and x[0, 6, 16 + 5].item() == 1
    assert x[0, 6, 32].item() == pytest.approx(0.1 / 10) and x[0, 6, 33].item() == pytest.approx(1.3 / 100)
    assert x[0, 1, 16:32].sum() == 0  # no gesture before the first one
    state = ContextState(10, 16)  # the streaming form gives the same features frame by frame
    state.t = 7
    torch.testing.assert_close(torch.stack([state.step(int(v)) for v in g[0]]), x[0])


def test_the_duration_head_is_a_distribution_that_keeps_or_ends_the_current_gesture():
    torch.manual_seed(0)
    out = torch.randn(4, 6, 5 + 16)
    cur = torch.randint(0, 16, (4, 6))
    p = mixture_logprobs(out, cur, 5).exp()  # [4, 6, 5 steps, 16]
    torch.testing.assert_close(p.sum(-1), torch.ones(4, 6, 5))
    keep = p.gather(-1, cur[..., None, None].expand(-1, -1, 5, 1))[..., 0]
    assert (keep[..., 1:] <= keep[..., :-1] + 1e-6).all()  # the chance it goes on never grows with the horizon


def _trial_batch(module, k, p, g):
    n = k.shape[0]
    return {"k": ((torch.as_tensor(k) - module.feat_mean) / module.feat_std)[None],
            "p": ((torch.as_tensor(p) - module.pos_mean) / module.pos_std)[None], "g": torch.as_tensor(g)[None],
            "mask": torch.ones(1, n, dtype=torch.bool), "start": torch.zeros(1, dtype=torch.long),
            "length": torch.tensor([n])}


@pytest.mark.parametrize("model", [{"N": 1, "h_enc": 6, "h_dec": 11, "d_ff": 32},
                                   {"name": "mstcn", "stages": 2, "layers": 4, "width": 16, "dropout": 0.0}])
def test_translating_a_trial_changes_no_relative_trajectory_prediction(synthetic_root, model):
    from surgformer.data.jigsaws import load_task

    trial = load_task(synthetic_root, "Suturing").trials[0]
    torch.manual_seed(0)
    m = make_module("traj_pred", model=model, hz=10, arm="psm", relative=True, damped=True).eval()
    m.damping.fill_(0.7)
    seqs = Sequences.from_trials([trial], Inputs(arm="psm"), 10)
    m.set_normalization(SimpleNamespace(mean=seqs.feats.mean(0), std=seqs.feats.std(0) + 1e-3),
                        SimpleNamespace(mean=seqs.pos.mean(0), std=seqs.pos.std(0) + 1e-3))
    shift_m = np.array([0.031, -0.017, 0.052])  # metres, every tooltip position column of the trial
    moved = trial.kinematics.copy()
    for c in (0, 19, 38, 57):
        moved[:, c:c + 3] += shift_m
    moved_trial = type(trial)(trial.task, trial.user, trial.number, moved, trial.labels)
    seqs2 = Sequences.from_trials([moved_trial], Inputs(arm="psm"), 10)
    shift = np.tile(shift_m * 1000, 2)  # mm, both tooltips
    g = torch.from_numpy(seqs.labels)
    with torch.no_grad():
        if m.REGIME == "trial":
            a = m.to_mm(m.trial_paths(_trial_batch(m, seqs.feats, seqs.pos, g))[-1])
            b = m.to_mm(m.trial_paths(_trial_batch(m, seqs2.feats, seqs2.pos, g))[-1])
        else:
            idx = torch.arange(50)[:, None] + torch.arange(10)
            fut = idx[:, -1:] + 1 + torch.arange(10)

            def window(s):
                k = (torch.from_numpy(s.feats) - m.feat_mean) / m.feat_std
                p = (torch.from_numpy(s.pos) - m.pos_mean) / m.pos_std
                return m.to_mm(m.forward_batch({"k": k[idx], "g_obs": g[idx], "p_obs": p[idx], "g_fut": g[fut]}))

            a, b = window(seqs), window(seqs2)
    assert not torch.allclose(a, a[..., :1, :])  # the prediction is not trivial
    torch.testing.assert_close(b - torch.from_numpy(shift).float(), a, atol=2e-3, rtol=0)  # float32 of mm values
    assert math.isfinite(float(a.abs().max()))


def test_a_switch_margin_predicts_a_change_only_where_the_model_is_that_much_surer():
    m = make_module("gesture_pred", model={"name": "mstcn", "stages": 1, "layers": 2, "width": 8}, hz=10,
                    head="duration")
    torch.manual_seed(0)
    logp = mixture_logprobs(torch.randn(3, 7, 10 + 16), torch.randint(0, 16, (3, 7)), 10)
    g = torch.randint(0, 16, (3, 7))
    held = []
    for margin in (0.0, 0.2, 0.5, 0.99):
        m.options = replace(m.options, switch_margin=margin)
        lab = m.decide(logp, g).argmax(-1)
        held.append(float((lab == g[..., None]).float().mean()))
        p = logp.exp()
        change = lab != g[..., None]
        best = p.gather(-1, lab[..., None])[..., 0]
        cur = p.gather(-1, g[..., None, None].expand(-1, -1, 10, 1))[..., 0]
        assert (best[change] > cur[change] + margin - 1e-6).all()  # a change beats going on by the margin
    assert held == sorted(held) and held[0] < held[-1]


def test_change_temperature_divides_the_logit_of_a_change_by_each_step_at_test_time_only():
    """change_temperature T: at test time the chance that the current gesture has ended by step j, 1 - S_j, has
    its logit divided by T (a survival curve still; the next gesture's share unchanged); training reads T = 1."""
    m = make_module("gesture_pred", model={"name": "mstcn", "stages": 1, "layers": 2, "width": 8}, hz=10,
                    head="duration", hold_prior=True, change_temperature=1.0)
    torch.manual_seed(0)
    y, g = torch.randn(2, 5, 10 + 16), torch.randint(0, 16, (2, 5))

    def stay(logp):  # S_j: the chance the current gesture goes on to step j
        return logp.exp().gather(-1, g[..., None, None].expand(-1, -1, 10, 1))[..., 0]

    h = (y[..., :10] - m.hold).detach().double()
    ended = 1 - torch.sigmoid(-h).cumprod(-1)  # by hand: 1 - prod_i (1 - hazard_i)
    m.eval()
    torch.testing.assert_close(1 - stay(m.logprobs(y, g)).double(), ended, rtol=1e-5, atol=1e-6)
    m.set_test_option("change_temperature", "2.5")
    tempered = m.logprobs(y, g)
    want = torch.sigmoid(torch.logit(ended) / 2.5)
    torch.testing.assert_close(1 - stay(tempered).double(), want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(tempered.exp().sum(-1), torch.ones(2, 5, 10))
    assert (stay(tempered)[..., 1:] <= stay(tempered)[..., :-1] + 1e-6).all()
    assert (want - ended).abs().max() > 0.05  # T moved the chances
    m.train()  # the loss sees T = 1, whatever test time chose
    torch.testing.assert_close(1 - stay(m.logprobs(y, g)).double(), ended, rtol=1e-5, atol=1e-6)
    for bad in ("0", "-1"):
        with pytest.raises(ConfigError, match=r"change_temperature must be in \(0, inf\)"):
            m.set_test_option("change_temperature", bad)


def test_auto_head_is_the_duration_head_for_whole_trial_models_and_the_classifier_for_window_models():
    whole = make_module("gesture_pred", model={"name": "mstcn", "stages": 1, "layers": 2, "width": 8}, head="auto")
    window = make_module("gesture_pred", model={"name": "transformer", "N": 1, "h_enc": 1, "h_dec": 1}, head="auto")
    assert (whole.head, window.head) == ("duration", "classifier")
    assert whole.hparams.options["head"] == "duration"  # the checkpoint records what was built, not "auto"
    with pytest.raises(Exception, match="needs a whole-trial model"):
        make_module("gesture_pred", model={"name": "transformer", "N": 1, "h_enc": 1, "h_dec": 1}, head="duration")


def two_user_dm():
    """A training trial of user B (G1 lasts 3 samples, then G2 2, twice) and a test trial of user C (G1 5, G2 5),
    3-sample windows with a 3-sample horizon, 10 Hz."""
    labels = np.r_[np.array([1, 1, 1, 2, 2] * 2), np.array([1] * 5 + [2] * 5)]
    seqs = Sequences(feats=np.zeros((20, 1), np.float32), pos=np.zeros((20, 6), np.float32), labels=labels,
                     offsets=np.array([0, 10, 20]), names=["T_B001", "T_C001"], users=["B", "C"], numbers=[1, 1])
    spec = WindowSpec(0, 3, 3)
    split = Split(seqs.starts(spec.span, [0]), np.zeros(0, int), seqs.starts(spec.span, [1]), "B / C")
    return SimpleNamespace(seqs=seqs, spec=spec, split=split, trial_split=SimpleNamespace(train=[0], val=[], test=[1]),
                           split_frames=lambda part: seqs.covered(getattr(split, part), spec.span))


def test_forecast_baselines_read_the_training_users_only_and_score_by_hand():
    """The survival and grammar baselines fitted on the training trial (G1 lasts 3 samples there) and scored on
    a test trial of another user (G1 lasts 5): hand-computed (surgformer/forecasts.py has the definitions)."""
    b = make_module("gesture_pred", model={}, hz=10, t_obs=0.3, t_pred=0.3).baselines(two_user_dm())
    # last observed samples t = 2..6 of the test trial; remaining 3 2 1 5 4; the training users' G1 and G2
    # remain 1 1 1 2 1 (G1 at 3 and 4 samples outlasts every training G1: ends at the next sample)
    assert b["baseline/survival/time_to_change/mae_s"] == pytest.approx((2 + 1 + 0 + 3 + 3) / 5 / 10)
    # every training G1 (G2) lasts the same: the median is the mean; at pace 1 (nothing finished) so is the pace's
    assert b["baseline/survival_median/time_to_change/mae_s"] == pytest.approx((2 + 1 + 0 + 3 + 3) / 5 / 10)
    assert b["baseline/survival/change_prob/ece"] == pytest.approx(0.4)  # always sure of a change; 3 of 5 came
    assert b["baseline/grammar/next/acc"] == 1.0  # G1 -> G2 (the trial's last G2 has no next: not scored)
    # holding, on the windows whose gesture changes within 3 samples (t = 2, 3, 4): 2 + 1 + 0 of 9 steps
    assert b["baseline/previous_gesture/change/acc"] == pytest.approx(3 / 9)


def test_uncertain_baselines_are_fitted_on_the_training_users_only():
    """Training trial: constant velocity, so damped constant velocity is exact there (spread ~0, every exact
    scale 1); the test trial wobbles. Fitted on the test trial, the spread would be wide and the scales spread."""
    from surgformer.tasks.trajectory import uncertain_baselines

    t = np.arange(12, dtype=np.float64)
    train = np.stack([t, 2 * t, -t, t, t, t], 1)
    test = train + np.stack([np.sin(3 * t)] * 6, 1)
    pos = np.r_[train, test]
    seqs = Sequences(feats=np.zeros((24, 1), np.float32), pos=pos.astype(np.float32), labels=np.zeros(24, int),
                     offsets=np.array([0, 12, 24]), names=["T_B001", "T_C001"], users=["B", "C"], numbers=[1, 1])
    spec = WindowSpec(0, 2, 3)
    split = Split(seqs.starts(spec.span, [0]), np.zeros(0, int), seqs.starts(spec.span, [1]), "B / C")
    dm = SimpleNamespace(seqs=seqs, spec=spec, split=split, trial_split=SimpleNamespace(train=[0], val=[], test=[1]))
    b = uncertain_baselines(dm, damping=1.0, k=5)
    true, guesses = baseline_paths(dm, "test", 1.0)
    fde = trajectory_errors(guesses["damped_velocity"], true, "x/")["x/fde"]
    assert b["baseline/damped_velocity_5/min_fde@5"] == pytest.approx(fde, rel=1e-5)  # five copies of scale 1
    assert b["baseline/damped_velocity_gaussian/endpoint_nll"] > 1e4  # a spread of ~0 fitted where CV was exact
    assert b["baseline/damped_velocity_gaussian/coverage@90"] < 0.2


def test_trajectory_modes_one_is_todays_model_and_k_modes_a_mixture():
    torch.manual_seed(0)
    small = {"name": "mstcn", "stages": 1, "layers": 2, "width": 8, "dropout": 0.0}
    one = make_module("traj_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, damped=True,
                      relative=True).eval()
    B, T = 2, 9
    batch = {"k": torch.randn(B, T, one.n_feat), "p": torch.randn(B, T, 6), "g": torch.randint(0, 16, (B, T)),
             "mask": torch.ones(B, T, dtype=torch.bool), "length": torch.tensor([T, T]), "start": torch.zeros(B)}
    y = one.net(one.trial_inputs(batch), batch["mask"])[-1]
    before = torch.cat([batch["p"][:, :1], batch["p"][:, :-1]], 1)
    today = batch["p"][:, :, None] + one.guess(batch["p"], before) + y.unflatten(-1, (3, 6))
    assert one.trial_dims(one.shape)[1] == 18 and torch.allclose(one.trial_paths(batch)[-1], today)
    # correction_scale (test time) shrinks the learnt correction toward the damped guess: 0 is the guess itself
    one.set_test_option("correction_scale", "0.25")
    guess = batch["p"][:, :, None] + one.guess(batch["p"], before)
    assert torch.allclose(one.trial_paths(batch)[-1], guess + 0.25 * y.unflatten(-1, (3, 6)))
    one.set_test_option("correction_scale", "0")
    assert torch.equal(one.trial_paths(batch)[-1], guess)
    with pytest.raises(ConfigError, match="correction_scale"):
        one.set_test_option("correction_scale", "1.5")
    k3 = make_module("traj_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, modes=3, point="mode",
                     hypotheses="top")
    assert k3.trial_dims(k3.shape)[1] == 3 * (3 * 6 + 1 + 3)
    paths, logw, log_sigma = k3.trial_modes(batch)[-1]
    assert paths.shape == (B, T, 3, 3, 6) and logw.shape == (B, T, 3) and log_sigma.shape == (B, T, 3, 3)
    assert torch.allclose(logw.exp().sum(-1), torch.ones(B, T))
    best = logw.argmax(-1)
    point = k3.trial_paths(batch)[-1]
    assert torch.equal(point[1, 4], paths[1, 4, best[1, 4]])  # the point forecast: the most likely mode
    # point=mean (test time): the weights times the paths, by hand; the mixture itself does not move
    k3.set_test_option("point", "mean")
    w = logw[1, 4].exp()
    assert torch.allclose(k3.trial_paths(batch)[-1][1, 4], w[0] * paths[1, 4, 0] + w[1] * paths[1, 4, 1]
                          + w[2] * paths[1, 4, 2], atol=1e-6)
    assert torch.equal(k3.trial_modes(batch)[-1][0], paths)
    one.set_test_option("correction_scale", "1")
    one.set_test_option("point", "mean")  # one path: its mean is itself
    assert torch.allclose(one.trial_paths(batch)[-1], today)
    with pytest.raises(ConfigError, match="point must be one of"):
        k3.set_test_option("point", "median")
    with pytest.raises(ConfigError, match="task.options.point"):
        make_module("traj_pred", model=small, hz=10, arm="psm", modes=3, point="median")
    # hypotheses (test time): which 3 paths best-of-3 scores; `top` the 3 modes themselves, `cover` 3 others
    mm = (k3.to_mm(paths[1]).detach().numpy(), logw[1].detach().numpy(), np.ones((T, 3, 6)))
    assert np.array_equal(np.sort(k3.best_of_k(*mm)[0], 1), np.sort(mm[0], 1))
    k3.set_test_option("hypotheses", "cover")
    covered = k3.best_of_k(*mm)[0]
    assert covered.shape == mm[0].shape and not np.allclose(np.sort(covered, 1), np.sort(mm[0], 1))
    with pytest.raises(ConfigError, match="hypotheses must be one of"):
        k3.set_test_option("hypotheses", "all")
    k3.set_test_option("point", "mode")
    loss = k3.loss(batch)
    loss.backward()  # the mixture's likelihood trains every part of the output
    assert torch.isfinite(loss) and all(p.grad is not None for p in k3.net.parameters() if p.requires_grad)
    with pytest.raises(ConfigError, match="modes > 1 .* needs a whole-trial model"):
        make_module("traj_pred", model={"name": "transformer"}, hz=10, arm="psm", modes=3)


@pytest.mark.slow
def test_a_k_mode_trajectory_run_records_its_uncertainty_beside_the_baselines(tmp_path):
    import json

    import surgformer.run as training
    from tests.conftest import TINY, compose_cfg

    # point=mode and hypotheses=top: the point forecast is one of the 3 paths best-of-3 reads, so best-of-3 can be
    # no worse (the defaults, the mixture's mean and 3 paths that cover it, are other paths); calibrate=false keeps
    # point=mode (the validation trials may choose the mean)
    training.train(compose_cfg(*TINY, "task=traj_pred", "task.options.modes=3", "task.options.point=mode",
                               "task.options.hypotheses=top", "task.options.calibrate=false",
                               "trainer.max_epochs=1", "model.stages=1", "model.layers=3",
                               "trainer.enable_progress_bar=false", "cv.fold=B", output_dir=tmp_path))
    rec = json.loads((tmp_path / "metrics.json").read_text())
    m = rec["metrics"]
    assert m["test/min_fde@3"] <= m["test/fde"] * (1 + 1e-6) and m["test/min_ade@3"] <= m["test/ade"] * (1 + 1e-6)
    assert 0 <= m["test/coverage@50"] <= m["test/coverage@90"] <= 1 and np.isfinite(m["test/endpoint_nll"])
    for k in ("baseline/damped_velocity_3/min_fde@3", "baseline/damped_velocity_gaussian/endpoint_nll",
              "baseline/damped_velocity_gaussian/coverage@90"):
        assert k in m and k in rec["headline"]
    assert (tmp_path / "plots" / "traj_pred_modes.png").stat().st_size > 0


def test_next_weight_adds_the_next_gestures_likelihood_at_every_frame():
    from surgformer.regimes.trial.prediction import next_gestures

    g = torch.tensor([[1, 1, 2, 2, 2, 3, 0, 0], [4, 4, 4, 5, 5, 5, 5, 5]])
    length = torch.tensor([6, 8])
    # by hand: the gesture after each frame's own, -1 where the row ends first (frame 6 of row 0 is padding)
    nxt, remaining = next_gestures(g, length)
    assert nxt.tolist() == [[2, 2, 3, 3, 3, -1, -1, -1], [5, 5, 5, -1, -1, -1, -1, -1]]
    # samples until the next gesture starts, to the row's end for its last segment (as forecasts.segments_of)
    assert remaining.tolist() == [[2, 1, 3, 2, 1, 1, 0, -1], [3, 2, 1, 5, 4, 3, 2, 1]]
    small = {"name": "mstcn", "stages": 2, "layers": 2, "width": 8, "dropout": 0.0}
    torch.manual_seed(0)
    base = make_module("gesture_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, head="duration",
                       next_weight=0.0)
    torch.manual_seed(0)
    weighted = make_module("gesture_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, head="duration",
                           next_weight=0.5)
    B, T = g.shape
    batch = {"k": torch.randn(B, T, base.n_feat), "g": g, "mask": torch.arange(T)[None] < length[:, None],
             "length": length, "start": torch.zeros(B, dtype=torch.long)}
    ys = weighted.trial_outputs(batch)
    expected = 0.0
    for y in ys:  # -log q(next) at the 8 frames with a next gesture, q: softmax over the gestures but the current
        q = y[..., 3:].clone()
        q[torch.arange(B)[:, None], torch.arange(T)[None], g] = float("-inf")
        lq = q.log_softmax(-1)
        terms = [-lq[b, t, n] for b in range(B) for t, n in enumerate(nxt[b].tolist()) if n >= 0]
        expected = expected + torch.stack(terms).mean()
    assert torch.allclose(weighted.loss(batch), base.loss(batch) + 0.5 * expected, atol=1e-5)
    with pytest.raises(ConfigError, match="next_weight"):
        make_module("gesture_pred", model=small, hz=10, arm="psm", head="duration", next_weight=-1.0)
    # the task's default (1) on a model without the duration head: nothing to train, left off, not an error
    window = make_module("gesture_pred", model={"name": "transformer"}, hz=10, arm="psm", next_weight=1.0)
    classifier = make_module("gesture_pred", model=small, hz=10, arm="psm", head="classifier", next_weight=1.0)
    assert window.options.next_weight == classifier.options.next_weight == 0.0
    assert weighted.options.next_weight == 0.5


def test_the_duration_head_streams_what_comes_next_and_reads_time_to_change_from_its_curve():
    """The stream names the gesture after the current one (the head's next-gesture logits, the current one
    excluded); time to change is the survival curve's over the horizon, past it the training durations
    (stretched to the surgeon's pace); the checkpoint keeps the training users' durations and transitions."""
    g = torch.tensor([[1] * 150 + [2] * 10, [4, 4, 5, 5, 5] + [0] * 155])
    length = torch.tensor([160, 5])
    small = {"name": "mstcn", "stages": 2, "layers": 2, "width": 8, "dropout": 0.0}
    torch.manual_seed(0)
    m = make_module("gesture_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, head="duration",
                    grammar_weight=0.0).eval()
    P, C = 3, m.n_classes
    B, T = g.shape
    batch = {"k": torch.randn(B, T, m.n_feat), "g": g, "mask": torch.arange(T)[None] < length[:, None],
             "length": length, "start": torch.zeros(B, dtype=torch.long)}
    with torch.no_grad():
        y = m.trial_outputs(batch)[-1][0, 40]
        out = m.stream_output(y[None], {"g": [1], "since": 40, "kept": {}})
    assert y.shape == (P + C,)
    q = y[P: P + C].clone()
    q[1] = float("-inf")
    assert out["gesture_after"] == int(q.argmax()) != 1
    dm = two_user_dm()
    w = m.test_windows(dm)  # test windows end at t = 2..6; remaining 3 2 1 5 4 samples
    probs = np.zeros((5, P, C))
    probs[np.arange(5), :, w["current"]] = 1.0  # certain the gesture goes on over the horizon
    # the horizon (3) plus the training users' mean remaining duration past it; training G1
    # lasts 3, G2 2 samples, so past 3 samples every one has ended (1 more sample): 4 at every window
    m.options = replace(m.options, pace_prior_s=float("inf"))
    survival, _ = m.forecast_scores(dm, m.test_windows(dm), probs, probs)
    assert survival["test/time_to_change/mae_s"] == pytest.approx((1 + 2 + 3 + 1 + 0) / 5 / 10)
    # with the pace (no prior): after G1 took 5 samples against 3, G2's training durations stretch to 10/3, so
    # at t = 5 (G2 just begun) 1/3 sample remains past the horizon: 3.33 against the true 5
    m.options = replace(m.options, pace_prior_s=0.0)
    w = m.test_windows(dm)
    assert np.allclose(w["pace"], [1, 1, 1, 5 / 3, 5 / 3])
    paced, _ = m.forecast_scores(dm, w, probs, probs)
    assert paced["test/time_to_change/mae_s"] == pytest.approx((1 + 2 + 3 + 5 / 3 + 0) / 5 / 10)
    with pytest.raises(ConfigError, match="pace_prior_s"):
        m.set_test_option("pace_prior_s", "-1")
    # the checkpoint keeps the training users' segment durations (B's: G1 3 samples twice, G2 2), not the test
    # user's, for the stream; a restored module has them without the data
    dm.feat_norm = SimpleNamespace(mean=np.zeros(m.n_feat), std=np.ones(m.n_feat))
    dm.pos_norm = SimpleNamespace(mean=np.zeros(6), std=np.ones(6))
    m.fit_to(dm)
    kept = m.kept_durations()
    assert sorted(kept) == [1, 2] and kept[1].tolist() == [3, 3] and kept[2].tolist() == [2, 2]
    restored = make_module("gesture_pred", model=small, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, head="duration")
    restored.load_state_dict(m.state_dict())
    assert {g: d.tolist() for g, d in restored.kept_durations().items()} == {1: [3, 3], 2: [2, 2]}
    assert restored.transitions[1, 2] == 2 and restored.transitions[2, 1] == 1 and restored.transitions.sum() == 3


def test_segment_starts_are_the_running_latest_change_at_any_length():
    """The scatter that exports to a few graph operations equals its definition, the running maximum of the
    frames where the label changes, on rows of any length and on one row alone."""
    from surgformer.tasks.context import segment_starts

    g = torch.randint(0, 3, (4, 3000), generator=torch.Generator().manual_seed(0))
    g[:, 200:2900] = 1  # a segment longer than any table the duration prior reads
    change = torch.ones_like(g, dtype=torch.bool)
    change[:, 1:] = g[:, 1:] != g[:, :-1]
    want = torch.where(change, torch.arange(3000), 0).cummax(1).values
    assert torch.equal(segment_starts(g), want) and torch.equal(segment_starts(g[1]), want[1])
