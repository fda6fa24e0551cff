"""Decoding without ground truth (parallel decoder, scheduled sampling, beam search) and the LSTM/BiLSTM/TCN
baselines behind the same task interface."""

import pytest
import torch

from surgformer.models import ConfigError
from surgformer.models import build_window_model as build_model
from surgformer.regimes import make_module

SMALL = {"N": 1, "h_enc": 2, "h_dec": 2, "d_ff": 32}


PAPER = {"decoder": "autoregressive", "start": "random", "beam": 1}  # the paper's decoding (+experiment=paper_recog_*)


def _recog(**options):
    torch.manual_seed(0)
    model = options.pop("model", SMALL)
    return make_module("gesture_recog", model=model, hz=30, options={**PAPER, **options}).eval()


def _batch(b=4, t=30, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"k": torch.randn(b, t, 38, generator=g), "g_obs": torch.randint(0, 16, (b, t), generator=g),
            "g_prev": torch.randint(0, 16, (b,), generator=g), "trial": torch.zeros(b, dtype=torch.long),
            "t": torch.arange(b)}


def _sequence_logp(m, k, start, labels):
    """Total log-probability the decoder gives a label sequence (fed its own previous labels)."""
    tgt = torch.cat([start[:, None], m.onehot(labels[:, :-1])], 1)
    logp = m.net(k, tgt).log_softmax(-1)
    return logp.gather(-1, labels[..., None])[..., 0].sum(1)


def test_beam_width_one_is_greedy_and_wider_beams_score_at_least_as_well():
    m = _recog()
    b = _batch()
    start = m.start_vector(4, torch.Generator().manual_seed(0))
    greedy = m.net.generate(b["k"], start)
    labels1, probs1 = m.net.beam_search(b["k"], start, 1)
    assert torch.equal(labels1, greedy.argmax(-1))
    torch.testing.assert_close(probs1, greedy.softmax(-1))
    labels4, probs4 = m.net.beam_search(b["k"], start, 4)
    with torch.no_grad():
        lp_greedy, lp_beam = _sequence_logp(m, b["k"], start, labels1), _sequence_logp(m, b["k"], start, labels4)
    assert (lp_beam >= lp_greedy - 1e-4).all()
    # the distributions returned are those the model gave along the chosen sequence
    with torch.no_grad():
        tgt = torch.cat([start[:, None], m.onehot(labels4[:, :-1])], 1)
        torch.testing.assert_close(probs4, m.net(b["k"], tgt).softmax(-1), atol=1e-5, rtol=1e-4)


def test_parallel_decoder_never_sees_labels():
    assert _recog(decoder="parallel", beam=3).beam == 1  # one pass: nothing for a beam to search
    m = _recog(decoder="parallel")
    b = _batch()
    labels, probs = m.predict(b["k"], m.start_vector(4))
    other = dict(b, g_obs=(b["g_obs"] + 3) % 16, g_prev=(b["g_prev"] + 5) % 16)
    m.outputs = {}
    m.evaluate(other, "test", 0)
    assert torch.equal(m.outputs["pred"][0], labels[:, -1])
    assert "acc_teacher_forced" not in m.metrics["test"]  # no teacher forcing to report


def test_scheduled_sampling_feeds_the_models_own_labels():
    b = _batch()
    tf = _recog()
    full = _recog(scheduled_sampling=1.0, start="zeros")  # no trainer attached: the final probability, 1
    full.load_state_dict(tf.state_dict())  # both in eval mode: no dropout, so the passes compare exactly
    with torch.no_grad():
        own = full.net(b["k"], full.teacher_input(b)).argmax(-1)
        tgt = torch.cat([full.start_vector(4)[:, None], full.onehot(own[:, :-1])], 1)
        expected = torch.nn.functional.cross_entropy(full.net(b["k"], tgt).transpose(1, 2), b["g_obs"],
                                                     reduction="sum") / 4
        assert torch.allclose(full.loss(b), expected)
        assert not torch.allclose(full.loss(b), tf.loss(b))  # teacher forcing differs


@pytest.mark.parametrize("options, match", [
    ({"decoder": "sideways"}, "decoder"),
    ({"scheduled_sampling": 1.5}, "scheduled_sampling"),
    ({"model": {"name": "gru"}}, "model.name"),
    ({"model": {"name": "lstm"}, "scheduled_sampling": 0.5}, "autoregressive"),
])
def test_invalid_decoder_options_are_refused(options, match):
    with pytest.raises(ConfigError, match=match):
        _recog(**options)


@pytest.mark.parametrize("name", ["lstm", "bilstm", "tcn"])
def test_baselines_tag_recognition_windows_from_kinematics_alone(name):
    m = _recog(model={"name": name, "channels" if name == "tcn" else "hidden": 16})
    b = _batch()
    logits = m.parallel_logits(b["k"])
    assert logits.shape == (4, 30, 16)
    # the decoder input (the shifted labels in training) is never read: no label leaks into a tagger
    torch.testing.assert_close(m.net(b["k"], torch.randn(4, 30, 16)), logits)
    # a forward LSTM's step j reads no later frame; a BiLSTM's and a TCN's do (offline within the window)
    k2 = b["k"].clone()
    k2[:, 20:] += 2.0
    same_past = torch.allclose(m.parallel_logits(k2)[:, :20], logits[:, :20])
    assert same_past == (name == "lstm")


@pytest.mark.parametrize("name", ["lstm", "bilstm", "tcn"])
def test_baselines_forecast_from_kinematics_and_current_gestures(name):
    torch.manual_seed(0)
    m = make_module("gesture_pred", model={"name": name, "channels" if name == "tcn" else "hidden": 16}, hz=10).eval()
    b = _batch(t=10)
    out = m.forward_batch(b)
    assert out.shape == (4, 10, 16)
    assert not torch.allclose(m.forward_batch(dict(b, g_obs=(b["g_obs"] + 1) % 16)), out)  # reads G[t+1..]


def test_build_model_names():
    assert type(build_model({"name": "bilstm"}, 38, 16, 16, 30, True)).__name__ == "LSTMNet"
    with pytest.raises(ConfigError, match="kernel"):
        build_model({"name": "tcn", "kernel": 4}, 38, 16, 16, 30, True)
