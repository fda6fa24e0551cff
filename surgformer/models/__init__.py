"""The models a task can drive (`model.name`): the paper's Transformer and the LSTM / BiLSTM / TCN baselines."""

from surgformer.models.lstm import LSTMNet
from surgformer.models.tcn import TCN
from surgformer.models.transformer import ConfigError, Transformer, check_heads

MODELS = ("transformer", "lstm", "bilstm", "tcn")


def build_model(cfg: dict, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool):
    """aligned: one output per input step from the encoder input alone (recognition taggers); otherwise the
    baselines read [encoder input, decoder input] and output `steps` future steps. The Transformer ignores it."""
    cfg = dict(cfg)
    name = cfg.pop("name", "transformer")
    if name == "transformer":
        return Transformer(d_enc, d_dec, d_out, max_len=steps + 1, **cfg)
    if name in ("lstm", "bilstm"):
        return LSTMNet(d_enc, d_dec, d_out, steps, aligned, bidirectional=name == "bilstm", **cfg)
    if name == "tcn":
        return TCN(d_enc, d_dec, d_out, steps, aligned, **cfg)
    raise ConfigError(f"model.name must be one of {', '.join(MODELS)}, got {name!r}")


__all__ = ["MODELS", "ConfigError", "LSTMNet", "TCN", "Transformer", "build_model", "check_heads"]
