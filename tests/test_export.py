"""ONNX export (`python -m surgformer.export --format onnx [--step]`): the graphs read raw inputs and answer as
PyTorch does in onnxruntime, the streaming step equals the PyTorch stream on a real trial, and the input contract
(metadata and the JSON beside) names what a program must feed."""

import json

import numpy as np
import pytest
import torch

from surgformer.config import run_cli
from surgformer.data.jigsaws import load_task
from surgformer.regimes import make_module

ort = pytest.importorskip("onnxruntime", reason="onnxruntime is the optional extra surgformer[onnx]")
onnx = pytest.importorskip("onnx", reason="onnx is the optional extra surgformer[onnx]")
from surgformer.export import StreamStep, export_onnx  # noqa: E402

MSTCN = {"name": "mstcn", "causal": True, "stages": 2, "layers": 3, "width": 8, "dropout": 0.0}


def _normalised_like_training(m, seed=0):
    g = torch.Generator().manual_seed(seed)
    m.feat_mean.copy_(torch.randn(m.n_feat, generator=g) * 0.1)
    m.feat_std.copy_(torch.rand(m.n_feat, generator=g) + 0.5)
    m.pos_mean.copy_(torch.randn(6, generator=g) * 10)
    m.pos_std.copy_(torch.rand(6, generator=g) * 5 + 1)
    return m


@pytest.mark.parametrize("task, kw", [
    ("gesture_recog", {"model": {"N": 1}, "decoder": "autoregressive"}),  # the paper's decoder, unrolled
    ("gesture_pred", {"model": MSTCN, "head": "duration"}),  # whole trial, offline graph over any length
    ("traj_pred", {"model": MSTCN, "ensemble": 2, "relative": True, "damped": True}),
])
def test_onnx_graphs_read_raw_inputs_and_answer_as_pytorch(tmp_path, task, kw):
    torch.manual_seed(0)  # at 5 Hz: a window of half the samples, the decoder unrolled over half the steps
    m = _normalised_like_training(make_module(task, hz=5, arm="psm", **kw).eval())
    c = export_onnx(m, tmp_path / "m.onnx")
    first = onnx.load(str(tmp_path / "m.onnx")).graph.input[0].type.tensor_type.shape.dim
    dims = [d.dim_param or d.dim_value for d in first]  # the dynamic axes as the contract names them
    assert dims == (["B", "T", m.n_feat] if m.REGIME == "trial" else ["B", dims[1], m.n_feat])
    s = ort.InferenceSession(str(tmp_path / "m.onnx"))
    for batch in (1, 3):  # not the batch it was exported with
        args = m.export_inputs(batch)
        if m.REGIME == "trial":  # nor its length
            args = tuple(a.repeat(1, 2, *[1] * (a.dim() - 2)) for a in args)
        raw = {i["name"]: a.numpy() for i, a in zip(c["inputs"], args)}
        raw["k"] = (args[0] * m.feat_std + m.feat_mean).numpy()  # raw: the graph normalises
        if "p" in raw:
            raw["p"] = ((torch.from_numpy(raw["p"]) * m.pos_std + m.pos_mean) / 1000).numpy()  # metres
        with torch.no_grad():
            want = m.export_forward(*args).numpy()
        np.testing.assert_allclose(s.run(None, raw)[0], want, atol=1e-4, rtol=1e-4)


def _stream_both(m, frames, tmp_path):
    """The PyTorch stream's posteriors and the exported step's (onnxruntime, fed as the contract says)."""
    from surgformer.stream import Streamer

    c = export_onnx(m, tmp_path / "step.onnx", step=True)
    s = ort.InferenceSession(str(tmp_path / "step.onnx"))
    states = {i["name"]: np.zeros(i["shape"], np.float32) for i in c["inputs"] if i["name"].startswith("state_")}
    torch_out, onnx_out, n = [], [], 0
    stream = Streamer(m)
    for i, f in enumerate(frames):
        r = stream.step(f)
        if i % c["decimation"]:
            assert r is None
            continue
        out = s.run(None, {"frame": f[None].astype(np.float32), "n": np.array([n]), **states})
        states = {f"state_{j}": v for j, v in enumerate(out[2:])}
        n += 1
        torch_out.append(r["probs"])
        onnx_out.append(out[1][0])
    return np.stack(torch_out), np.stack(onnx_out)


def test_the_exported_step_of_an_ensemble_streams_as_pytorch_does(tmp_path, synthetic_root):
    """An ensemble's members in one step (one model of the default's shape: the real-trial test below)."""
    torch.manual_seed(1)
    m = _normalised_like_training(make_module("gesture_recog", hz=10, arm="psm", model=MSTCN, ensemble=2))
    trial = load_task(synthetic_root, "Suturing").trials[0]
    a, b = _stream_both(m.eval(), trial.kinematics[:300], tmp_path)
    np.testing.assert_allclose(b, a, atol=1e-5, rtol=0)


