"""The paper's Transformer encoder layers over a whole trial: online (causal, each frame attends to the last
`window` frames, keys/values cached when streaming) or offline (attention over the trial; with a window, over
the `window` frames centred on each frame). window None: the whole trial so far (online) or all of it.

Positions are ALiBi (Press et al. 2022): no positional vectors are added; each head penalises attention by its
slope times the distance between frames, so a trial longer than any seen in training needs nothing new.
Like the paper's model there is no embedding layer unless `d_model` is set (then one Linear d_in -> d_model).

forward(x [B,T,d_in], mask [B,T]) -> [out [B,T,d_out]]; a padded frame is never attended to by a real one.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from surgformer.errors import ConfigError
from surgformer.models.transformer import Attention, FeedForward


def alibi_slopes(heads: int) -> torch.Tensor:
    """Geometric slopes 2^(-8/h), 2^(-16/h), ... as in ALiBi."""
    return torch.tensor([2.0 ** (-8.0 * (i + 1) / heads) for i in range(heads)])


class BiasedAttention(Attention):
    def forward(self, x, bias):  # bias [B,h,T,T] additive (-inf where not allowed)
        q, k, v = (self.heads(t) for t in self.qkv(x))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, dropout_p=self.dropout if self.training else 0.0)
        return self.o(y.transpose(1, 2).flatten(2))

    def step(self, x, cache: dict, bias_row: torch.Tensor, keep: int):
        """x [1,d]; cache holds up to `keep` earlier keys/values [h, n, d/h]; bias_row [h, n+1]."""
        q, k, v = (t.view(self.h, 1, -1) for t in self.qkv(x))
        if "k" in cache:
            k, v = torch.cat([cache["k"], k], 1), torch.cat([cache["v"], v], 1)
        cache["k"], cache["v"] = k[:, -keep:] if keep else k[:, :0], v[:, -keep:] if keep else v[:, :0]
        att = (q @ k.transpose(1, 2) * self.scale + bias_row[:, None, -k.shape[1]:]).softmax(-1)
        return self.o((att @ v).reshape(1, -1))


class Layer(nn.Module):
    """Post-norm encoder layer, as the paper's (surgformer/models/transformer.py), with a biased attention."""

    def __init__(self, d, heads, d_ff, dropout):
        super().__init__()
        self.attn, self.ff = BiasedAttention(d, heads, dropout), FeedForward(d, d_ff)
        self.n1, self.n2, self.drop = nn.LayerNorm(d), nn.LayerNorm(d), nn.Dropout(dropout)

    def forward(self, x, bias):
        x = self.n1(x + self.drop(self.attn(x, bias)))
        return self.n2(x + self.drop(self.ff(x)))

    def step(self, x, cache, bias_row, keep):
        x = self.n1(x + self.attn.step(x, cache, bias_row, keep))
        return self.n2(x + self.ff(x))


class LongTransformer(nn.Module):
    REGIME, KEYS = "trial", ("causal", "lookahead_s", "window_s", "N", "heads", "d_model", "d_ff", "dropout")

    def __init__(self, d_in: int, d_out: int, refine=None, N: int = 2, heads: int = 2, d_model: int | None = 64,
                 d_ff: int = 256, dropout: float = 0.1, causal: bool = True, window: int | None = 300):
        super().__init__()
        d = d_model or d_in
        if N < 1 or heads < 1 or d % heads:
            raise ConfigError(f"model.heads={heads} must divide the model width {d} and model.N={N} be >= 1")
        if window is not None and window < 1:
            raise ConfigError(f"model.window_s must give at least one frame of attention, got {window} frames")
        self.causal, self.window = causal, window
        self.inp = nn.Linear(d_in, d) if d_model else nn.Identity()
        self.layers = nn.ModuleList(Layer(d, heads, d_ff, dropout) for _ in range(N))
        self.out = nn.Linear(d, d_out)
        self.register_buffer("slopes", alibi_slopes(heads), persistent=False)

    def bias(self, mask: torch.Tensor) -> torch.Tensor:
        """[B,T] -> [B,h,T,T]: -slope*|i-j|, -inf beyond the causal window or on padded keys (a padded query may
        attend to itself, so no row is empty)."""
        T = mask.shape[1]
        i, j = torch.arange(T)[:, None], torch.arange(T)[None, :]
        dist = (i - j).abs().float()
        w = self.window if self.window is not None else T + 1
        ok = (j <= i) & (i - j < w) if self.causal else (dist <= w // 2)
        ok = (ok[None] & mask[:, None, :]) | torch.eye(T, dtype=torch.bool)[None]
        bias = -self.slopes[:, None, None] * dist.to(self.slopes.device)
        return bias[None].masked_fill(~ok[:, None].to(bias.device), float("-inf"))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        h, bias = self.inp(x), self.bias(mask)
        for layer in self.layers:
            h = layer(h, bias)
        return [self.out(h)]

    # -- streaming (causal only): bounded work per frame, the last window - 1 keys/values per layer
    def stream_state(self) -> list:
        if not self.causal:
            raise ConfigError("streaming needs a causal (online) model: model.causal=true")
        if self.window is None:
            raise ConfigError("streaming needs a bounded attention window: set model.window_s")
        dist = torch.arange(self.window - 1, -1, -1, dtype=torch.float32)  # oldest key first
        return [{"bias": -self.slopes[:, None] * dist}] + [{} for _ in self.layers]

    def stream_step(self, x: torch.Tensor, state: list) -> torch.Tensor:
        h = self.inp(x)
        for layer, cache in zip(self.layers, state[1:]):
            h = layer.step(h, cache, state[0]["bias"], self.window - 1)
        return self.out(h)
