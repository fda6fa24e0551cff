"""The latency dial (model.lookahead_s): frame t's label from frames up to t + L, streamed L seconds late."""

import numpy as np
import pytest
import torch

from surgformer.data.channels import Inputs
from surgformer.data.windows import Sequences
from surgformer.errors import ConfigError
from surgformer.models import build_trial_model
from surgformer.regimes import make_module
from tests.conftest import first_trial

MODELS = {"mstcn": {"stages": 2, "layers": 4, "width": 16, "dropout": 0.0},
          "long_transformer": {"N": 2, "heads": 2, "d_model": 16, "d_ff": 32, "dropout": 0.0, "window_s": 1.0},
          "trial_lstm": {"hidden": 16, "dropout": 0.0}}


def _net(name, lookahead_s, seed=0):
    torch.manual_seed(seed)
    cfg = {"name": name, "causal": True, "lookahead_s": lookahead_s, **MODELS[name]}
    return build_trial_model(cfg, 7, 5, hz=10, refine="softmax").eval()


@pytest.mark.parametrize("name", list(MODELS))
def test_frame_t_reads_frames_up_to_t_plus_l_and_no_later(name):
    net, L = _net(name, 0.5), 5  # 0.5 s at 10 Hz
    x, mask, t = torch.randn(1, 60, 7), torch.ones(1, 60, dtype=torch.bool), 30
    later = x.clone()
    later[:, t + L + 1:] = torch.randn(1, 60 - t - L - 1, 7) * 5
    at = x.clone()
    at[:, t + L] += 3.0
    with torch.no_grad():
        a, b, c = net(x, mask)[-1], net(later, mask)[-1], net(at, mask)[-1]
    torch.testing.assert_close(a[:, : t + 1], b[:, : t + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(a[:, t], c[:, t])  # frame t + L is read for frame t
    online = _net(name, 0.0)  # the same weights (same seed): L = 0 is the online model, and L shifts it
    with torch.no_grad():
        y = online(x, mask)[-1]
    torch.testing.assert_close(a[:, : 60 - L], y[:, L:], atol=1e-6, rtol=0)
    torch.testing.assert_close(a[:, 60 - L:], y[:, -1:].expand(-1, L, -1), atol=1e-6, rtol=0)  # the trial's end


def test_null_is_the_offline_model_and_bad_values_are_config_errors():
    assert not _net("mstcn", None).causal
    with pytest.raises(ConfigError, match="lookahead_s must be seconds"):
        _net("mstcn", -1.0)
    with pytest.raises(ConfigError, match="needs model.causal=true"):
        build_trial_model({"name": "mstcn", "causal": False, "lookahead_s": 1.0, **MODELS["mstcn"]}, 7, 5, 10)
    with pytest.raises(ConfigError, match="lookahead_s=0"):
        make_module("gesture_pred", model={"name": "mstcn", "causal": True, "lookahead_s": 1.0, **MODELS["mstcn"]},
                    hz=10, arm="psm", head="duration")


def test_a_late_recogniser_streams_each_label_l_late(synthetic_root):
    from surgformer.stream import Streamer

    torch.manual_seed(0)
    m = make_module("gesture_recog", model={"name": "mstcn", "causal": True, "lookahead_s": 1.0,
                                            **MODELS["mstcn"]}, hz=10, arm="psm").eval()
    assert m.lookahead == 10
    trial = first_trial(synthetic_root)
    seqs = Sequences.from_trials([trial], Inputs(arm="psm"), 10)
    s = Streamer(m)
    outs = [s.step(f) for f in trial.kinematics[: 3 * len(seqs.labels)]][::3]
    assert all(o is None for o in outs[:10]) and all(o["late_s"] == 1.0 for o in outs[10:])
    k = ((torch.from_numpy(seqs.feats) - m.feat_mean) / m.feat_std)[None]
    with torch.no_grad():
        offline = m.export_forward(k, torch.ones(1, k.shape[1], dtype=torch.bool))[0].softmax(-1)
    streamed = torch.from_numpy(np.stack([o["probs"] for o in outs[10:]]))  # sample s gives the label of s - L
    torch.testing.assert_close(streamed, offline[: len(streamed)], atol=1e-5, rtol=0)
    with pytest.raises(ConfigError, match="cascade needs an online recogniser"):
        m.online_labels(None)