def test_the_exported_step_streams_a_real_trial_as_pytorch_does(tmp_path, shared_root):
    """The default's stages (10 layers, 64 wide: dilations up to 512 samples back), two of them (a stage fed by
    another), on a real Knot_Tying recording, normalised as trained."""
    trial = load_task(shared_root, "Knot_Tying").trials[0]
    torch.manual_seed(2)
    m = make_module("gesture_recog", hz=10, arm="psm", model={**MSTCN, "stages": 2, "layers": 10, "width": 64})
    k, _ = m.normalise_frame(torch.from_numpy(trial.kinematics).float())  # identity so far: fit to this trial
    m.feat_mean.copy_(k.mean(0))
    m.feat_std.copy_(k.std(0).clamp(min=1e-6))
    a, b = _stream_both(m.eval(), trial.kinematics[:1500], tmp_path)
    np.testing.assert_allclose(b, a, atol=1e-5, rtol=0)


def test_the_cli_writes_the_contract_in_the_file_and_beside_it_and_refuses_a_step_it_cannot_export(tmp_path):
    from surgformer import export

    m = _normalised_like_training(make_module("gesture_recog", hz=10, arm="psm", model={"N": 1}).eval())
    ckpt = tmp_path / "w.ckpt"
    torch.save({"surgformer": {"task": "gesture_recog", "arm": "psm"}, "hyper_parameters": dict(m.hparams),
                "state_dict": m.state_dict()}, ckpt)
    assert run_cli(export.main, ["--ckpt", str(ckpt), "--out", str(tmp_path / "s.onnx"), "--format", "onnx",
                                 "--step"]) == 2  # a window model has no streaming step of its own
    assert not (tmp_path / "s.onnx").exists() and not (tmp_path / "s.json").exists()
    assert run_cli(export.main, ["--ckpt", str(ckpt), "--out", str(tmp_path / "w.onnx"), "--format", "onnx"]) == 0
    c = json.loads((tmp_path / "w.json").read_text())
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "w.onnx")).metadata_props}
    assert json.loads(meta["surgformer_contract"]) == c
    assert [f["name"] for f in c["feature_columns"]] == [m.inputs.layout.name(i) for i in m.inputs.columns]
    assert c["feature_columns"][0] == {"column": 38, "name": "psm_left_x"}  # the psm group, in order
    assert c["feature_columns"][-1] == {"column": 75, "name": "psm_right_grip"}
    assert (c["task"], c["rate_hz"], c["decimation"], c["graph"]) == ("gesture_recog", 10, 3, "window")
    assert [i["name"] for i in c["inputs"]] == ["k", "start"] and c["gesture_names"][1] == "G1"
    assert c["feature_mean"] == pytest.approx(m.feat_mean.tolist())
    assert c["gesture_names"][0] == "none"
    # a model trained on a dataset with its own labels exports them, its background as class 0
    m.layout = {"columns": {f"psm_{s}": {"pos": [f"{s}{a}" for a in "xyz"]} for s in ("left", "right")},
                "gestures": ["reach", "grasp"], "background": "idle"}
    assert export.contract(m, [], [], "window")["gesture_names"] == ["idle", "reach", "grasp"]
    with pytest.raises(export.ConfigError, match="without --step"):
        StreamStep(m)


def test_the_docs_onnx_program_streams_a_recording_as_the_pytorch_stream_does(tmp_path, synthetic_root):
    """docs/streaming.md's onnxruntime-only program, run as written on an exported step and a kinematics file."""
    import re
    import subprocess
    import sys

    from surgformer.stream import Streamer
    from tests.conftest import REPO

    text = (REPO / "docs" / "streaming.md").read_text()
    program = re.search(r"<!-- onnx program -->\n```python\n(.*?)```", text, re.S).group(1)
    assert len(program.splitlines()) <= 20
    (tmp_path / "stream.py").write_text(program)
    trial = load_task(synthetic_root, "Suturing").trials[0]
    recording = tmp_path / "trial.txt"
    np.savetxt(recording, trial.kinematics[:120], fmt="%.9e")
    torch.manual_seed(3)
    m = _normalised_like_training(make_module("gesture_recog", hz=10, arm="psm", model=MSTCN)).eval()
    export_onnx(m, tmp_path / "step.onnx", step=True)
    out = subprocess.run([sys.executable, str(tmp_path / "stream.py"), str(tmp_path / "step.onnx"), str(recording)],
                         capture_output=True, text=True, check=True).stdout.split("\n")
    s = Streamer(m)
    want = [(i, r) for i, f in enumerate(np.loadtxt(recording)) if (r := s.step(f)) is not None]
    got = [line.split() for line in out if line]
    assert [(int(g[0]), g[1]) for g in got] == [(i, f"G{r['gesture']}" if r["gesture"] else "none") for i, r in want]
