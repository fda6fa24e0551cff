"""Forecasts that start from their baselines and calibrate themselves on their own validation trials: the
duration prior is wired (an untrained predictor forecasts the grammar's next gesture), the paired rule picks a
value only where it beats the one set, the test user is never read, and the chosen values travel with the
checkpoint to evaluate and the stream."""

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import surgformer.calibrate as cal
import surgformer.run as training
from surgformer import forecasts
from surgformer.checkpoints import load_module, load_run, read_checkpoint, record_calibration
from surgformer.data.windows import Sequences, Split, WindowSpec
from surgformer.evaluate import evaluate_run
from surgformer.regimes import make_module
from surgformer.stream import Streamer
from surgformer.tasks.options import Options, option
from tests.conftest import TINY, compose_cfg

ONE = ["trainer.max_epochs=1", "trainer.limit_train_batches=3", "trainer.enable_progress_bar=false",
       "logger=none", "ensemble=1"]
SMALL = {"name": "mstcn", "stages": 1, "layers": 3, "width": 8, "dropout": 0.0}


def test_hazards_equal_their_definition():
    """h(x) = (#{D = x} + h0) / (#{D >= x} + 1), h0 = 1 / mean D: three G1 segments of 3, 3 and 5 samples."""
    h = forecasts.hazards({1: np.array([3, 3, 5])}, 3, 8)
    h0 = 3 / 11
    assert h[1, 3] == pytest.approx((2 + h0) / 4) and h[1, 4] == pytest.approx(h0 / 2)
    assert h[1, 5] == pytest.approx((1 + h0) / 2) and h[1, 6] == pytest.approx(h0)
    assert h[0, 3] == pytest.approx(h[1, 3])  # a gesture never seen: every segment's durations


def _grammar_data(repeats: int = 12):
    """One training trial whose gestures follow 1 -> 3 -> 5 -> 1 ... (segments of 6, 4, 8 samples), 10 Hz."""
    labels = np.concatenate([np.r_[[1] * 6, [3] * 4, [5] * 8]] * repeats)
    n = len(labels)
    seqs = Sequences(feats=np.random.default_rng(0).normal(size=(n, 1)).astype(np.float32),
                     pos=np.zeros((n, 6), np.float32), labels=labels, offsets=np.array([0, n]), names=["T_B001"],
                     users=["B"], numbers=[1])
    spec = WindowSpec(0, 3, 3)
    split = Split(seqs.starts(spec.span), np.zeros(0, int), seqs.starts(spec.span), "one trial")
    return SimpleNamespace(seqs=seqs, spec=spec, split=split, trial_split=SimpleNamespace(train=[0], val=[], test=[0]),
                           split_frames=lambda part: seqs.covered(getattr(split, part), spec.span),
                           feat_norm=SimpleNamespace(mean=0, std=1), pos_norm=SimpleNamespace(mean=0, std=1))


def _next_gestures(m, dm) -> tuple[np.ndarray, np.ndarray]:
    """The model's next gesture at every frame (grammar_weight 0: its own distribution) and the grammar's."""
    g = torch.from_numpy(dm.seqs.labels)[None]
    n = g.shape[1]
    batch = {"k": torch.zeros(1, n, m.n_feat), "g": g, "mask": torch.ones(1, n, dtype=torch.bool),
             "length": torch.tensor([n]), "start": torch.zeros(1, dtype=torch.long)}
    with torch.no_grad():
        raw = m.trial_logprobs(batch)[-1][0].exp().numpy()
    cur = dm.seqs.labels
    follow, _ = m.training_segments(dm)
    return forecasts.next_from_probs(raw, cur), forecasts.successors(follow)[cur]


