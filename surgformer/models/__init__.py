"""The models a task can drive (`model.name`).

Window models read one window (T_obs samples) and forecast or tag it: the paper's Transformer and the LSTM /
BiLSTM / TCN baselines. Whole-trial models read the trial so far (`model.causal=true`, online) or the whole
trial (`false`, offline) and give one output per frame: MS-TCN, the paper's Transformer layers over the long
context with ALiBi positions, and an LSTM over the trial.
"""

from surgformer.models.long_transformer import LongTransformer
from surgformer.models.lstm import LSTMNet, TrialLSTM
from surgformer.models.mstcn import MSTCN
from surgformer.models.tcn import TCN
from surgformer.models.transformer import ConfigError, Transformer, check_heads

WINDOW_MODELS = ("transformer", "lstm", "bilstm", "tcn")
TRIAL_MODELS = {"mstcn": MSTCN, "long_transformer": LongTransformer, "trial_lstm": TrialLSTM}


def _name(cfg: dict) -> str:
    name = cfg.get("name", "transformer")
    if name not in WINDOW_MODELS and name not in TRIAL_MODELS:
        raise ConfigError(f"model.name must be one of {', '.join([*WINDOW_MODELS, *TRIAL_MODELS])}, got {name!r}")
    return name


def is_whole_trial(cfg: dict) -> bool:
    return _name(cfg) in TRIAL_MODELS


def build_window_model(cfg: dict, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool):
    """aligned: one output per input step from the encoder input alone (recognition taggers); otherwise the
    baselines read [encoder input, decoder input] and output `steps` future steps. The Transformer ignores it."""
    cfg = dict(cfg)
    name = _name(cfg)
    cfg.pop("name", None)
    if name == "transformer":
        return Transformer(d_enc, d_dec, d_out, max_len=steps + 1, **cfg)
    if name in ("lstm", "bilstm"):
        return LSTMNet(d_enc, d_dec, d_out, steps, aligned, bidirectional=name == "bilstm", **cfg)
    return TCN(d_enc, d_dec, d_out, steps, aligned, **cfg)


def build_trial_model(cfg: dict, d_in: int, d_out: int, hz: int, refine=None):
    """A whole-trial model; `window_s` (seconds of attention) becomes frames at the model's rate `hz`."""
    cfg = dict(cfg)
    cls = TRIAL_MODELS[_name(cfg)]
    cfg.pop("name", None)
    if "window_s" in cfg:  # null: no window (the whole trial)
        w = cfg.pop("window_s")
        cfg["window"] = None if w is None else max(1, round(float(w) * hz))
    return cls(d_in, d_out, refine, **cfg)


__all__ = ["TRIAL_MODELS", "WINDOW_MODELS", "ConfigError", "LSTMNet", "LongTransformer", "MSTCN", "TCN", "TrialLSTM",
           "Transformer", "build_trial_model", "build_window_model", "check_heads", "is_whole_trial"]
