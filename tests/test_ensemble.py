"""Ensembles (`ensemble=K`): one stacked network that equals its K members run separately (outputs and gradients),
K identical members equal one model, the ensemble averages posteriors / forecasts, streams as it scores offline,
loads the checkpoints of ensembles kept side by side, and a run records every member's scores."""

import json

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.data.channels import Inputs
from surgformer.data.windows import Sequences
from surgformer.errors import ConfigError
from surgformer.regimes import make_module
from tests.conftest import TINY, compose_cfg, first_trial

MSTCN = {"name": "mstcn", "causal": True, "stages": 2, "layers": 3, "width": 8, "dropout": 0.0}
# gesture_pred: the members' survival curves averaged as trained (the test-time temperature acts on the average)
TASKS = {"gesture_recog": {}, "gesture_pred": {"head": "duration", "hold_prior": True, "change_temperature": 1.0},
         "traj_pred": {"relative": True, "damped": True}}


def _batch(m, T=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"k": torch.randn(2, T, m.n_feat, generator=g), "p": torch.randn(2, T, 6, generator=g),
            "g": torch.randint(0, 16, (2, T), generator=g), "mask": torch.ones(2, T, dtype=torch.bool),
            "start": torch.zeros(2, dtype=torch.long), "length": torch.tensor([T, T])}


def _outputs(m, b):
    """What each task reads its labels / forecasts from."""
    with torch.no_grad():
        if m.NAME == "gesture_recog":
            return m.export_forward(b["k"], b["mask"]).softmax(-1)
        if m.NAME == "gesture_pred":
            return m.trial_logprobs(b)[-1].exp()
        return m.trial_paths(b)[-1]


