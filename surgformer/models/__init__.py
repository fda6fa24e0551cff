"""The models a task can drive: `model.name` picks one from MODELS, and its conf/model/<name>.yaml holds every key
it takes (`KEYS`), nothing else; a key it does not take is a config error.

Window models (REGIME "window") read one window (T_obs samples) and forecast or tag it: the paper's Transformer
and the LSTM / BiLSTM / TCN baselines. Whole-trial models ("trial") read the trial so far (`model.causal=true`,
online) or the whole trial (`false`, offline) and give one output per frame: MS-TCN, the paper's Transformer
layers over the long context with ALiBi positions, and an LSTM over the trial. surgformer/regimes/ says what
each regime does with them.
"""

from functools import partial

from surgformer.errors import ConfigError
from surgformer.models.long_transformer import LongTransformer
from surgformer.models.lookahead import Lookahead
from surgformer.models.lstm import LSTMNet, TrialLSTM
from surgformer.models.mstcn import MSTCN
from surgformer.models.tcn import TCN
from surgformer.models.transformer import Transformer, check_heads

MODELS = {"transformer": Transformer, "lstm": LSTMNet, "bilstm": LSTMNet, "tcn": TCN,
          "mstcn": MSTCN, "long_transformer": LongTransformer, "trial_lstm": TrialLSTM}


def model_class(cfg: dict):
    name = cfg.get("name", "transformer")
    if name not in MODELS:
        raise ConfigError(f"model.name must be one of {', '.join(MODELS)}, got {name!r}")
    return MODELS[name]


def model_regime(cfg: dict) -> str:
    """"window" or "trial": which regime (surgformer/regimes/) drives the configured model."""
    return model_class(cfg).REGIME


def model_kwargs(cfg: dict) -> dict:
    """The model's own keys from its config; any other key is a ConfigError naming it and the model."""
    cls, cfg = model_class(cfg), dict(cfg)
    name = cfg.pop("name", "transformer")
    unknown = sorted(set(cfg) - set(cls.KEYS))
    if unknown:
        raise ConfigError(f"model.{unknown[0]} is not a key of model {name} (its keys: {', '.join(cls.KEYS)}; "
                          f"conf/model/{name}.yaml)")
    return cfg


def build_window_model(cfg: dict, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool):
    """aligned: one output per input step from the encoder input alone (recognition taggers); otherwise the
    baselines read [encoder input, decoder input] and output `steps` future steps. The Transformer ignores it."""
    cls, kw = model_class(cfg), model_kwargs(cfg)
    if cls is Transformer:
        return Transformer(d_enc, d_dec, d_out, max_len=steps + 1, **kw)
    if cls is LSTMNet:
        cls = partial(LSTMNet, bidirectional=cfg.get("name") == "bilstm")
    return cls(d_enc, d_dec, d_out, steps, aligned, **kw)


def lookahead_samples(cfg: dict, hz: int) -> int | None:
    """`model.lookahead_s` at the model's rate: 0 online, L > 0 samples late, None offline (`null`)."""
    L = cfg.get("lookahead_s", 0.0)
    if L is None or not cfg.get("causal", True):
        if L:
            raise ConfigError("model.lookahead_s > 0 needs model.causal=true (lookahead_s=null: offline)")
        return None
    if isinstance(L, bool) or not isinstance(L, (int, float)) or L < 0:
        raise ConfigError(f"model.lookahead_s must be seconds >= 0 or null (offline), got {L!r}")
    return max(1, round(float(L) * hz)) if L > 0 else 0


def build_trial_model(cfg: dict, d_in: int, d_out: int, hz: int, refine=None):
    """A whole-trial model; `window_s` (seconds of attention) becomes frames at the model's rate `hz`;
    `lookahead_s` > 0 gives each frame's output L seconds late (Lookahead), null builds the offline model."""
    cls, kw = model_class(cfg), model_kwargs(cfg)
    ahead = lookahead_samples(cfg, hz)
    kw.pop("lookahead_s", None)
    if ahead is None:
        kw["causal"] = False
    if "window_s" in kw:  # null: no window (the whole trial)
        w = kw.pop("window_s")
        kw["window"] = None if w is None else max(1, round(float(w) * hz))
    net = cls(d_in, d_out, refine, **kw)
    return Lookahead(net, ahead) if ahead else net


__all__ = ["MODELS", "ConfigError", "LSTMNet", "LongTransformer", "MSTCN", "TCN", "TrialLSTM", "Transformer",
           "Lookahead", "build_trial_model", "build_window_model", "check_heads", "lookahead_samples", "model_class",
           "model_kwargs", "model_regime"]
