"""Streaming: equals the offline path on the same windows, survives bad frames, refuses unsafe checkpoints."""

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.checkpoints import CheckpointError, load_module
from surgformer.data.jigsaws import load_task
from surgformer.data.windows import Sequences
from surgformer.export import example_inputs, export_torchscript
from surgformer.stream import FrameError, Pipeline, Streamer
from tests.conftest import TINY, compose_cfg

pytestmark = pytest.mark.slow  # every test here trains models first

ONE = ["trainer.max_epochs=1", "trainer.limit_train_batches=5", "trainer.limit_val_batches=2",
       "trainer.limit_test_batches=2", "trainer.enable_progress_bar=false"]  # models to stream, not to score


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    out = {}
    # recognition twice: the default parallel decoder and the paper's autoregressive one (cached decoding)
    # the window recognisers (whole-trial streaming: tests/test_long_context.py)
    for key, task, extra in (("gesture_recog", "gesture_recog", ["+experiment=window_recog"]),
                             ("gesture_recog_ar", "gesture_recog", ["+experiment=window_recog",
                                                                    "task.options.decoder=autoregressive"]),
                             ("gesture_pred", "gesture_pred", ["+experiment=window_pred"]),
                             ("traj_pred", "traj_pred", ["+experiment=window_traj"])):
        d = tmp_path_factory.mktemp(key)
        training.train(compose_cfg(*TINY, *ONE, f"task={task}", "data.arm=psm", "model.N=1", *extra,
                                   output_dir=d))
        out[key] = d / "checkpoints" / "last.ckpt"
    return out


def _trial(synthetic_root):
    return load_task(synthetic_root, "Suturing").trials[0]


def _offline(module, trial, hz):
    """Normalised windows of one trial as the data module builds them (from its first frame, stride 1)."""
    seqs = Sequences.from_trials([trial], module.inputs, hz)
    k = (torch.from_numpy(seqs.feats) - module.feat_mean) / module.feat_std
    p = (torch.from_numpy(seqs.pos) - module.pos_mean) / module.pos_std
    return k, p, torch.from_numpy(seqs.labels)


def _stream_recognition(ckpt, trial, frames=150):
    s = Streamer.from_checkpoint(ckpt)
    outs = [s.step(f) for f in trial.kinematics[:frames]]
    T = s.spec.obs
    assert all(o is None for o in outs[: T - 1]) and all(o is not None for o in outs[T - 1:])
    k, _, _ = _offline(s.m, trial, 30)
    k = k[:frames]
    windows = k.unfold(0, T, 1).permute(0, 2, 1)  # window ending at frame i = row i - T + 1
    logits = s.m.net.generate(windows, s.start.expand(len(windows), -1)) if s.m.autoregressive else \
        s.m.parallel_logits(windows)
    offline = logits[:, -1].softmax(-1)
    online = torch.from_numpy(np.stack([o["probs"] for o in outs[T - 1:]]))
    torch.testing.assert_close(online, offline, atol=1e-5, rtol=0)


@pytest.mark.parametrize("key", ["gesture_recog", "gesture_recog_ar"])
def test_recognition_stream_equals_offline_synthetic(ckpts, synthetic_root, key):
    _stream_recognition(ckpts[key], _trial(synthetic_root))


@pytest.mark.parametrize("key", ["gesture_recog", "gesture_recog_ar"])
def test_recognition_stream_equals_offline_real_trial(ckpts, shared_root, key):
    trial = load_task(shared_root, "Knot_Tying").trials[0]
    _stream_recognition(ckpts[key], trial)


