"""Segmental metrics against hand-computed values; whole-trial online labels use no later frame."""

import numpy as np
import pytest
import torch

from surgformer.segmental import NONE, edit_score, f1_at, frame_labels, segments, trial_metrics, whole_trials
from tests.conftest import TINY, compose_cfg


def test_segments_are_runs_with_exclusive_ends():
    assert segments([1, 1, 2, 2, 2, 1]) == [(1, 0, 2), (2, 2, 5), (1, 5, 6)]
    assert segments([]) == [] and segments([4]) == [(4, 0, 1)]


@pytest.mark.parametrize("pred, true, expected", [
    ([], [], 1.0),                                  # nothing to find, nothing found
    ([], [1, 1, 2], 0.0),                           # empty estimate
    ([3, 3, 3], [3, 3, 3], 1.0),                    # one segment, right
    ([3, 3, 3, 3], [3, 3], 1.0),                    # segment lengths do not count
    ([5, 5, 5], [1, 1, 2], 0.0),                    # all wrong: 1 substitution + 1 insertion over 2 segments
    ([1, 1, 2, 2], [1, 2, 3], 1 - 1 / 3),           # a missed segment
    ([1, 2, 1, 2, 1], [1, 1, 1, 2, 2], 1 - 3 / 5),  # over-segmentation: 3 extra segments over 5
])
def test_edit_score(pred, true, expected):
    assert edit_score(pred, true) == pytest.approx(expected)


def test_f1_at_overlaps():
    true = [1] * 10 + [2] * 10
    pred = [1] * 5 + [2] * 15  # IoU 5/10 with the G1 segment, 10/15 with the G2 segment
    assert f1_at(pred, true, 0.10) == f1_at(pred, true, 0.50) == 1.0
    assert f1_at(pred, true, 0.60) == pytest.approx(2 * 1 / (2 * 1 + 1 + 1))  # one hit, one FP, one FN
    assert f1_at(pred, true, 0.75) == 0.0
    # a true segment matches at most once: the second G1 piece is a false positive, as is the G3 blip
    assert f1_at([1] * 10 + [3] + [1] * 9, [1] * 20, 0.10) == pytest.approx(2 / (2 + 2 + 0))
    assert f1_at([], [], 0.5) == 1.0 and f1_at([], [1, 1], 0.1) == 0.0 and f1_at([2, 2], [], 0.1) == 0.0
    assert f1_at([4, 4, 4], [5, 5, 5], 0.1) == 0.0  # all wrong


def test_scored_with_and_without_the_background():
    """A declared background (class 0): also scored on the gesture frames and segments alone (MS-TCN's bg_class)."""
    true = np.array([0, 0, 1, 1, 1, 0, 0, 2, 2])
    pred = np.array([1, 1, 1, 1, 1, 0, 2, 2, 2])
    assert "frame_acc_no_bg" not in trial_metrics(pred, true)  # JIGSAWS: no background declared, as before
    m = trial_metrics(pred, true, background=0)
    assert m["frame_acc"] == pytest.approx(6 / 9) and m["frame_acc_no_bg"] == 1.0
    assert m["edit"] == pytest.approx(0.75) and m["edit_no_bg"] == 1.0  # segments [1, 0, 2] vs [0, 1, 0, 2]
    assert m["f1@50_no_bg"] == 1.0 and m["f1@50"] < 1.0  # IoU 3/5 and 2/3 once the background is left out
    assert edit_score([0, 0, 1], [1, 0, 0], background=0) == 1.0 and edit_score([0, 0, 1], [1, 0, 0]) == 0.0


def test_frame_labels_online_and_offline():
    # 3 windows of 2 outputs over 4 frames: frames (0,1), (1,2), (2,3)
    frames = np.array([[0, 1], [1, 2], [2, 3]])
    probs = np.zeros((3, 2, 3))
    probs[0] = [[1, 0, 0], [0, 0.6, 0.4]]
    probs[1] = [[0, 0.1, 0.9], [0, 1, 0]]
    probs[2] = [[0, 0.2, 0.8], [1, 0, 0]]
    online, offline = frame_labels(frames, probs, 5)
    assert online.tolist() == [NONE, 1, 1, 0, NONE]  # frame 0 ends no window; frame 4 is in none
    assert offline.tolist() == [0, 2, 1, 0, NONE]  # frame 1: (0.6+0.1, 0.4+0.9) -> 2; frame 2: 1.2 > 0.8
    m = trial_metrics(online, np.array([0, 1, 2, 0, 0]))
    assert m["frame_acc"] == pytest.approx(2 / 3)  # scored on the frames that have an estimate


def test_online_labels_of_frame_t_use_no_later_kinematics():
    cfg = compose_cfg(*TINY, "task=gesture_recog", "+experiment=window_recog", "task.options.start=zeros")
    from surgformer.run import build

    module, dm = build(cfg, seed=0)
    module.eval()
    ds = dm.sets["test"]

    def online(feats):
        ds.feats = feats
        module.outputs = {}
        with torch.no_grad():
            for i, batch in enumerate(dm.test_dataloader()):
                module.evaluate(batch, "test", i)
        o = module.test_outputs()
        trials, _ = whole_trials(o, dm.seqs, 0)
        i = int(o["trial"].min())
        sel = o["trial"] == i
        # the online estimate of frame f: the last output step of the window that ends at f
        ends, last = o["t"][sel] + o["probs"].shape[1] - 1, o["probs"][sel][:, -1]
        return trials[dm.seqs.names[i]]["online"], i, ends, last

    base_feats = ds.feats.clone()
    labels, trial, ends, before = online(base_feats)
    cut = int(ends[len(ends) // 2])
    changed = base_feats.clone()
    changed[dm.seqs.offsets[trial] + cut + 1: dm.seqs.offsets[trial + 1]] += 3.0  # every frame after `cut`
    labels_after, _, _, after = online(changed)
    assert np.array_equal(after[ends <= cut], before[ends <= cut])
    assert np.array_equal(labels_after[: cut + 1], labels[: cut + 1])
    assert not np.allclose(after[ends > cut], before[ends > cut])  # the change is visible later on
