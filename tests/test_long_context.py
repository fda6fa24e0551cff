"""Whole-trial (long-context) models: causality, padding, streaming, augmentation, rates, training end to end."""

import json
import math

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer import forecasts
from surgformer.data.channels import Inputs
from surgformer.data.jigsaws import load_task
from surgformer.data.trials import Augment, Columns, augment
from surgformer.data.windows import Sequences
from surgformer.forecasts import time_to_change
from surgformer.models import build_trial_model
from surgformer.regimes import make_module
from surgformer.tasks.gestures import hold
from surgformer.tasks.prediction import TIME_CAP_S
from tests.conftest import TINY, compose_cfg, first_trial

MODELS = {"mstcn": {"stages": 2, "layers": 4, "width": 16, "dropout": 0.0},
          "long_transformer": {"N": 2, "heads": 2, "d_model": 16, "d_ff": 32, "dropout": 0.0, "window_s": 1.0},
          "trial_lstm": {"hidden": 16, "dropout": 0.0}}


def _model(name, causal, d_in=7, d_out=5):
    torch.manual_seed(0)
    return build_trial_model({"name": name, "causal": causal, **MODELS[name]}, d_in, d_out, hz=10,
                             refine="softmax").eval()


@pytest.mark.parametrize("name", list(MODELS))
def test_online_outputs_never_depend_on_later_frames(name):
    net = _model(name, causal=True)
    x = torch.randn(1, 60, 7)
    mask = torch.ones(1, 60, dtype=torch.bool)
    t = 33
    changed = x.clone()
    changed[:, t + 1:] = torch.randn(1, 60 - t - 1, 7) * 5
    a, b = net(x, mask)[-1], net(changed, mask)[-1]
    torch.testing.assert_close(a[:, : t + 1], b[:, : t + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(a[:, t + 1:], b[:, t + 1:])
    offline = _model(name, causal=False)  # the offline form does read later frames
    assert not torch.allclose(offline(x, mask)[-1][:, :t + 1], offline(changed, mask)[-1][:, :t + 1])


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("causal", [True, False])
def test_a_padded_batch_gives_each_trial_its_own_outputs(name, causal):
    net = _model(name, causal)
    lengths = [50, 23, 37]
    trials = [torch.randn(n, 7) for n in lengths]
    batch = torch.zeros(3, 50, 7)
    mask = torch.zeros(3, 50, dtype=torch.bool)
    for j, (x, n) in enumerate(zip(trials, lengths)):
        batch[j, :n], mask[j, :n] = x, True
    together = net(batch, mask)[-1]
    for j, (x, n) in enumerate(zip(trials, lengths)):
        alone = net(x[None], torch.ones(1, n, dtype=torch.bool))[-1]
        torch.testing.assert_close(together[j, :n], alone[0], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", list(MODELS))
def test_streaming_equals_the_offline_causal_outputs(name):
    net = _model(name, causal=True)
    x = torch.randn(1, 80, 7)  # longer than the transformer's 10-frame window and the TCN's short history
    offline = net(x, torch.ones(1, 80, dtype=torch.bool))[-1][0]
    state = net.stream_state()
    with torch.no_grad():
        online = torch.cat([net.stream_step(x[:, t], state) for t in range(80)])
    torch.testing.assert_close(online, offline, atol=1e-5, rtol=0)


def test_offline_models_do_not_stream():
    from surgformer.models import ConfigError

    for name in MODELS:
        net = _model(name, causal=False)
        with pytest.raises(ConfigError, match="causal"):
            net.stream_step(torch.randn(1, 7), net.stream_state())


def test_trials_longer_than_any_in_training_need_nothing_new():
    net = _model("long_transformer", causal=False)
    y = net(torch.randn(1, 5000, 7), torch.ones(1, 5000, dtype=torch.bool))[-1]
    assert y.shape == (1, 5000, 5) and torch.isfinite(y).all()


def _trial(synthetic_root):
    return first_trial(synthetic_root)


def test_augmentation_keeps_labels_with_their_frames(synthetic_root):
    trial = _trial(synthetic_root)
    seqs = Sequences.from_trials([trial], Inputs(arm="psm"), 10)
    cols = Columns(Inputs(arm="psm").kinds)
    rng = np.random.default_rng(0)
    feats, pos, labels = augment(Augment(rotate_deg=20, scale=0.2), cols, seqs.feats, seqs.pos, seqs.labels, rng)
    assert np.array_equal(labels, seqs.labels) and not np.allclose(feats, seqs.feats)
    # a rotation about the camera's z axis keeps z, distances in the xy plane and each rotation matrix orthonormal
    R = feats[:, cols.groups["rot"][0]].reshape(-1, 3, 3).astype(np.float64)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)
    # time warping: the trial plays faster or slower, each label stays with its frames (same segment order)
    from surgformer.segmental import segments

    f2, p2, l2 = augment(Augment(time_warp=0.3), cols, seqs.feats, seqs.pos, seqs.labels, np.random.default_rng(1))
    assert len(l2) != len(seqs.labels) and len(f2) == len(l2) == len(p2)
    assert [g for g, _, _ in segments(l2)] == [g for g, _, _ in segments(seqs.labels)]


def test_augmentation_is_off_at_validation_and_test(tmp_path):
    cfg = compose_cfg(*TINY, "task=gesture_recog", "model=mstcn", "data.hz=10", "cv.val_frac=0.2",
                      "data.augment.rotate_deg=30", "data.augment.scale=0.2", "data.augment.time_warp=0.2",
                      output_dir=tmp_path)
    module, dm = training.build(cfg, 0)
    seqs = dm.seqs
    for part in ("val", "test"):
        ds = dm.sets[part]
        for j, t in enumerate(ds.trials):
            item = ds.item(j)
            raw = seqs.feats[seqs.offsets[t]: seqs.offsets[t + 1]]
            np.testing.assert_allclose(item["k"], dm.feat_norm(raw), atol=1e-6)
    train = dm.sets["train"]
    t = train.trials[0]
    raw = dm.feat_norm(seqs.feats[seqs.offsets[t]: seqs.offsets[t + 1]])
    item = train.item(0)
    assert item["k"].shape != raw.shape or not np.allclose(item["k"], raw)
    train.set_epoch(1)
    assert not np.array_equal(train.item(0)["k"][:5], item["k"][:5])  # drawn anew each epoch


def test_rate_conversion_keeps_labels_with_their_frames(synthetic_root):
    trial = _trial(synthetic_root)
    for hz in (30, 15, 10, 5):
        step = 30 // hz
        seqs = Sequences.from_trials([trial], Inputs(arm="mtm"), hz)
        assert np.array_equal(seqs.labels, trial.labels[::step])  # sample k is frame k*step
        np.testing.assert_allclose(seqs.feats, trial.kinematics[::step, :38])
        back = hold(seqs.labels, step, len(trial.labels))  # each output held until the next kept frame
        assert len(back) == len(trial.labels) and np.array_equal(back[::step], seqs.labels)
        assert np.array_equal(back, trial.labels[(np.arange(len(trial.labels)) // step) * step])


def test_synthetic_trials_have_realistic_length_and_a_phase(synthetic_root):
    from surgformer.segmental import segments

    trials = load_task(synthetic_root, "Suturing").trials
    seconds = [len(t) / 30 for t in trials]
    assert 60 <= min(seconds) and max(seconds) <= 180
    for t in trials:  # what follows G6 depends on how many stitches came before: G4 three times, then G11
        seq = [g for g, _, _ in segments(t.labels) if g]
        after6 = [seq[i + 1] if seq[i + 1] in (4, 11) else seq[i + 2] for i, g in enumerate(seq) if g == 6]
        assert after6 == [4, 4, 4, 11]


@pytest.mark.parametrize("task, model, extra", [
    ("gesture_recog", "mstcn", []),
    ("gesture_recog", "long_transformer", ["model.causal=false"]),
    ("gesture_recog", "trial_lstm", ["data.hz=5"]),
    ("gesture_pred", "mstcn", ["task.options.head=duration"]),
    ("gesture_pred", "long_transformer", []),
    ("traj_pred", "mstcn", ["task.options.relative=true", "task.options.damped=true"]),
])
@pytest.mark.slow
def test_whole_trial_models_train_through_the_same_tasks(tmp_path, task, model, extra):
    small = [f"model.{k}={v}" for k, v in MODELS[model].items()]
    hz = [] if any(e.startswith("data.hz") for e in extra) else ["data.hz=10"]
    value = training.train(compose_cfg(*TINY, f"task={task}", f"model={model}", *small, *hz, *extra,
                                       "trainer.max_epochs=2", "trainer.enable_progress_bar=false",
                                       output_dir=tmp_path))
    rec = json.loads((tmp_path / "metrics.json").read_text())
    assert rec["regime"] == "trial" and rec["model"] == model and np.isfinite(value)
    m = rec["metrics"]
    if task == "traj_pred":
        assert value == m["test/fde"] and {"test/ade", "test/mae_d", "baseline/damped_velocity/fde"} <= set(m)
    else:
        assert value == m["test/acc"] and 0 <= m["test/acc"] <= 1
        mode = "offline" if "model.causal=false" in extra else "online"
        assert f"test/trial/{mode}/edit" in m and (tmp_path / "trials.json").is_file()
    if task == "gesture_pred":  # time to change read from the duration head's curve, capped at 10 s
        assert 0 <= m["test/time_to_change/mae_s"] <= 10
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.slow
def test_whole_trial_recogniser_scores_at_30_hz_on_the_window_models_windows(tmp_path):
    """test/acc of a 10 Hz whole-trial recogniser: its labels held to 30 Hz, averaged over the 30 Hz windows
    the window models are scored on; recomputed here from its kept outputs."""
    from surgformer.tasks.gestures import window_accuracy

    cfg = compose_cfg(*TINY, "model=mstcn", "data.hz=10", *[f"model.{k}={v}" for k, v in MODELS["mstcn"].items()],
                      "trainer.max_epochs=1", "trainer.enable_progress_bar=false", output_dir=tmp_path)
    training.train(cfg)
    from surgformer.calibrate import run_test
    from surgformer.checkpoints import load_run

    module, rec, dm = load_run(tmp_path)
    metrics = run_test(module, dm)
    total, count = 0.0, 0
    for t, v in module.test_outputs().items():
        true = dm.data.trials[t].labels
        acc, n = window_accuracy(hold(v["probs"].argmax(-1), 3, len(true)) == true, 1, 30)
        total, count = total + acc * n, count + n
    assert metrics["test/acc"] == pytest.approx(total / count, abs=1e-6)
    assert metrics["test/acc"] == pytest.approx(rec["metrics"]["test/acc"], abs=1e-6)


def _stream_equals_offline(module, trial, task_inputs):
    """Stream a whole-trial online module over a trial; compare with its offline outputs on the whole trial."""
    from surgformer.stream import Streamer

    s = Streamer(module)
    seqs = Sequences.from_trials([trial], module.inputs, module.hz)
    n = len(seqs.labels)
    outs = []
    for i, frame in enumerate(trial.kinematics[: 3 * n]):
        kw = task_inputs(i // 3, seqs) if i % 3 == 0 else {}
        out = s.step(frame, **kw)
        if i % 3 == 0:
            outs.append(out)
    return outs, seqs


def true_futures(j, seqs):
    """A trajectory stream's inputs at sample j: the true current gesture and the next second's (10 samples)."""
    idx = np.minimum(j + 1 + np.arange(10), len(seqs.labels) - 1)
    return {"gesture": int(seqs.labels[j]), "future": np.where(j + 1 + np.arange(10) < len(seqs.labels),
                                                                seqs.labels[idx], 0)}


def _offline_batch(module, seqs):
    k = ((torch.from_numpy(seqs.feats) - module.feat_mean) / module.feat_std)[None]
    p = ((torch.from_numpy(seqs.pos) - module.pos_mean) / module.pos_std)[None]
    n = k.shape[1]
    return {"k": k, "p": p, "g": torch.from_numpy(seqs.labels)[None], "mask": torch.ones(1, n, dtype=torch.bool),
            "start": torch.zeros(1, dtype=torch.long), "length": torch.tensor([n])}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODELS))
def test_streamed_whole_trial_tasks_equal_their_offline_outputs(synthetic_root, name):
    trial = _trial(synthetic_root)
    cfg = {"name": name, "causal": True, **MODELS[name]}
    torch.manual_seed(0)
    recog = make_module("gesture_recog", model=cfg, hz=10, arm="psm").eval()
    outs, seqs = _stream_equals_offline(recog, trial, lambda j, s: {})
    b = _offline_batch(recog, seqs)
    offline = recog.net(b["k"], b["mask"])[-1][0].softmax(-1)
    torch.testing.assert_close(torch.from_numpy(np.stack([o["probs"] for o in outs])), offline, atol=1e-5, rtol=0)

    # switch_margin 0: the stream's probabilities are the model's own
    pred = make_module("gesture_pred", model=cfg, hz=10, arm="psm", head="duration", switch_margin=0.0,
                       pace_prior_s=2.0).eval()
    outs, seqs = _stream_equals_offline(pred, trial, lambda j, s: {"gesture": int(s.labels[j])})
    with torch.no_grad():
        y = pred.trial_outputs(_offline_batch(pred, seqs))[-1]
        offline = pred.logprobs(y, _offline_batch(pred, seqs)["g"])[0].exp()
    torch.testing.assert_close(torch.from_numpy(np.stack([o["probs"] for o in outs])), offline, atol=1e-5, rtol=0)
    # time to change: the curve's median in the horizon, past it the kept training durations stretched to the
    # pace so far, tracked frame by frame as forecasts.pace and segments_of compute them offline
    pred.durations[:, :3] = torch.tensor([5.0, 20.0, 60.0])  # every gesture: 0.5, 2 and 6 s on the training users
    outs, _ = _stream_equals_offline(pred, trial, lambda j, s: {"gesture": int(s.labels[j])})
    kept = pred.kept_durations()
    labels, offsets = seqs.labels, np.array([0, len(seqs.labels)])
    r = forecasts.pace(labels, offsets, forecasts.mean_durations(kept, pred.n_classes), 2.0 * 10)
    since = forecasts.segments_of(labels, offsets)[0]
    stay = offline.numpy()[np.arange(len(labels)), :, labels]
    want = time_to_change(stay, labels, since, r, kept, TIME_CAP_S * 10) / 10
    assert len(set(np.round(r, 3))) > 2  # the pace moved
    np.testing.assert_allclose([o["time_to_change_s"] for o in outs], want, atol=2e-3)

    traj = make_module("traj_pred", model=cfg, hz=10, arm="psm", relative=True, damped=True).eval()
    traj.damping.fill_(0.8)
    outs, seqs = _stream_equals_offline(traj, trial, true_futures)
    with torch.no_grad():
        offline = traj.to_mm(traj.trial_paths(_offline_batch(traj, seqs))[-1][0])
    torch.testing.assert_close(torch.from_numpy(np.stack([o["future_positions_mm"] for o in outs])), offline,
                               atol=1e-4, rtol=1e-5)


def test_the_hmm_filter_is_causal_online_streams_and_smooths(synthetic_root):

    trial = _trial(synthetic_root)
    torch.manual_seed(0)
    m = make_module("gesture_recog", model={"name": "mstcn", "causal": True, **MODELS["mstcn"]}, hz=10, arm="psm",
                           filter="hmm").eval()
    stay = torch.full((16, 16), math.log(0.01 / 15))
    stay.fill_diagonal_(math.log(0.99))
    m.log_trans.copy_(stay)
    m.log_prior.fill_(-math.log(16))
    logp = torch.randn(40, 16).log_softmax(-1)
    out = m.hmm(logp)
    changed = logp.clone()
    changed[21:] = torch.randn(19, 16).log_softmax(-1)
    torch.testing.assert_close(m.hmm(changed)[:21], out[:21])  # frame t from frames up to t
    torch.testing.assert_close(out.exp().sum(-1), torch.ones(40))
    segs = lambda lp: int((lp.argmax(-1)[1:] != lp.argmax(-1)[:-1]).sum())  # noqa: E731
    assert segs(out) < segs(logp)  # sticky transitions: fewer label changes than the raw posteriors
    outs, seqs = _stream_equals_offline(m, trial, lambda j, s: {})
    b = _offline_batch(m, seqs)
    with torch.no_grad():
        offline = m.hmm(m.net(b["k"], b["mask"])[-1][0].log_softmax(-1)).exp()
    torch.testing.assert_close(torch.from_numpy(np.stack([o["probs"] for o in outs])), offline, atol=1e-5, rtol=0)
    off = make_module("gesture_recog", model={"name": "mstcn", "causal": False, **MODELS["mstcn"]}, hz=10, filter="hmm")
    off.log_trans.copy_(stay)
    off.filter_weight = 1.0
    path = off.hmm(logp).argmax(-1)  # offline: the Viterbi path, never worse in joint score than the raw labels
    score = lambda y: float(logp[torch.arange(40), y].sum() + stay[y[:-1], y[1:]].sum())  # noqa: E731
    assert score(path) >= score(logp.argmax(-1)) - 1e-4


def test_the_recogniser_learns_the_training_users_transitions(tmp_path):
    cfg = compose_cfg(*TINY, "model=mstcn", "data.hz=10", "task.options.filter=hmm", output_dir=tmp_path)
    module, dm = training.build(cfg, 0)
    counts = np.ones((16, 16))
    for i in dm.trial_split.train:
        y = dm.seqs.labels[dm.seqs.offsets[i]: dm.seqs.offsets[i + 1]]
        for a, b in zip(y[:-1], y[1:]):
            counts[a, b] += 1
    np.testing.assert_allclose(module.log_trans.exp().numpy(), counts / counts.sum(1, keepdims=True), rtol=1e-5)
