"""Export a trained task model: `python -m surgformer.export --ckpt PATH --out FILE [--format onnx] [--step]`.

TorchScript (`--format torchscript`, the default): the task's `export_forward` on normalised inputs, as the
LightningModule computes it (recognition logits, prediction logits, future positions in mm).

ONNX (`--format onnx`): the same graph with the training normalisation inside it, so it reads raw kinematics;
`--step` exports instead an online MS-TCN recogniser's per-sample streaming step (one raw frame of the layout,
76 columns for JIGSAWS, the sample count and the layers' buffers in; logits, probabilities and the updated
buffers out). Its input contract (the feature columns in order, source layout, rate and decimation,
normalisation, gesture names, the task, every input and output) is in the file's metadata (`surgformer_contract`)
and in a JSON file beside it (FILE with .json), so a program without surgformer can build valid inputs
(docs/streaming.md shows one).
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import sys
import warnings
from pathlib import Path

import torch
from torch import nn

from surgformer.checkpoints import load_module
from surgformer.config import run_cli
from surgformer.data.schema import M_TO_MM
from surgformer.errors import ConfigError
from surgformer.models.ensemble import Ensemble
from surgformer.models.lookahead import Lookahead
from surgformer.models.mstcn import MSTCN, FusedStep, PureStep
from surgformer.tasks.base import TaskModule
from surgformer.tasks.traced import Exportable, trace

INPUTS = {  # what each export_forward argument holds (shapes: B batch, T samples at rate_hz)
    "k": ("float32", "[B,T,F]", "raw kinematics: feature_columns in order (then task_code, if any)"),
    "mask": ("bool", "[B,T]", "true for real samples (false pads a shorter trial in a batch)"),
    "g": ("int64", "[B,T]", "the current gesture of each sample (an index of gesture_names)"),
    "p": ("float32", "[B,T,6]", "raw tooltip positions in metres: position_columns in order"),
    "g_fut": ("int64", "[B,T_pred]", "the gestures of the T_pred samples to forecast"),
    "start": ("float32", "[B,16]", "the autoregressive decoder's start vector (surgformer.stream draws one)"),
}


def example_inputs(module: TaskModule, batch: int = 2) -> tuple:
    return module.export_inputs(batch)


def export_torchscript(module: TaskModule, path: str | Path) -> torch.jit.ScriptModule:
    traced = trace(module)
    traced.save(str(path))
    return traced


class RawInputs(nn.Module):
    """export_forward with the training normalisation in front: k and p are read raw."""

    def __init__(self, module: TaskModule, names: list[str]):
        super().__init__()
        self.m, self.names = module.eval(), names

    def forward(self, *inputs):
        m, args = self.m, dict(zip(self.names, inputs))
        if "k" in args:
            args["k"] = (args["k"] - m.feat_mean) / m.feat_std
        if "p" in args:
            args["p"] = (args["p"] * M_TO_MM - m.pos_mean) / m.pos_std
        return m.export_forward(*args.values())


class StreamStep(nn.Module):
    """An online MS-TCN recogniser's per-sample step as a pure function: (frame [1,width] raw, n [1] samples before
    this one, buffers) -> (logits [1,16], probabilities [1,16], buffers); an ensemble's members in one step."""

    def __init__(self, module: TaskModule):
        super().__init__()
        net = module.net
        core = net.stack if isinstance(net, Ensemble) else net
        core = core.net if isinstance(core, Lookahead) else core
        if not hasattr(module, "step_outputs") or type(core) is not MSTCN or not core.causal:
            raise ConfigError("--step exports an online MS-TCN recogniser's streaming step (model=mstcn, "
                              "model.causal=true, task=gesture_recog); export this model without --step")
        if module.options.filter != "none":
            raise ConfigError("--step: task.options.filter=hmm runs in surgformer.stream, not in the exported step; "
                              "evaluate with filter=none or stream with surgformer.stream")
        self.m, self.step = module.eval(), PureStep(FusedStep(core))
        self.k = len(net) if isinstance(net, Ensemble) else 1

    def forward(self, frame: torch.Tensor, n: torch.Tensor, *states: torch.Tensor):
        k, _ = self.m.normalise_frame(frame)
        y, states = self.step(k, n, list(states))
        if self.k > 1:
            y = self.m.net.join_columns(y)
        return (*self.m.step_outputs(y), *states)

    def fresh(self) -> list[torch.Tensor]:
        return self.step.fresh()


def contract(module: TaskModule, inputs: list[dict], outputs: list[dict], graph: str) -> dict:
    """What a program needs to feed the exported graph, without surgformer."""
    inp, layout = module.inputs, module.layout
    cols, name = inp.columns, inp.layout.name
    n_code = module.n_feat - len(cols)
    c = {"task": module.NAME, "graph": graph,
         "source_layout": ("a 76-column JIGSAWS kinematics row (columns named below; positions in metres)" if not
                           layout else {f"table map (data.table) the {inp.layout.width} columns (19 a body: "
                                        "surgformer.data.channels) were read with": layout}),
         "layout": inp.layout.as_dict(), "width": inp.layout.width,
         "rate_hz": module.hz, "decimation": module.rate_step,
         "decimation_means": f"the model reads every {module.rate_step}th frame of a 30 Hz recording, from its "
                             "first (frames 0, {0}, {1}, ...)".format(module.rate_step, 2 * module.rate_step),
         "feature_columns": [{"column": i, "name": name(i)} for i in cols],
         "position_columns": [{"column": i, "name": name(i)} for i in inp.position_columns],
         "normalisation": "inside the graph: inputs are raw; (x - mean) / std with the training split's values "
                          "below (positions: metres x 1000, then normalised)",
         "feature_mean": module.feat_mean.tolist(), "feature_std": module.feat_std.tolist(),
         "position_mean_mm": module.pos_mean.tolist(), "position_std_mm": module.pos_std.tolist(),
         # the dataset's names (a table's map); class 0 of a dataset that declares no background: no gesture
         "gesture_names": module.class_names if module.background is not None else ["none", *module.class_names[1:]],
         "inputs": inputs, "outputs": outputs, "late_samples": getattr(module, "lookahead", 0)}
    if n_code:
        c["task_code"] = [1.0] + [0.0] * (n_code - 1)  # a pooled model's indicator of its target task
    return c


