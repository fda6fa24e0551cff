"""Issue 21: a model for use (+experiment=final) and `surgformer.annotate` on new recordings."""

import csv
import json
import shutil

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.annotate import main as annotate
from surgformer.data.jigsaws import load_task, parse_transcription
from surgformer.regimes import make_module
from surgformer.stream import Streamer
from tests.conftest import TINY, compose_cfg

FAST = ["trainer.enable_progress_bar=false", "trainer.max_epochs=1", "model.stages=1", "model.layers=3"]


@pytest.mark.slow
def test_a_final_model_annotates_a_folder_and_its_transcriptions_read_back(synthetic_root, tmp_path, capsys):
    run = tmp_path / "final"
    training.train(compose_cfg(*TINY, *FAST, "+experiment=final", output_dir=run))
    rec = json.loads((run / "metrics.json").read_text())
    assert rec["final"] and rec["fold"] is None and "no test user" in rec["split"]
    assert not [k for k in rec["metrics"] if k.startswith(("test/", "baseline/"))] and "val/acc" in rec["metrics"]
    assert rec["split"].startswith("every labelled trial: 14 train / 2 val")  # TINY: 8 users x 2, every user

    src = synthetic_root / "Suturing"  # recordings in the JIGSAWS layout, so the scores are added
    data = tmp_path / "new" / "Suturing"
    (data / "kinematics" / "AllGestures").mkdir(parents=True)
    (data / "transcriptions").mkdir()
    for name in ("Suturing_B001", "Suturing_C002"):
        shutil.copy(src / "kinematics" / "AllGestures" / f"{name}.txt", data / "kinematics" / "AllGestures")
        shutil.copy(src / "transcriptions" / f"{name}.txt", data / "transcriptions")
    (data / "kinematics" / "AllGestures" / "broken.txt").write_text("1 2 3\nnan\n")
    out = tmp_path / "out"
    assert annotate(["--ckpt", str(run), "--input", str(data / "kinematics" / "AllGestures"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "broken.txt: no usable row" in err and "line 1" in err  # the bad file named, the others annotated
    for name in ("Suturing_B001", "Suturing_C002"):
        n = len((data / "kinematics" / "AllGestures" / f"{name}.txt").read_text().splitlines())
        labels, issues = parse_transcription(name, (out / f"{name}.txt").read_text(), n)
        assert issues == []  # the reader reads our transcription back as valid
        header = (out / f"{name}.posteriors.csv").read_text().split("\n", 1)[0].split(",")
        classes = np.array([int(h.removeprefix("G")) for h in header[1:]])  # the gestures the model learnt
        probs = np.genfromtxt(out / f"{name}.posteriors.csv", delimiter=",", skip_header=1)[:, 1:]
        assert probs.shape == (n, len(classes)) and 1 < len(classes) < 16
        assert np.allclose(probs.sum(1), 1, atol=1e-3)  # the gestures it never saw carry no probability
        best = classes[probs.argmax(1)]
        labelled = best > 0
        assert (labels[labelled] == best[labelled]).all()
        conf = [float(line.split()[3]) for line in (out / f"{name}.confidence.txt").read_text().splitlines()]
        assert len(conf) == len((out / f"{name}.txt").read_text().splitlines()) and all(0 <= c <= 1 for c in conf)
        assert (out / f"{name}.png").stat().st_size > 0
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0] == "recording,gesture,segments,total_s,mean_s,share" and {r.split(",")[0] for r in rows[1:]} == {
        "Suturing_B001", "Suturing_C002"}
    assert "Against the transcriptions" in (out / "summary.md").read_text()


def test_window_posteriors_are_the_streamed_online_outputs(synthetic_root):
    torch.manual_seed(0)
    m = make_module("gesture_recog", model={"name": "transformer", "d_ff": 16}, hz=10, decoder="parallel").eval()
    kin = load_task(synthetic_root, "Suturing").trials[0].kinematics[:300].astype(np.float64)
    probs = m.frame_posteriors(kin)
    s = Streamer(m, jit=False)
    streamed = {i: out["probs"] for i, frame in enumerate(kin) if (out := s.step(frame)) is not None}
    assert np.isnan(probs[: 3 * 9]).all() and len(streamed) == 300 // 3 - 9
    for i, p in streamed.items():  # the window ending at frame i, held over the next two 30 Hz frames
        np.testing.assert_allclose(probs[i], p, atol=1e-5)
        np.testing.assert_allclose(probs[i + 1], p, atol=1e-5)


@pytest.mark.slow
def test_forecasts_say_what_comes_next_and_when_from_past_frames_only(synthetic_root, tmp_path, capsys):
    """--pred/--traj: at each sampled frame the next gesture, when, and the tooltips at the horizon, fed the
    online recogniser's labels; changing the frames after t changes no forecast made at t."""
    args = [*TINY, *FAST[:2], "data.synthetic.users=BC", "trainer.limit_train_batches=2", "cv.fold=B",
            "trainer.limit_test_batches=1"]
    runs = {}
    for task, extra in (("gesture_recog", FAST[2:]), ("gesture_pred", ["+experiment=window_pred", "model.N=1"]),
                        ("traj_pred", ["+experiment=window_traj", "model.N=1"])):
        runs[task] = tmp_path / task
        training.train(compose_cfg(*args, f"task={task}", *extra, output_dir=runs[task]))
    src = synthetic_root / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    lines = src.read_text().splitlines()[:240]
    later = [" ".join("0.5" for _ in range(76)) if i >= 150 else ln for i, ln in enumerate(lines)]
    out = {}
    for name, rows in (("orig", lines), ("later", later)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "rec.txt").write_text("\n".join(rows) + "\n")
        assert annotate(["--ckpt", str(runs["gesture_recog"]), "--input", str(tmp_path / name), "--out",
                         str(tmp_path / f"out_{name}"), "--pred", str(runs["gesture_pred"]),
                         "--traj", str(runs["traj_pred"])]) == 0
        with open(tmp_path / f"out_{name}" / "rec.forecast.csv") as f:
            out[name] = list(csv.DictReader(f))
    rows = out["orig"]
    assert list(rows[0]) == ["frame", "current", "next", "change_in_s", "after", "time_to_change_s",
                             *(f"{s}_{a}_mm" for s in ("left", "right") for a in "xyz")]
    frames = [int(r["frame"]) for r in rows]
    assert frames == sorted(frames) and frames[-1] <= 240 and len(frames) > 30
    true = parse_transcription("rec", (tmp_path / "out_orig" / "rec.txt").read_text(), 240)[0]
    for r in rows:
        assert r["current"] == f"G{true[int(r['frame']) - 1]}"  # fed the recogniser's own labels
        if r["next"]:
            assert r["next"] != r["current"] and 0 < float(r["change_in_s"]) <= 1.0  # within the 1 s horizon
        else:
            assert r["change_in_s"] == ""
        assert r["after"] == r["time_to_change_s"] == ""  # a window model has no duration head
    assert {r["frame"] for r in rows if r["left_x_mm"] != ""}  # trajectories came out
    # no forecast made at a frame before 150 reads the frames after it
    before = [r for r in out["orig"] if int(r["frame"]) <= 150]
    assert before == [r for r in out["later"] if int(r["frame"]) <= 150]
    assert out["orig"] != out["later"]  # ... and the later frames do change the later forecasts


def test_a_recording_too_short_for_the_model_is_reported_and_nothing_is_written_for_it(tmp_path, capsys):
    from surgformer.annotate import annotate as annotate_one
    from surgformer.config import run_cli
    from surgformer.data.schema import DataError

    m = make_module("gesture_recog", model={"name": "transformer", "d_ff": 16}, hz=10, decoder="parallel").eval()
    out = tmp_path / "out"
    out.mkdir()
    for n in (10, 1):  # a window model labels a frame only from a whole second (30 frames)
        path = tmp_path / f"short{n}.txt"
        path.write_text("\n".join(" ".join(["0.5"] * 76) for _ in range(n)) + "\n")
        with pytest.raises(DataError, match=f"short{n}.txt: {n} usable frames, too short for the model"):
            annotate_one([m], path, out, 0.05)
    assert not list(out.iterdir())
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert run_cli(annotate, ["--ckpt", str(tmp_path / "none"), "--input", str(tmp_path), "--out", str(blocker)]) == 2
    assert f"--out {blocker}: a file, not a folder" in capsys.readouterr().err