def test_prediction_and_trajectory_streams_equal_offline(ckpts, synthetic_root):
    trial = _trial(synthetic_root)
    pred, traj = Streamer.from_checkpoint(ckpts["gesture_pred"]), Streamer.from_checkpoint(ckpts["traj_pred"])
    T, P = pred.spec.obs, pred.spec.pred
    k, p, g = _offline(pred.m, trial, 10)
    n = len(k) - T - P + 1
    got_pred, got_traj = [], []
    for i, frame in enumerate(trial.kinematics[: 3 * (n + T - 2) + 1]):
        j = i // 3  # the 10 Hz sample this frame is (when i % 3 == 0)
        out = pred.step(frame, gesture=int(trial.labels[i]))
        fut = g[j + 1: j + 1 + P] if i % 3 == 0 else None
        out_t = traj.step(frame, gesture=int(trial.labels[i]), future=fut)
        if out is not None:
            got_pred.append(out["probs"])
            got_traj.append(out_t["future_positions_mm"])
        else:
            assert out_t is None
    assert len(got_pred) == n
    idx = torch.arange(n)[:, None] + torch.arange(T)
    fut_idx = idx[:, -1:] + 1 + torch.arange(P)
    logits = pred.m.forward_batch({"k": k[idx], "g_obs": g[idx]})
    torch.testing.assert_close(torch.from_numpy(np.stack(got_pred)), logits.softmax(-1), atol=1e-5, rtol=0)
    pos = traj.m.to_mm(traj.m.forward_batch({"k": k[idx], "g_obs": g[idx], "p_obs": p[idx], "g_fut": g[fut_idx]}))
    torch.testing.assert_close(torch.from_numpy(np.stack(got_traj)), pos, atol=1e-4, rtol=1e-6)


def test_bad_frames_raise_and_change_nothing(ckpts, synthetic_root):
    trial = _trial(synthetic_root)
    a, b = Streamer.from_checkpoint(ckpts["gesture_recog"]), Streamer.from_checkpoint(ckpts["gesture_recog"])
    for i, frame in enumerate(trial.kinematics[:40]):
        if i == 20:
            for bad in (frame[:75], np.r_[frame[:75], np.nan], ["x"] * 76):
                with pytest.raises(FrameError):
                    a.step(bad)
        ra, rb = a.step(frame), b.step(frame)
        if ra is not None:
            np.testing.assert_array_equal(ra["probs"], rb["probs"])


def test_pipeline_feeds_estimates(ckpts, synthetic_root):
    trial = _trial(synthetic_root)
    pipe = Pipeline(Streamer.from_checkpoint(ckpts["gesture_recog"]), Streamer.from_checkpoint(ckpts["gesture_pred"]),
                    Streamer.from_checkpoint(ckpts["traj_pred"]))
    outs = [pipe.step(f) for f in trial.kinematics[:120]]
    assert outs[29]["recognition"] is not None and outs[29]["prediction"] is None  # the recogniser is warm first
    assert any(o["trajectory"] is not None for o in outs)
    for o in outs:  # each forecast says what comes next and when: the first predicted gesture that differs
        p = o["prediction"]
        if p:
            cur, fut = o["recognition"]["gesture"], list(p["future_gestures"])
            changes = [j for j, g in enumerate(fut) if g != cur]
            assert (p["next_gesture"], p["change_in_s"]) == ((fut[changes[0]], (changes[0] + 1) / 10) if changes
                                                             else (None, None))  # 10 Hz predictor
    with pytest.raises(ValueError, match="prediction stage"):
        Pipeline(pipe.stages[0], None, pipe.stages[2])


