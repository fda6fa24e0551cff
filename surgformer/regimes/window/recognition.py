"""Gesture recognition with a window model: the paper's decoder (teacher forcing, autoregressive decoding), beam
search, scheduled sampling, the parallel decoder, export and the stream step (the task's own parts:
surgformer/tasks/recognition.py)."""

from __future__ import annotations

import numpy as np
import torch
from torchmetrics.classification import MulticlassAccuracy

from surgformer import segmental
from surgformer.errors import ConfigError
from surgformer.models import Transformer
from surgformer.regimes.window import WindowRegime, gesture_metrics
from surgformer.tasks.base import ce_sum
from surgformer.tasks.recognition import GestureRecognition


class WindowRecognition(WindowRegime, GestureRecognition):
    """The paper's decoder: teacher forcing in training (decoder input G[t..t+T-1]); at test the first decoder
    input is a start vector and each prediction is fed back (autoregressive, cached keys/values). Beyond the
    paper: scheduled sampling in training, beam search at test, and a parallel decoder (no label input, one
    pass); LSTM/BiLSTM/TCN models tag each frame from the kinematics."""

    ALIGNED = True

    def init_task(self):
        super().init_task()
        o = self.options
        if o.filter != "none":
            raise ConfigError("task.options.filter=hmm acts on whole-trial recognisers (model=mstcn, ...)")
        if not self.autoregressive and o.scheduled_sampling > 0:
            raise ConfigError("scheduled sampling needs the autoregressive Transformer decoder")
        if self.autoregressive and not self.net.causal:
            raise ConfigError("gesture_recog needs model.causal=true: without the look-ahead mask teacher "
                              "forcing shows the decoder the very labels it must output")
        self.start_vec = torch.nn.Parameter(torch.zeros(self.n_classes), requires_grad=o.start == "learned")

    @property
    def autoregressive(self) -> bool:
        return isinstance(self.net, Transformer) and self.options.decoder == "autoregressive"

    @property
    def beam(self) -> int:
        """Beam search applies where labels are fed back: the parallel decoder and the taggers decode in one pass."""
        return self.options.beam if self.autoregressive else 1

    @classmethod
    def dims(cls, shape):
        return shape.n_feat, shape.n_classes, shape.n_classes

    def make_metrics(self):
        extra = {"acc_teacher_forced": MulticlassAccuracy(self.n_classes, average="micro")} if self.autoregressive \
            else {}
        return {**gesture_metrics(self.n_classes), **extra}

    def teacher_input(self, batch):
        return self.onehot(torch.cat([batch["g_prev"][:, None], batch["g_obs"][:, :-1]], 1))

    def parallel_logits(self, k: torch.Tensor) -> torch.Tensor:
        """One pass without label input: the decoder sees only its positional encodings (LSTM/TCN: ignored)."""
        return self.restrict(self.net(k, k.new_zeros(*k.shape[:2], self.n_classes)))

    def sampling_prob(self) -> float:
        """Scheduled sampling (Bengio et al. 2015): the chance that a decoder input is the model's own label,
        rising linearly from 0 to task.options.scheduled_sampling over training."""
        p = self.options.scheduled_sampling
        if p == 0.0 or self._trainer is None:
            return p
        return p * min(1.0, self.trainer.global_step / max(1, self.trainer.estimated_stepping_batches))

    def start_vector(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.options.start == "random":  # the paper's R
            return torch.rand(batch_size, self.n_classes, generator=generator).to(self.start_vec.device)
        return self.start_vec.expand(batch_size, -1)

    def loss(self, batch):
        k, y = batch["k"], batch["g_obs"]
        if not self.autoregressive:
            return ce_sum(self.parallel_logits(k), y)
        tgt, p = self.teacher_input(batch), self.sampling_prob()
        if p > 0:  # two-pass scheduled sampling for Transformers (Mihaylova & Martins 2019)
            with torch.no_grad():
                own = self.onehot(self.net(k, tgt).argmax(-1)[:, :-1])
            own = torch.cat([self.start_vector(len(y))[:, None], own], 1)  # at test step 0 gets the start vector
            tgt = torch.where(torch.rand(*y.shape, 1, device=k.device) < p, own, tgt)
        return ce_sum(self.net(k, tgt), y)

    def predict(self, k: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-to-end labels [B,T] and probabilities [B,T,16], with the configured decoder."""
        if not self.autoregressive:
            logits = self.parallel_logits(k)
        elif self.beam > 1:
            return self.net.beam_search(k, start, self.beam, bias=self.class_bias)
        else:
            logits = self.net.generate(k, start, bias=self.class_bias)
        return logits.argmax(-1), logits.softmax(-1)

    def evaluate(self, batch, stage, batch_idx):
        k, y, m = batch["k"], batch["g_obs"], self.metrics[stage]
        if self.autoregressive:
            labels, probs = self.predict(k, self.start_vector(len(y), torch.Generator().manual_seed(batch_idx)))
            tf = self.net(k, self.teacher_input(batch))
            m["acc_teacher_forced"].update(tf.argmax(-1).flatten(), y.flatten())
            loss = ce_sum(tf, y)
        else:
            logits = self.parallel_logits(k)
            labels, probs, loss = logits.argmax(-1), logits.softmax(-1), ce_sum(logits, y)
        m["acc"].update(labels.flatten(), y.flatten())
        self.keep(stage, batch, pred=labels[:, -1], true=y[:, -1], probs=probs)
        return loss

    def baselines(self, dm):
        """Majority class of the training frames and the previous frame's true label (what the teacher-forced
        decoder is shown: it bounds teacher-forced accuracy, not end-to-end accuracy), on the test windows."""
        labels = dm.seqs.labels
        s, starts = dm.spec, dm.split.test
        obs = starts[:, None] + s.past + np.arange(s.obs)
        target = labels[obs]
        return {"baseline/majority/acc": float((target == self.majority(dm)).mean()),
                "baseline/previous_frame_teacher_forced/acc": float((labels[obs - 1] == target).mean())}

    def online_labels(self, dm) -> dict[int, np.ndarray]:
        """Each test trial's labels as known live (frame f from the window ending at f), at the model's rate,
        segmental.NONE where there is none yet: what the cascade feeds the next stage."""
        o = self.test_outputs()
        steps = np.arange(o["probs"].shape[1])
        out = {}
        for t in np.unique(o["trial"]):
            sel = o["trial"] == t
            n = dm.seqs.length(t)
            out[int(t)] = segmental.frame_labels(o["t"][sel][:, None] + steps, o["probs"][sel], n)[0]
        return out

    def timeline_title(self) -> str:
        return "recognition, online (window ending at each frame) and offline (windows averaged)"

    @torch.no_grad()
    def frame_posteriors(self, kin: np.ndarray, batch: int = 256) -> np.ndarray:
        """A recording's raw 30 Hz kinematics [n,76] -> posteriors [n,16] at 30 Hz: each frame's from the window
        ending there (online), held between samples; NaN before the first full window."""
        step, T = self.rate_step, self.spec.obs
        k, _ = self.normalise_frame(torch.from_numpy(np.asarray(kin[::step], dtype=np.float32)))
        out = np.full((len(k), self.n_classes), np.nan, dtype=np.float32)
        if len(k) >= T:
            windows = k.unfold(0, T, 1).transpose(1, 2)  # [W,T,F], window w ends at sample w + T - 1
            start = self.start_vector(1, torch.Generator().manual_seed(0))
            probs = [self.predict(w, start.expand(len(w), -1))[1][:, -1] for w in windows.split(batch)]
            out[T - 1:] = torch.cat(probs).numpy()
        return np.repeat(out, step, 0)[: len(kin)]

    def export_inputs(self, batch=2):
        return torch.randn(batch, self.spec.obs, self.n_feat), torch.rand(batch, self.n_classes)

    def export_forward(self, k, start):
        """(k [B,T,F], start [B,16]) -> logits [B,T,16], greedy (beam search is for offline evaluation)."""
        return self.net.generate(k, start, bias=self.class_bias) if self.autoregressive else self.parallel_logits(k)

    def stream_window(self, net, k, context):
        probs = net(k, context["start"])[0, -1].softmax(-1)
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}