def export_onnx(module: TaskModule, path: str | Path, step: bool = False) -> dict:
    """Write the ONNX graph, its contract in the metadata and beside it as JSON; returns the contract."""
    import onnx

    path = Path(path)
    module.eval()
    if step:
        graph = StreamStep(module)
        states = graph.fresh()
        width = module.inputs.layout.width
        args = (torch.zeros(1, width), torch.zeros(1, dtype=torch.long), *states)
        names = ["frame", "n"] + [f"state_{i}" for i in range(len(states))]
        out_names = ["logits", "probs"] + [f"state_out_{i}" for i in range(len(states))]
        inputs = [{"name": "frame", "dtype": "float32", "shape": [1, width], "meaning": f"one raw frame, the "
                   f"{width} columns of source_layout (the graph picks and normalises feature_columns)"},
                  {"name": "n", "dtype": "int64", "shape": [1], "meaning": "samples streamed before this one "
                   "(0 for a trial's first; count the samples fed, not the 30 Hz frames)"}]
        inputs += [{"name": f"state_{i}", "dtype": "float32", "shape": list(s.shape), "meaning": "layer buffer: "
                    "zeros at a trial's start, then the last call's state_out"} for i, s in enumerate(states)]
        outputs = [{"name": "logits", "shape": [1, module.n_classes]},
                   {"name": "probs", "shape": [1, module.n_classes], "meaning": "the gesture posterior"},
                   {"name": "state_out_<i>", "meaning": "feed back as state_<i> with the next sample"}]
        dynamic = None
    else:
        names = list(inspect.signature(module.export_forward).parameters)
        graph, args = RawInputs(module, names), module.export_inputs(2)
        out_names = ["output"]
        # any batch, and a whole-trial graph any length; DYNAMIC: each range as the graph sets it (a named Dim's
        # default range made the exporter fail its first capture of a whole-trial graph, and capture again)
        timed, any_size = module.REGIME == "trial", torch.export.Dim.DYNAMIC
        dynamic = (tuple({0: any_size, **({1: any_size} if timed and a.dim() > 1 else {})} for a in args),)
        inputs = [{"name": n, "dtype": INPUTS[n][0], "shape": INPUTS[n][1], "meaning": INPUTS[n][2]} for n in names]
        outputs = [{"name": "output", "meaning": inspect.getdoc(module.export_forward).split("\n")[0]}]
    kind = "stream_step" if step else ("whole_trial" if module.REGIME == "trial" else "window")
    c = contract(module, inputs, outputs, kind)
    module._jit_is_scripting = True  # Lightning's switch that keeps tracing from touching `.trainer`
    exporter_log = logging.getLogger("torch.onnx")  # its notes on optional packages (torchvision) are not ours
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(graph, args, str(path), input_names=names, output_names=out_names,
                              dynamic_shapes=dynamic, dynamo=True, verbose=False, external_data=False)
    finally:
        module._jit_is_scripting = False
        exporter_log.setLevel(level)
    model = onnx.load(str(path))
    if dynamic:
        name_dims(model, ("B", "T"))
    entry = model.metadata_props.add()
    entry.key, entry.value = "surgformer_contract", json.dumps(c)
    onnx.save(model, str(path))
    path.with_suffix(".json").write_text(json.dumps(c, indent=2))
    return c


def name_dims(model, names) -> None:
    """The exporter's symbols for the first input's dynamic axes (s0, s1, ...) -> the contract's names (B, T),
    on every input, output and intermediate value of the graph."""
    first = model.graph.input[0].type.tensor_type.shape.dim
    rename = {d.dim_param: n for d, n in zip(first, names) if d.dim_param}
    for v in (*model.graph.input, *model.graph.output, *model.graph.value_info):
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param in rename:  # (assigning dim_param would clear a fixed dim_value)
                d.dim_param = rename[d.dim_param]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript")
    p.add_argument("--step", action="store_true", help="onnx: the online recogniser's per-sample streaming step")
    a = p.parse_args(argv)
    out = Path(a.out)
    blocked = next((d for d in out.parents if d.exists() and not d.is_dir()), None)
    if blocked is not None or out.is_dir():
        raise ConfigError(f"--out {out}: " + (f"{blocked} is a file, not a folder" if blocked else "a folder; name "
                                              "the file to write (e.g. model.pt)"))
    if a.step and a.format != "onnx":
        raise ConfigError("--step needs --format onnx")
    if a.format == "onnx":
        try:
            import onnx  # noqa: F401
        except ImportError:
            raise ConfigError("--format onnx needs the onnx package: pip install 'surgformer[onnx]'") from None
    module = load_module(a.ckpt)
    out.parent.mkdir(parents=True, exist_ok=True)
    if a.format == "onnx":
        export_onnx(module, out, a.step)
        print(f"written {out} and its input contract {out.with_suffix('.json')}")
    else:
        export_torchscript(module, out)
        print(f"written {out}")


__all__ = ["Exportable", "StreamStep", "contract", "example_inputs", "export_onnx",
           "export_torchscript", "trace"]


if __name__ == "__main__":
    sys.exit(run_cli(main))
