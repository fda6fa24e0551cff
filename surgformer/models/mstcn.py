"""MS-TCN (Farha & Gall 2019) over whole trials: a prediction stage and refinement stages of dilated residual
convolutions; `causal=True` pads on the left only, so the output at frame t uses frames up to t (online).

forward(x [B,T,d_in], mask [B,T]) -> [stage outputs [B,T,d_out]], the last one the model's output. Each
refinement stage reads `refine(previous output)` (class probabilities for the gesture tasks). Features are
multiplied by the mask after every layer, so a padded trial gets exactly the outputs it gets alone.

`members=K` holds K independent MS-TCNs in one network (an ensemble, surgformer/models/ensemble.py): every
convolution is grouped (`groups=K`), so the K members run in one call per layer; member k reads the input columns
[k*d_in, (k+1)*d_in) and writes the output columns [k*d_out, (k+1)*d_out). K=1 is the plain model, with the same
parameters. `MSTCN.stack(members)` builds it from K separate models, weight for weight.

Streaming (`stream_state` / `stream_step`): one TorchScript call per frame (`FusedStep`, every stage and layer of
every member over preallocated circular buffers of each layer's last 2*dilation+1 inputs), so one frame costs the
same whatever the trial's length, and equals the causal offline output.
"""

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from surgformer.errors import ConfigError

REFINES = (None, "softmax")  # what a refinement stage reads: the previous output, or its softmax