def test_an_untrained_predictor_forecasts_the_grammars_next_gesture_and_training_keeps_it():
    dm = _grammar_data()
    torch.manual_seed(0)
    m = make_module("gesture_pred", model=SMALL, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, n_feat=1)
    m.fit_to(dm)
    mine, grammar = _next_gestures(m.eval(), dm)
    assert (mine == grammar).all()
    # without the prior the same untrained network names other gestures: the prior is what makes it the grammar
    torch.manual_seed(0)
    bare = make_module("gesture_pred", model=SMALL, hz=10, arm="psm", t_obs=0.3, t_pred=0.3, n_feat=1,
                       baseline_prior=False)
    bare.fit_to(dm)
    assert (_next_gestures(bare.eval(), dm)[0] != grammar).mean() > 0.5
    # the chance of a change starts at the survival baseline's: a G1 segment 5 samples old ends at the next one
    g = torch.tensor([1])
    h, _ = m.prior_logits(g, torch.tensor([5]))
    assert torch.sigmoid(h[0, 0]) > 0.8
    m.train()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    n = len(dm.seqs.labels)
    batch = {"k": torch.from_numpy(dm.seqs.feats)[None], "g": torch.from_numpy(dm.seqs.labels)[None],
             "mask": torch.ones(1, n, dtype=torch.bool), "length": torch.tensor([n]),
             "start": torch.zeros(1, dtype=torch.long)}
    for _ in range(30):
        opt.zero_grad()
        m.loss(batch).backward()
        opt.step()
    assert (_next_gestures(m.eval(), dm)[0] == grammar).all()


@dataclass(frozen=True)
class _Opts(Options):
    TASK = "toy"
    x: float = option(1.0, "the option calibrated", lo=0.0, test_time=True)
    calibrate: bool = option(True, "calibrate")


class _Toy:
    """A module whose validation error per window is |x - best| plus noise of the window: calibrate.py's rule."""

    CALIBRATE = (("x", (0.0, 1.0, 2.0, 3.0), "error"),)

    def __init__(self, best, noise, rng):
        self.options, self.best, self.noise, self.rng, self.outputs = _Opts(), best, noise, rng, {}
        self.net = torch.nn.Identity()

    def check_test_option(self, key, value):
        pass

    def tested_windows(self, dm):
        t = np.arange(400)  # 40 s of validation at 10 Hz: 4 stretches of 10 s
        return {"error": np.abs(self.options.x - self.best) + self.noise[t]}, t


def _toy_dm():
    return SimpleNamespace(sets={"val": [0]}, hz=10, trial_split=SimpleNamespace(val=[0]),
                           seqs=SimpleNamespace(offsets=np.array([0, 400]), trial_of=lambda t: np.zeros_like(t)))


def test_calibration_picks_the_best_value_only_beyond_the_paired_noise(monkeypatch):
    splits = []
    monkeypatch.setattr(cal, "run_test", lambda module, dm, split="test", trainer=None: splits.append(split))
    rng = np.random.default_rng(0)
    m = _Toy(2.0, rng.normal(0, 0.1, 400), rng)
    rec = cal.calibrate(m, _toy_dm())
    assert m.options.x == 2.0 and rec["x"]["value"] == 2.0 and rec["x"]["set"] == 1.0
    assert rec["x"]["verdict"] == "better" and rec["x"]["scores"]["2.0"] < rec["x"]["scores"]["1.0"]
    assert set(splits) == {"val"}  # every score came from the validation trials
    # a best value within the noise of the one set: the one set stays
    m = _Toy(1.02, rng.normal(0, 0.5, 400), rng)
    rec = cal.calibrate(m, _toy_dm())
    assert m.options.x == 1.0 and rec["x"]["value"] == 1.0
    # calibrate=false: nothing changes, nothing is scored
    m = _Toy(2.0, np.zeros(400), rng)
    m.options = dataclasses.replace(m.options, calibrate=False)
    splits.clear()
    assert cal.calibrate(m, _toy_dm()) == {} and m.options.x == 1.0 and not splits
    # no validation trials: said, and the values set stay
    m.options = dataclasses.replace(m.options, calibrate=True)
    dm = _toy_dm()
    dm.sets = {"val": []}
    assert cal.calibrate(m, dm) == {"skipped": "no validation trials"} and m.options.x == 1.0


