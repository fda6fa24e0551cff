"""The paper's encoder-decoder Transformer without embedding layers (Shi, Zheng, Fey, IROS 2022).

d_model of the encoder is the number of input features (d_enc) and of the decoder the number of decoder
input features (d_dec); sinusoidal positional encodings are added to both inputs; post-norm layers as in
Vaswani et al.; an output Linear d_enc -> d_dec after the encoder and d_dec -> d_out after the decoder.
The layers are written out (rather than nn.Transformer) so incremental decoding can reuse cached keys/values.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class ConfigError(ValueError):
    """A model configuration that cannot be built; raised before anything trains."""


def check_heads(d_enc: int, h_enc: int, d_dec: int, h_dec: int) -> None:
    for name, d, h in (("h_enc", d_enc, h_enc), ("h_dec", d_dec, h_dec)):
        if h < 1 or d % h:
            divisors = [k for k in range(1, d + 1) if d % k == 0]
            raise ConfigError(f"model.{name}={h} must divide its model width {d} (valid: {divisors})")


def sinusoidal(length: int, d: int) -> torch.Tensor:
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(length, d)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)[:, : d // 2]  # odd widths drop the last cosine
    return pe


class Attention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.h, self.dropout = heads, dropout
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.h, d // self.h).transpose(1, 2)

    def forward(self, x, kv=None, causal=False, cache=None):
        """x [B,Tq,d] attends to kv (default x). With `cache` (a dict), keys/values of earlier calls are
        kept and the new ones appended: x is then only the newest query step(s)."""
        q = self.split(self.q(x))
        src = x if kv is None else kv
        if cache is not None and kv is not None and "k" in cache:  # cross-attention: memory fixed
            k, v = cache["k"], cache["v"]
        else:
            k, v = self.split(self.k(src)), self.split(self.v(src))
            if cache is not None:
                if kv is None and "k" in cache:  # self-attention: append this step's keys/values
                    k, v = torch.cat([cache["k"], k], 2), torch.cat([cache["v"], v], 2)
                cache["k"], cache["v"] = k, v
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0,
                                           is_causal=causal and cache is None)
        b, h, t, dh = y.shape
        return self.o(y.transpose(1, 2).reshape(b, t, h * dh))


class FeedForward(nn.Sequential):
    """Position-wise Linear-ReLU-Linear; dropout acts on its output (Vaswani et al.), not inside."""

    def __init__(self, d: int, d_ff: int):
        super().__init__(nn.Linear(d, d_ff), nn.ReLU(), nn.Linear(d_ff, d))


class EncoderLayer(nn.Module):
    def __init__(self, d, heads, d_ff, dropout):
        super().__init__()
        self.attn, self.ff = Attention(d, heads, dropout), FeedForward(d, d_ff)
        self.n1, self.n2, self.drop = nn.LayerNorm(d), nn.LayerNorm(d), nn.Dropout(dropout)

    def forward(self, x):
        x = self.n1(x + self.drop(self.attn(x)))
        return self.n2(x + self.drop(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, d_ff, dropout):
        super().__init__()
        self.self_attn, self.cross = Attention(d, heads, dropout), Attention(d, heads, dropout)
        self.ff = FeedForward(d, d_ff)
        self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x, memory, causal=True, cache=None):
        c_self, c_cross = (None, None) if cache is None else cache
        x = self.n1(x + self.drop(self.self_attn(x, causal=causal, cache=c_self)))
        x = self.n2(x + self.drop(self.cross(x, memory, cache=c_cross)))
        return self.n3(x + self.drop(self.ff(x)))


class Transformer(nn.Module):
    def __init__(self, d_enc: int, d_dec: int, d_out: int, N: int = 1, h_enc: int = 1, h_dec: int = 1,
                 d_ff: int = 512, dropout: float = 0.1, causal: bool = True, max_len: int = 512, **_ignored):
        super().__init__()
        check_heads(d_enc, h_enc, d_dec, h_dec)
        if N < 1:
            raise ConfigError(f"model.N must be at least 1, got {N}")
        self.d_enc, self.d_dec, self.d_out, self.causal = d_enc, d_dec, d_out, causal
        self.register_buffer("pe_enc", sinusoidal(max_len, d_enc), persistent=False)
        self.register_buffer("pe_dec", sinusoidal(max_len, d_dec), persistent=False)
        self.encoder = nn.ModuleList(EncoderLayer(d_enc, h_enc, d_ff, dropout) for _ in range(N))
        self.enc_out = nn.Linear(d_enc, d_dec)
        self.decoder = nn.ModuleList(DecoderLayer(d_dec, h_dec, d_ff, dropout) for _ in range(N))
        self.out = nn.Linear(d_dec, d_out)
        self.drop = nn.Dropout(dropout)

    def encode(self, src: torch.Tensor) -> torch.Tensor:
        x = self.drop(src + self.pe_enc[: src.shape[1]])
        for layer in self.encoder:
            x = layer(x)
        return self.enc_out(x)

    def decode(self, tgt: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = self.drop(tgt + self.pe_dec[: tgt.shape[1]])
        for layer in self.decoder:
            x = layer(x, memory, causal=self.causal)
        return self.out(x)

    def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        return self.decode(tgt, self.encode(src))

    def new_cache(self) -> list:
        return [({}, {}) for _ in self.decoder]

    def decode_step(self, tgt_step: torch.Tensor, memory: torch.Tensor, pos: int, cache: list) -> torch.Tensor:
        """Output for decoder position `pos` given its input [B,1,d_dec]; earlier positions live in `cache`.
        Equals decode(...)[:, pos] of the full causal prefix, without recomputing it."""
        x = self.drop(tgt_step + self.pe_dec[pos: pos + 1])
        for layer, c in zip(self.decoder, cache):
            x = layer(x, memory, causal=True, cache=c)
        return self.out(x)[:, 0]