class DilatedResidual(nn.Module):
    def __init__(self, dilation: int, width: int, dropout: float, causal: bool, kernel: int = 3, members: int = 1):
        super().__init__()
        self.dilation, self.causal, self.kernel = dilation, causal, kernel
        self.conv = nn.Conv1d(members * width, members * width, kernel, dilation=dilation, groups=members)
        self.mix = nn.Conv1d(members * width, members * width, 1, groups=members)
        self.drop = nn.Dropout(dropout)

    @property
    def reach(self) -> int:
        """Frames of history (causal) or of each side (offline) one layer adds."""
        return (self.kernel - 1) * self.dilation

    def forward(self, x, mask):  # x [B,K*W,T], mask [B,1,T]
        pad = (self.reach, 0) if self.causal else (self.reach // 2, self.reach - self.reach // 2)
        h = self.mix(F.relu(self.conv(F.pad(x, pad))))
        return (x + self.drop(h)) * mask


class Stage(nn.Module):
    def __init__(self, d_in: int, d_out: int, width: int, layers: int, dropout: float, causal: bool,
                 members: int = 1):
        super().__init__()
        K = members
        self.inp = nn.Conv1d(K * d_in, K * width, 1, groups=K)
        self.layers = nn.ModuleList(DilatedResidual(2**i, width, dropout, causal, members=K) for i in range(layers))
        self.out = nn.Conv1d(K * width, K * d_out, 1, groups=K)

    def forward(self, x, mask):  # x [B,K*d_in,T]
        h = self.inp(x) * mask
        for layer in self.layers:
            h = layer(h, mask)
        return self.out(h) * mask


class MSTCN(nn.Module):
    """stages: 1 prediction stage + (stages - 1) refinement stages; layers per stage, width feature maps;
    refine: None (a refinement stage reads the previous output) or "softmax" (its class probabilities)."""

    REGIME, KEYS = "trial", ("causal", "lookahead_s", "stages", "layers", "width", "dropout")

    def __init__(self, d_in: int, d_out: int, refine: str | None = None, stages: int = 4, layers: int = 10,
                 width: int = 64, dropout: float = 0.5, causal: bool = True, members: int = 1):
        super().__init__()
        if stages < 1 or layers < 1 or width < 1:
            raise ConfigError(f"model.stages, model.layers and model.width must be >= 1, got {stages}, {layers}, "
                              f"{width}")
        if refine not in REFINES:
            raise ValueError(f"refine must be one of {list(REFINES)}, got {refine!r}")
        self.args = dict(d_in=d_in, d_out=d_out, refine=refine, stages=stages, layers=layers, width=width,
                         dropout=dropout, causal=causal)
        self.causal, self.refine, self.members, self.d_out = causal, refine, members, d_out
        self.stages = nn.ModuleList(Stage(d_in if s == 0 else d_out, d_out, width, layers, dropout, causal, members)
                                    for s in range(stages))

    @classmethod
    def stack(cls, nets: list["MSTCN"]) -> "MSTCN":
        """K models of the same shape as one network of K members, weight for weight (member k = nets[k])."""
        args = nets[0].args
        if any(n.args != args or n.members != 1 for n in nets):
            raise ValueError("MSTCN.stack needs single models of one configuration")
        out = cls(**args, members=len(nets))
        states = [n.state_dict() for n in nets]
        out.load_state_dict({k: torch.cat([s[k] for s in states]) for k in states[0]})
        return out

    def _refined(self, y):  # [B,K*d_out,T] -> the next stage's input
        if self.refine is None:
            return y
        B, _, T = y.shape
        return y.view(B, self.members, self.d_out, T).softmax(2).view(B, -1, T)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        m = mask[:, None, :].to(x.dtype)
        y = self.stages[0](x.transpose(1, 2) * m, m)
        outs = [y]
        for stage in self.stages[1:]:
            y = stage(self._refined(y) * m, m)
            outs.append(y)
        return [o.transpose(1, 2) for o in outs]

    # -- streaming (causal only): one frame [1,K*d_in] -> [1,K*d_out]
    def stream_state(self) -> list:
        if not self.causal:
            raise ConfigError("streaming needs a causal (online) model: model.causal=true")
        versions = tuple(p._version for p in self.parameters())  # a step built from weights that have changed since
        if getattr(self, "_fused", (None,))[0] != versions:      # is rebuilt (training in between, load_state_dict)
            with warnings.catch_warnings():  # torch.jit.script's deprecation notice: it is what runs the step
                warnings.simplefilter("ignore", DeprecationWarning)
                self._fused = (versions, torch.jit.script(FusedStep(self)))
        step = self._fused[1]
        return [step, step.fresh(), 0]

    def stream_step(self, x: torch.Tensor, state: list) -> torch.Tensor:
        step, buffers, n = state
        state[2] = n + 1
        return step(x, buffers, n)


class FusedStep(nn.Module):
    sizes: list[int]
    slot: list[list[torch.Tensor]]
    taps: list[list[torch.Tensor]]
    """One frame through every stage and layer of an online MS-TCN (all members at once) in TorchScript, over one
    state tensor [K, sum of R, W] that holds every layer's circular buffer of its last R = (kernel-1)*dilation+1
    inputs. Per layer: the input written into its slot, the taps gathered (precomputed indices for each phase), one
    batched matrix product over the members for the dilated convolution, one for the 1x1 mix plus the residual
    (its bias rides on a constant unit the convolution's output carries). The weights are copied at build time."""

    def __init__(self, net: MSTCN):
        super().__init__()
        K, W = net.members, net.args["width"]
        self.K, self.W, self.d_out, self.softmax = K, W, net.d_out, net.refine == "softmax"
        layers = [layer for s in net.stages for layer in s.layers]
        self.per_stage = len(net.stages[0].layers)

        def members(conv, taps: int):  # grouped Conv1d [K*out, in, taps] -> weight [K, taps*in, out], bias [K,1,out]
            w = conv.weight.detach()
            out = w.shape[0] // K
            w = w.view(K, out, w.shape[1], taps).permute(0, 3, 2, 1).reshape(K, taps * w.shape[1], out)
            return w.contiguous(), conv.bias.detach().view(K, 1, out).clone()

        self.inp = [members(s.inp, 1) for s in net.stages]
        self.out = [members(s.out, 1) for s in net.stages]
        self.conv, self.mix = [], []
        for layer in layers:
            w, b = members(layer.conv, layer.kernel)  # one more output, always 1 after the ReLU: the mix's bias
            self.conv.append((F.pad(w, (0, 1)), torch.cat([b, b.new_ones(K, 1, 1)], -1)))
            w, b = members(layer.mix, 1)
            self.mix.append(torch.cat([w, b], 1))  # [K, W+1, W]
        # where each layer's slots lie in the state, and which slots the taps are at each phase p = frame mod R
        sizes = [(layer.kernel - 1) * layer.dilation + 1 for layer in layers]
        slot, taps, off = [], [], 0
        for layer, R in zip(layers, sizes):
            d = layer.dilation
            slot.append([torch.tensor([off + p]) for p in range(R)])
            taps.append([torch.tensor([off + (p - (layer.kernel - 1 - j) * d) % R for j in range(layer.kernel)])
                         for p in range(R)])
            off += R
        self.sizes, self.slot, self.taps = sizes, slot, taps
        self.rows, self.kernel = off, layers[0].kernel

    @torch.jit.export
    def fresh(self) -> torch.Tensor:
        """A new stream's state: zeros (the causal convolution's left padding)."""
        return torch.zeros(self.K, self.rows, self.W)

    def forward(self, x: torch.Tensor, state: torch.Tensor, n: int) -> torch.Tensor:
        """x [1,d_in] (every member reads it) or [1,K*d_in] (member k its own columns) -> [1,K*d_out]; `state`
        is updated in place; n: the frames streamed before this one."""
        K, d_in = self.K, self.inp[0][0].shape[1]
        y = x.expand(K, d_in).unsqueeze(1) if x.shape[-1] == d_in else x.view(K, 1, d_in)
        i = 0
        for s in range(len(self.inp)):
            if s > 0 and self.softmax:
                y = torch.softmax(y, -1)
            h = torch.baddbmm(self.inp[s][1], y, self.inp[s][0])  # [K,1,W]
            for _ in range(self.per_stage):
                p = n % self.sizes[i]
                state.index_copy_(1, self.slot[i][p], h)
                taps = state.index_select(1, self.taps[i][p]).view(K, 1, self.kernel * self.W)  # oldest first
                c = torch.baddbmm(self.conv[i][1], taps, self.conv[i][0]).relu_()  # [K,1,W+1]
                h = torch.baddbmm(h, c, self.mix[i])
                i += 1
            y = torch.baddbmm(self.out[s][1], h, self.out[s][0])  # [K,1,d_out]
        return y.reshape(1, K * self.d_out)


class PureStep(nn.Module):
    """FusedStep as a pure function for graph export (ONNX): (x, n, one buffer [R,K,W] per layer) -> (y, the
    updated buffers); the frame count n is a tensor, so the phase and the taps are computed in the graph (the
    buffers' first axis is the slot, so a write is one row scattered, a read rows gathered, no transpose)."""

    def __init__(self, fused: FusedStep):
        super().__init__()
        self.f = f = fused

        def two_d(w, b):  # one member: plain 2-D products (one Gemm node each, no batch axis to gather)
            return (w[0], b[0, 0]) if f.K == 1 else (w, b)

        self.inp, self.out = [two_d(*wb) for wb in f.inp], [two_d(*wb) for wb in f.out]
        self.conv = [two_d(*wb) for wb in f.conv]
        self.mix = [two_d(w, w[:, :1, :1])[0] for w in f.mix]

    def forward(self, x: torch.Tensor, n: torch.Tensor, states: list[torch.Tensor]):
        f, K = self.f, self.f.K

        def linear(x, w, b):  # K == 1: x [1,in] -> [1,out]; else x [K,1,in] -> [K,1,out]
            return torch.addmm(b, x, w) if K == 1 else torch.baddbmm(b, x, w)

        y = x if K == 1 else x.expand(K, x.shape[-1]).unsqueeze(1)
        out, i = [], 0
        for s in range(len(self.inp)):
            if s > 0 and f.softmax:
                y = torch.softmax(y, -1)
            h = linear(y, *self.inp[s])  # [1,W] or [K,1,W]
            for _ in range(f.per_stage):
                R = f.sizes[i]
                d = (R - 1) // (f.kernel - 1)
                p = torch.remainder(n, R)
                buf = states[i].index_copy(0, p, h.view(1, K, -1) if K == 1 else h.transpose(0, 1))
                taps = buf.index_select(0, torch.remainder(p - torch.arange(f.kernel - 1, -1, -1) * d, R))
                taps = taps.reshape(1, -1) if K == 1 else taps.transpose(0, 1).reshape(K, 1, -1)  # oldest first
                c = linear(taps, *self.conv[i]).relu()
                h = linear(c, self.mix[i], h)  # the mix's bias rides on c's constant unit; plus the residual
                out.append(buf)
                i += 1
            y = linear(h, *self.out[s])
        return y.reshape(1, K * f.d_out), out

    def fresh(self) -> list[torch.Tensor]:
        return [torch.zeros(R, self.f.K, self.f.W) for R in self.f.sizes]