def test_replay_cli_reports_bad_frames(ckpts, synthetic_root, tmp_path, capsys):
    src = synthetic_root / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    lines = src.read_text().splitlines()[:90]
    lines[10] = " ".join(lines[10].split()[:70])
    lines[20] = lines[20].replace(lines[20].split()[3], "nan", 1)
    lines[30] = lines[30].replace(lines[30].split()[5], "oops", 1)
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines) + "\n")
    from surgformer import stream
    from surgformer.config import run_cli  # what `python -m surgformer.stream` runs

    capsys.readouterr()
    assert run_cli(stream.main, ["--ckpt", str(ckpts["gesture_recog"]), "--replay", str(bad), "--out",
                                 str(tmp_path / "o.csv")]) == 0
    r = capsys.readouterr()
    for line in (11, 21, 31):
        assert f"bad.txt:{line}: bad frame skipped" in r.err
    # a bad frame is a gap on the file's clock (issue 14.6): 90 frames, outputs from frame 29 on but frame 30
    assert "90 frames, 60 outputs, 3 bad frames skipped" in r.out
    rows = (tmp_path / "o.csv").read_text().splitlines()[1:]
    assert len(rows) == 60 and all(int(row.split(",")[1]) == int(row.split(",")[0]) - 1 for row in rows)
    from surgformer import stream
    from surgformer.config import run_cli  # what `python -m surgformer.stream` runs

    assert run_cli(stream.main, ["--ckpt", str(ckpts["gesture_recog"]), "--replay", str(bad), "--task",
                                 "traj_pred"]) == 2
    assert "is a gesture_recog checkpoint" in capsys.readouterr().err


def test_checkpoints_load_weights_only_and_check_task(ckpts):
    m = load_module(ckpts["traj_pred"], task="traj_pred", arm="psm")
    assert m.NAME == "traj_pred" and m.pos_std.ne(1).any()  # the training normalisation came along
    with pytest.raises(CheckpointError, match="traj_pred checkpoint for the psm arm; expected arm mtm"):
        load_module(ckpts["traj_pred"], arm="mtm")
    with pytest.raises(CheckpointError, match="expected task gesture_recog"):
        load_module(ckpts["traj_pred"], task="gesture_recog")


class _Payload:
    def __reduce__(self):
        return (exec, ("import pathlib; pathlib.Path('PWNED').touch()",))


def test_pickled_object_payload_is_refused(ckpts, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ckpt = torch.load(ckpts["gesture_pred"], weights_only=True)
    ckpt["extra"] = _Payload()
    torch.save(ckpt, tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match="refused"):
        load_module(tmp_path / "evil.ckpt")
    assert not (tmp_path / "PWNED").exists()


@pytest.mark.parametrize("key", ["gesture_recog", "gesture_recog_ar", "gesture_pred", "traj_pred"])
def test_torchscript_export_parity(ckpts, tmp_path, key):
    m = load_module(ckpts[key])
    traced = export_torchscript(m, tmp_path / "m.pt")
    loaded = torch.jit.load(str(tmp_path / "m.pt"))
    torch.manual_seed(1)
    x = example_inputs(m, batch=5)
    from surgformer.export import Exportable

    ref = Exportable(m)(*x)
    torch.testing.assert_close(loaded(*x), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(traced(*x), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_replay_summarises_a_file_of_the_wrong_layout_and_refuses_what_it_cannot_use(ckpts, synthetic_root,
                                                                                     tmp_path, capsys):
    from surgformer import stream
    from surgformer.config import run_cli

    src = synthetic_root / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    wrong = tmp_path / "wrong.txt"  # every row short of columns: a file of another layout
    wrong.write_text("\n".join(" ".join(r.split()[:40]) for r in src.read_text().splitlines()[:200]) + "\n")
    capsys.readouterr()
    assert run_cli(stream.main, ["--ckpt", str(ckpts["gesture_recog"]), "--replay", str(wrong), "--quiet"]) == 2
    err = capsys.readouterr().err  # no usable frame: a data error
    assert len(err.splitlines()) <= 8, err  # five lines, a count, the verdict
    assert "... and 195 more bad frames skipped" in err and "no usable frame (200 rows, 200 bad)" in err
    recog, pred = str(ckpts["gesture_recog"]), str(ckpts["gesture_pred"])
    assert run_cli(stream.main, ["--ckpt", recog, "--replay", str(src), "--recognizer", recog]) == 2
    binary = tmp_path / "t.txt"
    binary.write_bytes(bytes(range(256)) * 8)
    assert run_cli(stream.main, ["--ckpt", pred, "--replay", str(src), "--transcription", str(binary)]) == 2