@pytest.mark.slow
def test_calibration_never_reads_the_test_user(tmp_path, monkeypatch):
    run = tmp_path / "traj"
    training.train(compose_cfg(*TINY, *ONE, "task=traj_pred", "model.layers=3",
                               "model.stages=1", output_dir=run), console=False)
    module, _, dm = load_run(run)
    start = module.options
    computed = []  # the network's layers run as often as in one validation loop, not once for every value tried
    hooks = [layer.register_forward_hook(lambda *_: computed.append(1)) for layer in module.net.modules()
             if layer is not module.net]
    cal.run_test(module, dm, "val")
    once, computed[:] = len(computed), []
    first = cal.calibrate(module, dm, force=True)
    assert first and once and len(computed) == once
    for h in hooks:
        h.remove()
    module.options = start
    with monkeypatch.context() as mp:  # and the outputs kept choose exactly what computing them again chooses
        mp.setattr(cal, "network_outputs_kept", lambda net: contextlib.nullcontext())
        assert cal.calibrate(module, dm, force=True) == first
    module.options = start
    before = cal.run_test(module, dm)["test/fde"]
    for i in dm.trial_split.test:  # the test user's recordings made nonsense
        rows = dm.seqs.rows(i)
        dm.seqs.pos[rows] = np.random.default_rng(i).normal(0, 50, dm.seqs.pos[rows].shape)
        dm.seqs.feats[rows] = np.random.default_rng(i).normal(0, 50, dm.seqs.feats[rows].shape)
    assert cal.run_test(module, dm)["test/fde"] != pytest.approx(before)  # the poison reaches the test split
    module.options = start
    assert cal.calibrate(module, dm, force=True) == first


@pytest.mark.slow
def test_the_calibrated_values_travel_with_the_checkpoint_to_evaluate_and_the_stream(tmp_path):
    run = tmp_path / "pred"
    training.train(compose_cfg(*TINY, *ONE, "task=gesture_pred", output_dir=run), console=False)
    rec = json.loads((run / "metrics.json").read_text())
    chosen = {k: v["value"] for k, v in rec["calibration"].items()}
    assert set(chosen) == {"correction_scale", "change_temperature", "switch_margin", "grammar_weight", "pace_prior_s"}
    ckpt = run / "checkpoints" / "last.ckpt"
    assert read_checkpoint(ckpt)["surgformer"]["calibrated"] == chosen
    # a value set by hand in the checkpoint is what every reader uses
    record_calibration(run / "checkpoints", {**chosen, "switch_margin": 0.0, "change_temperature": 0.75})
    assert load_module(ckpt).options.switch_margin == 0.0
    assert Streamer.from_checkpoint(ckpt).m.options.change_temperature == 0.75
    stored = evaluate_run(run, tmp_path / "stored", {})
    given = evaluate_run(run, tmp_path / "given", {"switch_margin": "0.0", "change_temperature": "0.75"})
    assert stored["metrics"] == pytest.approx(given["metrics"])
    # evaluate --calibrate chooses again, from the values the run was configured with, those given replacing them
    again = evaluate_run(run, tmp_path / "again", {"switch_margin": "0.9"}, recalibrate=True)
    assert again["calibration"]["switch_margin"]["set"] == 0.9
    assert again["calibration"]["change_temperature"]["set"] == 1.0  # the configured value, not the stored 0.75
    # calibrate=false: the values set, nothing recorded
    off = tmp_path / "off"
    training.train(compose_cfg(*TINY, *ONE, "task=gesture_pred", "task.options.calibrate=false", output_dir=off),
                   console=False)
    assert json.loads((off / "metrics.json").read_text())["calibration"] == {}
    assert "calibrated" not in read_checkpoint(off / "checkpoints" / "last.ckpt")["surgformer"]
