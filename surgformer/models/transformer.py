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

from surgformer.errors import ConfigError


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
        self.h, self.dropout, self.scale = heads, dropout, (d // heads) ** -0.5
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def heads(self, x: torch.Tensor) -> torch.Tensor:
        """[B,T,d] -> [B,h,T,d/h], without shape arithmetic (a traced graph then has no size ops)."""
        return x.unflatten(-1, (self.h, -1)).transpose(1, 2)

    def fused(self, q_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Self-attention's q/k/v weights as one projection; q_scale folds the attention scale into the query."""
        return (torch.cat((self.q.weight * q_scale, self.k.weight, self.v.weight)),
                torch.cat((self.q.bias * q_scale, self.k.bias, self.v.bias)))

    def qkv(self, x: torch.Tensor):
        return F.linear(x, *self.fused()).chunk(3, -1)

    def forward(self, x, kv=None, causal=False):
        """x [B,T,d] attends to kv (default x): training and full-sequence decoding."""
        if kv is None:
            q, k, v = (self.heads(t) for t in self.qkv(x))
        else:
            q, k, v = self.heads(self.q(x)), self.heads(self.k(kv)), self.heads(self.v(kv))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0,
                                           is_causal=causal)
        return self.o(y.transpose(1, 2).flatten(2))

    def step(self, x, cache: dict, memory=None):
        """One new query x [B,d] (2-D, so each projection is one addmm). Self-attention (memory None) appends
        this step's keys/values to `cache`; cross-attention projects `memory` once and reuses it. Heads are
        folded into the batch (3-D tensors, plain bmm) and keys cached transposed ([B*h, d/h, T]), so a traced
        step carries no shape arithmetic and no per-step reshaping of the cache."""
        dh = self.q.in_features // self.h
        if "w" not in cache:  # the attention scale rides on the query weights, built once per decode
            cache["w"], cache["b"] = (self.fused(self.scale) if memory is None else
                                      (self.q.weight * self.scale, self.q.bias * self.scale))
        if memory is None:
            q, k, v = F.linear(x, cache["w"], cache["b"]).chunk(3, -1)
            k, v = k.reshape(-1, dh, 1), v.reshape(-1, 1, dh)
            if "k" in cache:
                k, v = torch.cat([cache["k"], k], 2), torch.cat([cache["v"], v], 1)
            cache["k"], cache["v"] = k, v
        else:
            q = F.linear(x, cache["w"], cache["b"])
            if "k" not in cache:  # [B,T,d] -> [B*h, d/h, T] and [B*h, T, d/h], contiguous once
                cache["k"] = self.heads(self.k(memory)).transpose(-2, -1).flatten(0, 1).contiguous()
                cache["v"] = self.heads(self.v(memory)).flatten(0, 1).contiguous()
            k, v = cache["k"], cache["v"]
        att = torch.bmm(q.reshape(-1, 1, dh), k).softmax(-1)  # [B*h, 1, T]
        return self.o(torch.bmm(att, v).reshape(-1, self.q.in_features))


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

    def forward(self, x, memory, causal=True):
        x = self.n1(x + self.drop(self.self_attn(x, causal=causal)))
        x = self.n2(x + self.drop(self.cross(x, memory)))
        return self.n3(x + self.drop(self.ff(x)))

    def step(self, x, memory, cache):
        """Inference step on x [B,d] (no dropout: decode_step is only used in eval)."""
        x = self.n1(x + self.self_attn.step(x, cache[0]))
        x = self.n2(x + self.cross.step(x, cache[1], memory))
        return self.n3(x + self.ff(x))


class Transformer(nn.Module):
    REGIME, KEYS = "window", ("N", "h_enc", "h_dec", "d_ff", "dropout", "causal")

    def __init__(self, d_enc: int, d_dec: int, d_out: int, N: int = 1, h_enc: int = 1, h_dec: int = 1,
                 d_ff: int = 512, dropout: float = 0.1, causal: bool = True, max_len: int = 512):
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

    def reorder_cache(self, cache: list, index: torch.Tensor) -> None:
        """Keep the batch rows `index` of the self-attention caches (beam search: each hypothesis continues its
        parent's keys/values). Cross-attention caches are the same for every row of one input and stay."""
        for layer, (c_self, _) in zip(self.decoder, cache):
            for key in ("k", "v"):  # heads are folded into the batch: [B*h, ...]
                c_self[key] = c_self[key].unflatten(0, (-1, layer.self_attn.h))[index].flatten(0, 1)

    def decode_step(self, tgt_step: torch.Tensor, memory: torch.Tensor, pos: int, cache: list) -> torch.Tensor:
        """Output [B,d_out] for decoder position `pos` given its input [B,d_dec]; earlier positions live in
        `cache`. Equals decode(...)[:, pos] of the full causal prefix (in eval), without recomputing it."""
        x = tgt_step + self.pe_dec[pos]
        for layer, c in zip(self.decoder, cache):
            x = layer.step(x, memory, c)
        return self.out(x)

    # -- decoding: each output fed back as the next input, one-hot (recognition's labels)
    def label_input(self, labels: torch.Tensor) -> torch.Tensor:
        return F.one_hot(labels, self.d_dec).to(self.out.weight.dtype)

    @torch.inference_mode()  # cheaper per op than no_grad: ~20% of the cached decoding time at batch 64
    def generate(self, src: torch.Tensor, start: torch.Tensor, use_cache: bool = True,
                 bias: torch.Tensor | None = None) -> torch.Tensor:
        """Greedy autoregressive decoding of src [B,T,d_enc] from the first input start [B,d_dec]: logits
        [B,T,d_out]. use_cache=False recomputes every prefix (the reference the cache is tested against). `bias`
        [d_out] is added to every step's logits before its label is chosen (outputs limited to some classes)."""
        memory = self.encode(src)
        logits, x = [], start[:, None]
        bias = 0.0 if bias is None else bias
        if not use_cache:
            for _ in range(src.shape[1]):
                logits.append(self.decode(x, memory)[:, -1] + bias)
                x = torch.cat([x, self.label_input(logits[-1].argmax(-1))[:, None]], 1)
        else:
            cache, x = self.new_cache(), start
            for j in range(src.shape[1]):
                logits.append(self.decode_step(x, memory, j, cache) + bias)
                x = self.label_input(logits[-1].argmax(-1))
        return torch.stack(logits, 1)

    @torch.inference_mode()
    def beam_search(self, src: torch.Tensor, start: torch.Tensor, width: int,
                    bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The label sequence of highest total log-probability: labels [B,T] and the distributions [B,T,d_out]
        the model gave at each step of the chosen sequence."""
        B, T, C = src.shape[0], src.shape[1], self.d_out
        memory = self.encode(src).repeat_interleave(width, 0)
        cache, x = self.new_cache(), start.repeat_interleave(width, 0)
        score = torch.full((B, width), float("-inf"), device=src.device)
        score[:, 0] = 0.0  # one live hypothesis at the start
        labels = torch.zeros(B, width, 0, dtype=torch.long, device=src.device)
        dists = torch.zeros(B, width, 0, C, device=src.device)
        rows = torch.arange(B, device=src.device)[:, None] * width
        for j in range(T):
            logp = (self.decode_step(x, memory, j, cache) + (0.0 if bias is None else bias)).log_softmax(-1)
            logp = logp.view(B, width, C)
            score, idx = (score[..., None] + logp).view(B, -1).topk(width, -1)
            parent, token = idx // C, idx % C
            self.reorder_cache(cache, (rows + parent).view(-1))
            labels = torch.cat([labels.gather(1, parent[..., None].expand_as(labels)), token[..., None]], 2)
            step = logp.gather(1, parent[..., None].expand(-1, -1, C)).exp()
            dists = torch.cat([dists.gather(1, parent[..., None, None].expand_as(dists)), step[:, :, None]], 2)
            x = self.label_input(token.view(-1))
        return labels[:, 0], dists[:, 0]  # topk is sorted: hypothesis 0 is the best