@pytest.mark.parametrize("task", list(TASKS))
def test_k_identical_members_equal_one_member(task):
    torch.manual_seed(0)
    one = make_module(task, model=MSTCN, hz=10, arm="psm", **TASKS[task]).eval()
    three = make_module(task, model=MSTCN, hz=10, arm="psm", ensemble=3, **TASKS[task]).eval()
    for i in range(3):
        three.net.load_member(i, one.net.state_dict())
    b = _batch(one)
    torch.testing.assert_close(_outputs(three, b), _outputs(one, b), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("task", list(TASKS))
def test_the_ensemble_averages_its_members(task):
    torch.manual_seed(1)
    m = make_module(task, model=MSTCN, hz=10, arm="psm", ensemble=2, **TASKS[task]).eval()
    b = _batch(m)
    alone = []
    for i in range(2):
        with m.net.member(i):
            alone.append(_outputs(m, b))
    both = _outputs(m, b)
    assert not torch.allclose(alone[0], alone[1])  # members start from their own initialisation
    if task == "gesture_pred":  # the averaged factors: the chance the gesture goes on is the members' mean
        cur = torch.nn.functional.one_hot(b["g"], 16).bool()[..., None, :].expand_as(both)
        torch.testing.assert_close(both[cur], (alone[0][cur] + alone[1][cur]) / 2, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(both.sum(-1), torch.ones_like(both.sum(-1)), atol=1e-5, rtol=0)
    else:  # recognition: the averaged posterior; trajectory: the averaged path
        torch.testing.assert_close(both, (alone[0] + alone[1]) / 2, atol=1e-5, rtol=1e-5)


def test_an_ensemble_of_mixtures_is_one_mixture_of_all_their_modes():
    """M members of K modes: M x K modes, each member's weights divided by M; its mean the members' mean."""
    torch.manual_seed(2)
    opts = dict(TASKS["traj_pred"], modes=3, point="mean")
    m = make_module("traj_pred", model=MSTCN, hz=10, arm="psm", ensemble=2, **opts).eval()
    b = _batch(m)
    with torch.no_grad():
        alone = []
        for i in range(2):
            with m.net.member(i):
                alone.append(m.trial_modes(b)[-1])
        paths, logw, log_sigma = m.trial_modes(b)[-1]
    assert paths.shape[2] == logw.shape[-1] == log_sigma.shape[2] == 6
    torch.testing.assert_close(paths, torch.cat([a[0] for a in alone], 2))
    torch.testing.assert_close(logw.exp(), torch.cat([a[1].exp() / 2 for a in alone], -1), atol=1e-6, rtol=0)
    torch.testing.assert_close(log_sigma, torch.cat([a[2] for a in alone], 2))
    mean = sum(m.point_path(a[0], a[1]) for a in alone) / 2
    torch.testing.assert_close(m.point_path(paths, logw), mean, atol=1e-5, rtol=1e-5)
    # K identical members: the same mixture density as one of them (its modes M times, at 1/M the weight)
    one = make_module("traj_pred", model=MSTCN, hz=10, arm="psm", **opts).eval()
    for i in range(2):
        m.net.load_member(i, one.net.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(m.loss(b), one.loss(b), atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(m.trial_paths(b)[-1], one.trial_paths(b)[-1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("task, lookahead", [(t, 0.0) for t in TASKS] + [("gesture_recog", 0.3)])
def test_the_stacked_ensemble_equals_its_members_run_separately(task, lookahead):
    """One network of K members (grouped convolutions): given K single models' weights, its outputs are theirs
    and one training pass gives the sum of their losses and each member exactly its own model's gradients."""
    torch.manual_seed(3)
    model = dict(MSTCN, lookahead_s=lookahead)
    singles = [make_module(task, model=model, hz=10, arm="psm", **TASKS[task]) for _ in range(3)]
    m = make_module(task, model=model, hz=10, arm="psm", ensemble=3, **TASKS[task])
    assert m.net.stack is not None and m.net.members is None  # one network, not three modules
    for i, one in enumerate(singles):
        m.net.load_member(i, one.net.state_dict())
        for name, v in one.named_parameters():  # the task's own parameters (e.g. the hold prior) are shared
            if not name.startswith("net."):
                v.data.copy_(dict(m.named_parameters())[name])
    b = _batch(m)
    m.eval()
    for i, one in enumerate(singles):
        with m.net.member(i):
            torch.testing.assert_close(_outputs(m, b), _outputs(one.eval(), b), atol=1e-5, rtol=1e-5)
    m.train()
    for one in singles:
        one.train()
    torch.manual_seed(0)
    with m.net.each():
        from surgformer.tasks.base import repeat_batch
        loss = m.loss(repeat_batch(b, 3)) * 3
    loss.backward()
    separate = [one.loss(b) for one in singles]
    for s in separate:
        s.backward()
    torch.testing.assert_close(loss, sum(separate), atol=1e-4, rtol=1e-5)
    for i, one in enumerate(singles):
        for name, p in one.net.named_parameters():
            stacked = dict(m.net.stack.named_parameters())[name].grad.chunk(3)[i]
            torch.testing.assert_close(stacked, p.grad, atol=1e-5, rtol=1e-4)


def test_an_ensemble_checkpoint_of_separate_members_loads_into_the_stacked_network():
    """Ensembles were K modules side by side (net.members.<k>.<key>): such a state dict loads, converted."""
    torch.manual_seed(4)
    singles = [make_module("gesture_recog", model=MSTCN, hz=10, arm="psm").eval() for _ in range(2)]
    m = make_module("gesture_recog", model=MSTCN, hz=10, arm="psm", ensemble=2).eval()
    old = {k: v for k, v in m.state_dict().items() if not k.startswith("net.")}
    for i, one in enumerate(singles):
        old |= {f"net.members.{i}.{k}": v for k, v in one.net.state_dict().items()}
    m.load_state_dict(old)
    b = _batch(m)
    for i, one in enumerate(singles):
        with m.net.member(i):
            torch.testing.assert_close(_outputs(m, b), _outputs(one, b), atol=1e-6, rtol=1e-6)


def test_ensembles_refuse_what_they_cannot_average():
    with pytest.raises(ConfigError, match="whole-trial model"):
        make_module("gesture_recog", hz=10, arm="psm", ensemble=2)  # the window Transformer
    with pytest.raises(ConfigError, match="head=duration"):
        make_module("gesture_pred", model=MSTCN, hz=10, arm="psm", ensemble=2, head="classifier")
    with pytest.raises(ConfigError, match="ensemble must be"):
        make_module("gesture_recog", model=MSTCN, hz=10, arm="psm", ensemble=0)


def test_each_task_sets_its_ensemble_and_a_window_model_asks_for_one():
    """traj_pred's default is an ensemble of 3 (chosen on validation); the window experiments set 1; a window
    model given the default is refused by name."""
    def module(*overrides):
        return training.configured_module(compose_cfg(*overrides), seed=0)

    assert len(module("task=traj_pred").net) == 3
    assert len(module("task=traj_pred", "task.options.modes=2", "model.stages=1").net) == 3
    assert compose_cfg("task=gesture_recog").ensemble == compose_cfg("task=gesture_pred").ensemble == 1
    assert module("+experiment=window_traj").ensemble == 1
    with pytest.raises(ConfigError, match="set ensemble=1"):
        module("task=traj_pred", "model=transformer_traj")


@pytest.mark.parametrize("modes", [1, 3])
def test_a_trajectory_ensemble_exports_to_torchscript_unchanged(tmp_path, modes):
    """traj_pred's default is an ensemble: its TorchScript file answers as the module does."""
    from surgformer.export import example_inputs, export_torchscript

    torch.manual_seed(0)
    m = make_module("traj_pred", model=MSTCN, hz=10, arm="psm", ensemble=3, modes=modes, **TASKS["traj_pred"]).eval()
    export_torchscript(m, tmp_path / "traj.pt")
    x = example_inputs(m)
    with torch.no_grad():
        torch.testing.assert_close(torch.jit.load(str(tmp_path / "traj.pt"))(*x), m.export_forward(*x))
        with m.net.member(0):  # not one member's answer: the ensemble's
            assert not torch.allclose(m.export_forward(*x), torch.jit.load(str(tmp_path / "traj.pt"))(*x))


def test_an_ensemble_streams_as_it_scores_offline(synthetic_root):
    from surgformer.stream import Streamer

    torch.manual_seed(0)
    m = make_module("gesture_recog", model=MSTCN, hz=10, arm="psm", ensemble=3).eval()
    trial = first_trial(synthetic_root)
    seqs = Sequences.from_trials([trial], Inputs(arm="psm"), 10)
    s = Streamer(m)
    outs = [s.step(f) for f in trial.kinematics[: 3 * len(seqs.labels)]][::3]
    k = ((torch.from_numpy(seqs.feats) - m.feat_mean) / m.feat_std)[None]
    with torch.no_grad():
        offline = m.export_forward(k, torch.ones(1, k.shape[1], dtype=torch.bool))[0].softmax(-1)
    torch.testing.assert_close(torch.from_numpy(np.stack([o["probs"] for o in outs])), offline, atol=1e-5, rtol=0)


@pytest.mark.slow
def test_a_run_records_the_ensemble_and_each_member(tmp_path):
    cfg = compose_cfg(*TINY, "ensemble=2", "model.stages=1", "model.layers=3", "trainer.max_epochs=2",
                      "trainer.enable_progress_bar=false", output_dir=tmp_path)
    training.train(cfg)
    rec = json.loads((tmp_path / "metrics.json").read_text())
    assert rec["ensemble"] == 2 and len(rec["members"]) == 2
    assert all("test/acc" in m for m in rec["members"]) and rec["members"][0] != rec["members"][1]
    from surgformer.calibrate import run_test
    from surgformer.checkpoints import load_run

    module, _, dm = load_run(tmp_path)  # the checkpoint rebuilds the ensemble: its test is the recorded one
    assert len(module.net) == 2
    assert run_test(module, dm)["test/acc"] == pytest.approx(rec["metrics"]["test/acc"], abs=1e-6)
    # surgformer.evaluate scores the members alone too: on the test split they are the ones training recorded,
    # on the validation trials (a single model against the ensemble, chosen without one more training) named val/
    from surgformer.evaluate import evaluate_run

    again = evaluate_run(tmp_path, tmp_path / "again", {})["members"]
    for now, then in zip(again, rec["members"]):
        assert now["test/acc"] == pytest.approx(then["test/acc"], abs=1e-6)
    val = evaluate_run(tmp_path, tmp_path / "val", {}, "val")["members"]
    assert len(val) == 2 and all("val/acc" in m and "test/acc" not in m for m in val)
