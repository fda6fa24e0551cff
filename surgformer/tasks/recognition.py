"""Gesture recognition: the current gesture of every frame, from the kinematics."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics.classification import MulticlassAccuracy

from surgformer import segmental
from surgformer.models import ConfigError, Transformer
from surgformer.tasks.base import ce_sum
from surgformer.tasks.gestures import GestureTask, class_probabilities, hold, window_accuracy

FILTERS = ("none", "hmm")
UNSEEN = -30.0  # log-prior below which a gesture counts as never seen in training


class GestureRecognition(GestureTask):
    """Window models: K[t+1..t+T] -> G[t+1..t+T]. The paper's decoder: teacher forcing in training (decoder
    input G[t..t+T-1]); at test the first decoder input is a start vector and each prediction is fed back
    (autoregressive, cached keys/values). Beyond the paper (task.options): scheduled sampling in training, beam
    search at test, and a parallel decoder (no label input, one pass); LSTM/BiLSTM/TCN models tag each frame
    from the kinematics.
    Whole-trial models (MS-TCN, long-context Transformer, trial LSTM): one label per frame from the trial so far
    (online) or the whole trial (offline); cross-entropy plus MS-TCN's truncated smoothing loss
    (task.options.smoothing). Their outputs are held to 30 Hz and scored on the window models' windows.
    The keyword defaults are the paper's recipe (autoregressive, random start, greedy); conf/task/gesture_recog.yaml
    sets the recommended model, +experiment=paper_recog_* the paper's."""

    NAME = "gesture_recog"
    ALIGNED = True
    ONLINE_ONLY = False
    PAST = 1
    REFINE = staticmethod(class_probabilities)
    REFIT_STATE = ("log_trans", "log_prior")

    def __init__(self, start: str = "random", decoder: str = "autoregressive", scheduled_sampling: float = 0.0,
                 beam: int = 1, smoothing: float = 0.15, filter: str = "none", filter_weight: float = 0.5, **kw):
        super().__init__(start=start, decoder=decoder, scheduled_sampling=scheduled_sampling, beam=beam,
                         smoothing=smoothing, filter=filter, filter_weight=filter_weight, **kw)
        self.filter_weight = float(filter_weight)
        if filter not in FILTERS:
            raise ConfigError(f"task.options.filter must be one of {FILTERS}, got {filter!r}")
        if filter != "none" and not self.whole_trial:
            raise ConfigError("task.options.filter=hmm acts on whole-trial recognisers (model=mstcn, ...)")
        self.filter = filter
        # the training users' gesture transitions at the model's rate (log), for filter=hmm
        self.register_buffer("log_trans", torch.zeros(self.n_classes, self.n_classes))
        self.register_buffer("log_prior", torch.zeros(self.n_classes))
        if decoder not in ("autoregressive", "parallel"):
            raise ConfigError(f"task.options.decoder must be autoregressive or parallel, got {decoder!r}")
        if start not in ("random", "zeros", "learned"):
            raise ConfigError(f"task.options.start must be random, zeros or learned, got {start!r}")
        if not 0.0 <= scheduled_sampling <= 1.0 or int(beam) < 1:
            raise ConfigError(f"task.options.scheduled_sampling must be in [0, 1] and beam >= 1, got "
                              f"{scheduled_sampling}, {beam}")
        if not self.autoregressive and scheduled_sampling > 0:
            raise ConfigError("scheduled sampling needs the autoregressive Transformer decoder")
        if self.autoregressive and not self.net.causal:
            raise ConfigError("gesture_recog needs model.causal=true: without the look-ahead mask teacher "
                              "forcing shows the decoder the very labels it must output")
        # beam search applies where labels are fed back: the parallel decoder and the taggers decode in one pass
        self.start, self.p_sample, self.smoothing = start, float(scheduled_sampling), float(smoothing)
        self.beam = int(beam) if self.autoregressive else 1
        self.start_vec = nn.Parameter(torch.zeros(self.n_classes), requires_grad=start == "learned")

    @property
    def TEST_TIME(self) -> dict:  # noqa: N802 - the options that act only when decoding (surgformer.evaluate)
        return {"filter": str, "filter_weight": float} if self.whole_trial else {"beam": int, "start": str}

    def set_test_option(self, key: str, value: str) -> None:
        value = self.TEST_TIME[key](value)
        if key == "filter" and value not in FILTERS:
            raise ConfigError(f"filter must be one of {FILTERS}, got {value!r}")
        if key == "start" and value not in ("random", "zeros"):
            raise ConfigError("start=learned needs training (the start vector is a trained parameter)")
        if key == "beam" and (value < 1 or not self.autoregressive):
            raise ConfigError("beam needs an autoregressive Transformer and a width >= 1")
        setattr(self, key, value)
        self.hparams[key] = value

    @property
    def autoregressive(self) -> bool:
        return isinstance(self.net, Transformer) and self.hparams.get("decoder", "autoregressive") == "autoregressive"

    @classmethod
    def window(cls, hz, t_obs, t_pred):
        from surgformer.data.windows import WindowSpec, samples

        return WindowSpec(cls.PAST, samples(t_obs, hz), 0)

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def trial_dims(self):
        return self.n_feat, self.n_classes

    def make_metrics(self):
        extra = {"acc_teacher_forced": MulticlassAccuracy(self.n_classes, average="micro")} if self.autoregressive \
            else {}
        return {**super().make_metrics(), **extra}

    def fit_to(self, dm):
        super().fit_to(dm)
        if not self.whole_trial:
            return
        C, counts = self.n_classes, np.ones((self.n_classes, self.n_classes))  # add-one: no transition impossible
        prior = np.zeros(C)
        for i in dm.trial_split.train:
            y = dm.seqs.labels[dm.seqs.offsets[i]: dm.seqs.offsets[i + 1]]
            np.add.at(counts, (y[:-1], y[1:]), 1)
            prior += np.bincount(y, minlength=C)
        self.log_trans.copy_(torch.from_numpy(np.log(counts / counts.sum(1, keepdims=True))))
        with np.errstate(divide="ignore"):  # log 0: a gesture no training user performed
            self.log_prior.copy_(torch.from_numpy(np.log(prior / prior.sum())))

    def hmm(self, logp: torch.Tensor, state: dict | None = None) -> torch.Tensor:
        """filter=hmm on frame log-posteriors [T,C] of one trial: a hidden Markov model whose emissions are the
        network's posteriors over the gestures the training users performed (a gesture never seen in training
        is never output) and whose transitions are the training users' at the model's rate, weighted by
        task.options.filter_weight (0: no memory; 1: the full transition model). Online (causal): forward
        filtering, each frame from frames up to it (`state` carries the last frame's belief when streaming);
        offline: the Viterbi path, as one-hot log-probabilities."""
        emit = logp.masked_fill(self.log_prior < UNSEEN, float("-inf"))
        trans = self.filter_weight * self.log_trans
        if not self.net.causal:
            back, score = [], emit[0] - torch.logsumexp(emit[0], -1)
            for t in range(1, len(emit)):
                cand = score[:, None] + trans  # [from, to]
                score, arg = cand.max(0)
                score = score + emit[t]
                back.append(arg)
            path = [int(score.argmax())]
            for arg in reversed(back):
                path.append(int(arg[path[-1]]))
            idx = torch.tensor(path[::-1])
            return torch.full_like(logp, float("-inf")).scatter_(-1, idx[:, None], 0.0)
        out, alpha = [], None if state is None else state.get("alpha")
        for t in range(len(emit)):
            a = emit[t] if alpha is None else torch.logsumexp(alpha[:, None] + trans, 0) + emit[t]
            alpha = a - torch.logsumexp(a, -1)
            out.append(alpha)
        if state is not None:
            state["alpha"] = alpha
        return torch.stack(out)

    def headline(self):
        tf = ["test/acc_teacher_forced"] if self.autoregressive else []
        return ["test/acc", *tf, "baseline/previous_frame_teacher_forced/acc", "baseline/majority/acc",
                *self.segmental_headline()]

    # -- window models
    def teacher_input(self, batch):
        return self.onehot(torch.cat([batch["g_prev"][:, None], batch["g_obs"][:, :-1]], 1))

    def parallel_logits(self, k: torch.Tensor) -> torch.Tensor:
        """One pass without label input: the decoder sees only its positional encodings (LSTM/TCN: ignored)."""
        return self.net(k, k.new_zeros(*k.shape[:2], self.n_classes))

    def sampling_prob(self) -> float:
        """Scheduled sampling (Bengio et al. 2015): the chance that a decoder input is the model's own label,
        rising linearly from 0 to task.options.scheduled_sampling over training."""
        if self.p_sample == 0.0 or self._trainer is None:
            return self.p_sample
        return self.p_sample * min(1.0, self.trainer.global_step / max(1, self.trainer.estimated_stepping_batches))

    def loss(self, batch):
        if self.whole_trial:
            return self.trial_loss(batch)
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

    def start_vector(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.start == "random":  # the paper's R
            return torch.rand(batch_size, self.n_classes, generator=generator).to(self.start_vec.device)
        return self.start_vec.expand(batch_size, -1)

    @torch.inference_mode()  # cheaper per op than no_grad: ~20% of the cached decoding time at batch 64
    def decode(self, k: torch.Tensor, start: torch.Tensor, use_cache: bool = True) -> torch.Tensor:
        """Greedy autoregressive decoding; logits [B,T,16]. use_cache=False recomputes every prefix."""
        memory = self.net.encode(k)
        logits, x = [], start[:, None]
        if not use_cache:
            for _ in range(k.shape[1]):
                logits.append(self.net.decode(x, memory)[:, -1])
                x = torch.cat([x, self.onehot(logits[-1].argmax(-1))[:, None]], 1)
        else:
            cache, x = self.net.new_cache(), start
            for j in range(k.shape[1]):
                logits.append(self.net.decode_step(x, memory, j, cache))
                x = self.onehot(logits[-1].argmax(-1))
        return torch.stack(logits, 1)

    @torch.inference_mode()
    def beam_decode(self, k: torch.Tensor, start: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Beam search for the label sequence of highest total log-probability. Returns labels [B,T] and the
        distributions [B,T,16] the model gave at each step of the chosen sequence."""
        B, T, C = k.shape[0], k.shape[1], self.n_classes
        memory = self.net.encode(k).repeat_interleave(width, 0)
        cache, x = self.net.new_cache(), start.repeat_interleave(width, 0)
        score = torch.full((B, width), float("-inf"), device=k.device)
        score[:, 0] = 0.0  # one live hypothesis at the start
        labels = torch.zeros(B, width, 0, dtype=torch.long, device=k.device)
        dists = torch.zeros(B, width, 0, C, device=k.device)
        rows = torch.arange(B, device=k.device)[:, None] * width
        for j in range(T):
            logp = self.net.decode_step(x, memory, j, cache).log_softmax(-1).view(B, width, C)
            score, idx = (score[..., None] + logp).view(B, -1).topk(width, -1)
            parent, token = idx // C, idx % C
            self.net.reorder_cache(cache, (rows + parent).view(-1))
            labels = torch.cat([labels.gather(1, parent[..., None].expand_as(labels)), token[..., None]], 2)
            step = logp.gather(1, parent[..., None].expand(-1, -1, C)).exp()
            dists = torch.cat([dists.gather(1, parent[..., None, None].expand_as(dists)), step[:, :, None]], 2)
            x = self.onehot(token.view(-1))
        return labels[:, 0], dists[:, 0]  # topk is sorted: hypothesis 0 is the best

    def predict(self, k: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-to-end labels [B,T] and probabilities [B,T,16], with the configured decoder."""
        if not self.autoregressive:
            logits = self.parallel_logits(k)
        elif self.beam > 1:
            return self.beam_decode(k, start, self.beam)
        else:
            logits = self.decode(k, start)
        return logits.argmax(-1), logits.softmax(-1)

    def evaluate(self, batch, stage, batch_idx):
        if self.whole_trial:
            return self.trial_evaluate(batch, stage)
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

    # -- whole-trial models
    def trial_loss(self, batch, outputs=None):
        """Cross-entropy over real frames plus MS-TCN's truncated smoothing loss (tau 4), every stage."""
        g, mask = batch["g"], batch["mask"]
        outputs = outputs if outputs is not None else self.net(batch["k"], mask)
        total = 0.0
        pairs = mask[:, 1:] & mask[:, :-1]
        for y in outputs:
            total = total + F.cross_entropy(y[mask], g[mask])
            if self.smoothing:
                lp = y.log_softmax(-1)
                d = (lp[:, 1:] - lp[:, :-1].detach()).pow(2).clamp(max=16.0).mean(-1)
                total = total + self.smoothing * d[pairs].mean()
        return total

    def trial_evaluate(self, batch, stage):
        outputs = self.net(batch["k"], batch["mask"])
        probs = outputs[-1].softmax(-1)
        if self.filter == "hmm":
            probs = probs.clone()
            for j, n in enumerate(batch["length"].tolist()):
                probs[j, :n] = self.hmm(outputs[-1][j, :n].log_softmax(-1)).exp()
        m, step = self.metrics[stage], self.rate_step
        for j, (n, true30) in enumerate(zip(batch["length"].tolist(), batch["g30"])):
            labels = hold(probs[j, :n].argmax(-1).cpu().numpy(), step, len(true30))
            correct = labels == true30
            acc, windows = window_accuracy(correct, self.PAST, self.spec.obs * step)  # the 30 Hz windows
            if windows:
                m["acc"].update(torch.tensor(acc), windows)
            m["frame_acc"].update(torch.tensor(correct.mean()), len(correct))
        self.keep_trials(stage, batch, probs=probs)
        return self.trial_loss(batch, outputs)

    def online_labels(self, dm) -> dict[int, np.ndarray]:
        """Each test trial's labels as known live (frame f from frames up to f), at the model's rate,
        segmental.NONE where there is none yet: what the cascade feeds the next stage."""
        o = self.test_outputs()
        if self.whole_trial:
            if not self.net.causal:
                raise ConfigError("the cascade needs an online recogniser (model.causal=true)")
            return {t: v["probs"].argmax(-1) for t, v in o.items()}
        steps = np.arange(o["probs"].shape[1])
        out = {}
        for t in np.unique(o["trial"]):
            sel = o["trial"] == t
            n = int(dm.seqs.offsets[t + 1] - dm.seqs.offsets[t])
            out[int(t)] = segmental.frame_labels(o["t"][sel][:, None] + steps, o["probs"][sel], n)[0]
        return out

    def trial_labels(self, dm):
        if not self.whole_trial:
            return self.window_trial_labels(dm)
        mode = "online" if self.net.causal else "offline"
        out = {}
        for t, v in sorted(self.test_outputs().items()):
            true = dm.data.trials[t].labels
            labels = hold(v["probs"].argmax(-1), self.rate_step, len(true))
            metrics = {f"{mode}/{k}": val for k, val in segmental.trial_metrics(labels, true).items()}
            out[dm.seqs.names[t]] = {mode: labels, "ground truth": true, "metrics": metrics, "hz": 30}
        return out

    def timeline_title(self) -> str:
        if self.whole_trial:
            return "recognition, " + ("online (frames up to each one)" if self.net.causal else "offline (whole trial)")
        return "recognition, online (window ending at each frame) and offline (windows averaged)"

    def baselines(self, dm):
        """Majority class of the training frames and the previous frame's true label (what the teacher-forced
        decoder is shown: it bounds teacher-forced accuracy, not end-to-end accuracy), on the test windows
        (whole-trial models: the 30 Hz windows their outputs are scored on)."""
        if self.whole_trial:
            majority = np.bincount(np.concatenate([dm.data.trials[i].labels for i in dm.trial_split.train]),
                                   minlength=self.n_classes).argmax()
            hits = {"majority": [], "previous_frame_teacher_forced": []}
            for i in dm.trial_split.test:
                y = dm.data.trials[i].labels
                for name, guess in (("majority", np.full_like(y, majority)), ("previous_frame_teacher_forced",
                                                                              np.r_[y[:1], y[:-1]])):
                    hits[name].append(window_accuracy(guess == y, self.PAST, self.spec.obs * self.rate_step))
            return {f"baseline/{k}/acc": float(sum(a * n for a, n in v) / max(1, sum(n for _, n in v)))
                    for k, v in hits.items()}
        labels = dm.seqs.labels
        s, starts = dm.spec, dm.split.test
        obs = starts[:, None] + s.past + np.arange(s.obs)
        target = labels[obs]
        return {"baseline/majority/acc": float((target == self.majority(dm)).mean()),
                "baseline/previous_frame_teacher_forced/acc": float((labels[obs - 1] == target).mean())}

    # -- export and streaming
    def export_inputs(self, batch=2):
        k = torch.randn(batch, self.spec.obs, self.n_feat)
        if self.whole_trial:
            return k, torch.ones(batch, self.spec.obs, dtype=torch.bool)
        return k, torch.rand(batch, self.n_classes)

    def export_forward(self, k, second):
        """Window models: (k [B,T,F], start [B,16]) -> logits [B,T,16], greedy (beam search is for offline
        evaluation). Whole-trial models: (k [B,T,F], mask [B,T]) -> logits [B,T,16]."""
        if self.whole_trial:
            return self.net(k, second)[-1]
        return self.decode(k, second) if self.autoregressive else self.parallel_logits(k)

    def stream_window(self, net, k, context):
        probs = net(k, context["start"])[0, -1].softmax(-1)
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        return k[None]

    def stream_output(self, y, state):
        probs = y[0].softmax(-1)
        if self.filter == "hmm":
            probs = self.hmm(y[:1].log_softmax(-1), state)[0].exp()
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}

    def describe(self, out: dict) -> str:
        return f"G{out['gesture']} p={out['probs'].max():.2f}"
