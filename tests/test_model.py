"""The Transformer: shapes, look-ahead mask, cached decoding, head checks, the Noam schedule."""

import dataclasses
import math

import pytest
import torch

from surgformer.errors import ConfigError
from surgformer.models.ensemble import Ensemble
from surgformer.models.transformer import Transformer, sinusoidal
from surgformer.regimes import make_module, module_class
from surgformer.regimes.window import noam


def _net(**kw):
    torch.manual_seed(0)
    net = Transformer(38, 16, 16, **{"N": 2, "h_enc": 2, "h_dec": 4, "d_ff": 32, **kw})
    return net.eval()


def test_shapes_and_no_embedding():
    net = _net()
    out = net(torch.randn(3, 30, 38), torch.randn(3, 30, 16))
    assert out.shape == (3, 30, 16)
    assert not any(isinstance(m, torch.nn.Embedding) for m in net.modules())
    assert net.enc_out.in_features == 38 and net.enc_out.out_features == 16


def test_causal_mask_hides_future_decoder_inputs():
    net = _net()
    src, tgt = torch.randn(2, 10, 38), torch.randn(2, 10, 16)
    base = net(src, tgt)
    changed = tgt.clone()
    changed[:, 6:] += 5.0
    out = net(src, changed)
    torch.testing.assert_close(out[:, :6], base[:, :6])
    assert not torch.allclose(out[:, 6:], base[:, 6:])
    # without the mask, earlier steps see later inputs
    open_net = _net(causal=False)
    assert not torch.allclose(open_net(src, changed)[:, :6], open_net(src, tgt)[:, :6])


def test_cached_step_decoding_equals_full_prefix():
    net = _net()
    src, tgt = torch.randn(4, 12, 38), torch.randn(4, 12, 16)
    memory = net.encode(src)
    full = net.decode(tgt, memory)
    cache = net.new_cache()
    steps = torch.stack([net.decode_step(tgt[:, j], memory, j, cache) for j in range(12)], 1)
    torch.testing.assert_close(steps, full, atol=1e-5, rtol=1e-5)


def test_autoregressive_decoding_equals_step_by_step_reference():
    torch.manual_seed(0)
    m = make_module("gesture_recog", model={"N": 2, "h_enc": 2, "h_dec": 2, "d_ff": 32}, hz=30).eval()
    k, start = torch.randn(5, 30, 38), torch.rand(5, 16)
    cached = m.net.generate(k, start)
    recomputed = m.net.generate(k, start, use_cache=False)
    torch.testing.assert_close(cached, recomputed, atol=1e-5, rtol=1e-5)
    # reference: grow the decoder input one argmax at a time through the plain forward pass
    x = start[:, None]
    for j in range(30):
        logits = m.net(k, x)[:, -1]
        torch.testing.assert_close(logits, cached[:, j], atol=1e-5, rtol=1e-5)
        x = torch.cat([x, torch.nn.functional.one_hot(logits.argmax(-1), 16).float()[:, None]], 1)


@pytest.mark.parametrize("kw, name", [({"h_enc": 5}, "h_enc"), ({"h_dec": 3}, "h_dec"), ({"h_dec": 0}, "h_dec")])
def test_invalid_head_counts_are_refused(kw, name):
    with pytest.raises(ConfigError, match=rf"model.{name}=.*must divide"):
        Transformer(38, 16, 16, **kw)


def test_task_dimensions_follow_spec():
    assert (m := make_module("gesture_recog", hz=30)).dims(m.shape) == (38, 16, 16)
    assert (m := make_module("gesture_pred", hz=10)).dims(m.shape) == (38, 16, 16)
    assert (m := make_module("traj_pred", hz=10, model={"h_enc": 6, "h_dec": 11})).dims(m.shape) == (54, 22, 6)
    with pytest.raises(ConfigError, match="h_dec=4 must divide its model width 22"):
        make_module("traj_pred", hz=10, model={"h_enc": 6, "h_dec": 4})
    with pytest.raises(ConfigError, match="same number of samples"):
        make_module("gesture_pred", hz=10, t_obs=1.0, t_pred=2.0)
    with pytest.raises(ConfigError, match="causal"):  # the paper's autoregressive decoder needs its causal mask
        make_module("gesture_recog", hz=30, model={"causal": False}, decoder="autoregressive")


@pytest.mark.parametrize("task,model", [("gesture_recog", {}), ("gesture_pred", {"name": "mstcn"}),
                                        ("traj_pred", {"name": "mstcn"})])
def test_a_module_is_handed_its_finished_network(task, model):
    """The regime builds the network from the planned shape; the task module takes it as it is, and with it the
    options as built (head=auto made concrete) and, for an ensemble, its own combination of the members."""
    cls = module_class(task, model)
    shape = cls.plan(cls.OPTIONS(), model=model, hz=10)
    net = cls.build_net(shape)
    m = cls(net, shape, arm="psm")
    assert m.net is net and m.options is shape.options and m.spec == shape.spec
    assert m.hparams["options"] == shape.options.as_dict() and m.hparams["hz"] == 10
    if task == "gesture_pred":
        assert shape.options.head == "duration"  # what the whole-trial regime builds for head=auto
    if model:
        k3 = cls.plan(cls.OPTIONS(), model=model, hz=10, ensemble=3)
        ens = cls.build_net(k3)
        assert isinstance(ens, Ensemble) and ens.combine is None
        assert cls(ens, k3).net.combine.__func__ is cls.combine_members
    with pytest.raises(TypeError, match="takes"):
        cls(net, dataclasses.replace(shape, options=module_class("gesture_recog" if task != "gesture_recog"
                                                                 else "traj_pred", model).OPTIONS()))


def test_noam_schedule():
    d, w = 16, 2000
    assert noam(1, d, w) == pytest.approx(d**-0.5 * w**-1.5)
    assert noam(w, d, w) == pytest.approx(d**-0.5 * w**-0.5)  # the peak
    assert noam(4 * w, d, w) == pytest.approx(d**-0.5 * (4 * w) ** -0.5)
    assert noam(w - 1, d, w) < noam(w, d, w) > noam(w + 1, d, w)
    m = make_module("gesture_pred", hz=10)
    opt = m.configure_optimizers()
    sched = opt["lr_scheduler"]["scheduler"]
    assert opt["lr_scheduler"]["interval"] == "step"
    assert opt["optimizer"].param_groups[0]["lr"] == pytest.approx(noam(1, 16, 2000))
    for _ in range(9):
        opt["optimizer"].step()
        sched.step()
    assert opt["optimizer"].param_groups[0]["lr"] == pytest.approx(noam(10, 16, 2000))
    assert opt["optimizer"].defaults["betas"] == (0.9, 0.98) and opt["optimizer"].defaults["eps"] == 1e-9


def test_positional_encoding_odd_width():
    pe = sinusoidal(7, 5)
    assert pe.shape == (7, 5)
    assert pe[3, 0] == pytest.approx(math.sin(3)) and pe[3, 1] == pytest.approx(math.cos(3))


def test_hold_prior_starts_from_the_last_observed_gesture():
    m = make_module("gesture_pred", hz=10, hold_prior=True).eval()
    g = torch.randint(0, 16, (4, 10))
    m.net.out.weight.data.zero_()
    m.net.out.bias.data.zero_()  # the network itself says nothing: the prior alone decides
    pred = m.forward_batch({"k": torch.randn(4, 10, 38), "g_obs": g}).argmax(-1)
    assert torch.equal(pred, g[:, -1:].expand(-1, 10))
    assert make_module("gesture_pred", hz=10, hold_prior=False).hold is None  # the paper's model
