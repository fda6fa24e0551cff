"""The published numbers this project compares with, in one place: Shi, Zheng & Fey (IROS 2022), JIGSAWS
Suturing, LOUO, and the peers that paper and the kinematics-only literature report. Every figure is a Suturing
LOUO mean: beside results on another task it is labelled as such."""

from surgformer.files import CONF
from surgformer.metrics import AXES

# the paper's Transformer, (task, arm) -> {metric: value}
TRAJECTORY = {"rmse": [3.15, 3.03, 3.30, 2.93, 3.93, 4.21, 4.22, 4.92],
              "mae": [2.86, 2.85, 3.00, 2.71, 3.60, 3.88, 3.84, 4.44]}
TRANSFORMER = {
    ("gesture_recog", "mtm"): {"test/acc": 0.893}, ("gesture_recog", "psm"): {"test/acc": 0.892},
    ("gesture_pred", "mtm"): {"test/acc": 0.846}, ("gesture_pred", "psm"): {"test/acc": 0.840},
    ("traj_pred", "psm"): {f"test/{m}_{a}": v for m, vals in TRAJECTORY.items() for a, v in zip(AXES, vals)},
}
# peers, as (name, data sources, accuracy %): the paper's tables and the kinematics-only literature
PEERS = {
    "recog": [("Fusion-KVE (Qin et al. 2020)", "PSMs+Video", 86.3),
              ("Forward LSTM (DiPietro et al. 2016; online)", "PSMs", 80.5),
              ("Bidir. LSTM (DiPietro et al. 2016; offline)", "PSMs", 83.3)],
    "pred": [("daVinciNet (Qin et al. 2020)", "PSMs+Video", 84.3)],
}
DAVINCINET_TRAJECTORY = {"rmse": [2.81, 2.42, 3.28, 4.16, 3.80, 4.26, 4.75, 5.92],
                         "mae": [2.19, 1.95, 2.86, 3.70, 3.42, 3.91, 4.31, 5.34]}


def paper_figures(task: str, arm: str) -> dict[str, float]:
    return TRANSFORMER.get((task, arm), {})


# each task's paper row (conf/experiment/paper_<row>.yaml holds its settings: read them, never restate them)
PAPER_ROWS = {"gesture_recog": "recog_psm", "gesture_pred": "pred_psm", "traj_pred": "traj_psm"}


def paper_setting(task: str) -> dict:
    """The paper's rate and window-Transformer sizes for a task: {"hz": ..., "model": {N, h_enc, h_dec}}, from its
    experiment config and the model option it chooses."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(CONF / "experiment" / f"paper_{PAPER_ROWS[task]}.yaml")
    model = next(d["override /model"] for d in cfg.defaults if "override /model" in d)  # transformer_<row>
    sizes = OmegaConf.load(CONF / "model" / f"{model}.yaml")
    return {"hz": int(cfg.data.hz), "model": {k: int(sizes[k]) for k in ("N", "h_enc", "h_dec")}}


def paper_hz(task: str) -> int:
    return paper_setting(task)["hz"]
