"""Each task's default gives the very figures it gave before a change that is not meant to move them: tiny
synthetic runs against tests/golden/metrics.json (made by tests/golden/make.py, which says when to remake it)."""

import json
from pathlib import Path

import pytest

from tests.golden.make import run

GOLDEN = json.loads((Path(__file__).parent / "golden" / "metrics.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["recog", "pred", "traj"])
def test_each_tasks_default_gives_its_recorded_figures(tmp_path, name):
    assert run(name, tmp_path) == GOLDEN[name]


RETIRED = {"task.options.remaining_weight", "task.options.mode_loss", "model.dual_dilated"}


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


@pytest.mark.parametrize("task", ["gesture_recog", "gesture_pred", "traj_pred"])
def test_each_tasks_config_is_the_one_before_but_for_the_retired_options(task):
    """tests/golden/config_<task>.yaml: `python train.py --cfg job task=<task>` before the options became
    dataclasses. Since, the retired options are gone, the one test-time option the module kept as a hidden
    attribute (correction_scale) is a field, and the forecasts start from their baselines and calibrate themselves
    (baseline_prior, calibrate; the test-time options start neutral: no margin, temperature 1, grammar_weight 0
    as the prior holds the grammar); every other key and value is the same."""
    import yaml
    from omegaconf import OmegaConf

    from tests.conftest import compose_cfg

    before = _flat(yaml.safe_load((Path(__file__).parent / "golden" / f"config_{task}.yaml").read_text()))
    now = _flat(OmegaConf.to_container(compose_cfg(f"task={task}")))
    assert set(before) - set(now) <= RETIRED and set(before) & RETIRED == set(before) - set(now)
    assert set(now) - set(before) <= {"task.options.correction_scale", "callbacks.epoch_log.monitor",
                                      "task.options.calibrate", "task.options.baseline_prior", "cv.by",
                                      "data.bodies", "data.track"}
    changed = {"task.options.grammar_weight": 0.0, "task.options.switch_margin": 0.0,
               "task.options.change_temperature": 1.0} if task == "gesture_pred" else {}
    changed["task.d_enc"] = now["task.d_enc"]  # the input width now reads the whole data config (its layout)
    assert {k: changed.get(k, v) for k, v in before.items() if k in now} == {
        k: v for k, v in now.items() if k in before}
