"""Each task's options are one dataclass: every option has its one definition (type, default, range or values,
meaning), the composed config holds exactly those keys at those defaults, a misspelt, mistyped, NaN or infinite
value exits 2 naming the key, and no task or regime constructor takes loose keywords."""

import inspect
import math

import pytest

from surgformer.config import check_types, task_options
from surgformer.errors import ConfigError
from surgformer.regimes import MODULES
from surgformer.tasks import TASKS, TaskModule
from tests.conftest import compose_cfg, run_python


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_option_has_one_definition_and_the_config_composes_it(task):
    options = TASKS[task].OPTIONS
    assert options.TASK == task
    for name, (kind, meta) in options.fields().items():
        assert kind in (bool, int, float, str), name
        assert len(meta["meaning"]) > 20, f"{name}: say what it does"
        default = getattr(options(), name)
        assert type(default) is kind, name
        if kind is str:
            assert meta["choices"] and default in meta["choices"], name
        if kind in (int, float):
            assert meta["lo"] is not None or meta["above"] is not None, f"{name} has no lower end"
    cfg = compose_cfg(f"task={task}")
    assert dict(cfg.task.options) == options().as_dict()  # conf/ holds no copy of a default
    assert task_options(cfg) == options()


def _bad_values(kind, meta):
    """Values of the wrong type, NaN, an unwanted infinity, one below the range: as a command line gives them."""
    out = ["abc", [1]] if kind is not str else [123, "not_a_value"]
    if kind is bool:
        out += [1, "yes"]
    if kind in (int, float):
        out += [math.nan, True] + ([] if meta["inf"] else [math.inf])
        if meta["lo"] is not None:
            out.append(meta["lo"] - 1)
    if kind is int:
        out.append(1.5)
    return out


@pytest.mark.parametrize("task", sorted(TASKS))
def test_a_wrong_value_of_any_option_is_refused_naming_it(task):
    cfg = compose_cfg(f"task={task}")
    for name, (kind, meta) in TASKS[task].OPTIONS.fields().items():
        for bad in _bad_values(kind, meta):
            trial = cfg.copy()
            trial.task.options[name] = bad
            with pytest.raises(ConfigError, match=rf"task\.options\.{name}"):
                check_types(trial)


def test_a_misspelt_option_exits_2_naming_it(tmp_path):
    r = run_python(["train.py", "task=gesture_pred", "+task.options.swich_margin=0.5",
                    f"hydra.run.dir={tmp_path}"])
    assert r.returncode == 2 and "task.options.swich_margin is not an option of gesture_pred" in r.stderr
    r = run_python(["train.py", "task=gesture_pred", "task.options.switch_margin=nan", f"hydra.run.dir={tmp_path}"])
    assert r.returncode == 2 and "task.options.switch_margin must be a finite number" in r.stderr


def test_test_time_options_are_the_marked_fields_and_are_checked_like_the_config():
    from surgformer.regimes import make_module

    m = make_module("gesture_pred", model={"name": "mstcn", "stages": 1, "layers": 2, "width": 8}, hz=10)
    assert set(m.OPTIONS.test_time()) == {"switch_margin", "change_temperature", "pace_prior_s", "grammar_weight",
                                          "correction_scale"}
    m.set_test_option("pace_prior_s", "inf")  # infinity is this option's "no stretch"
    assert math.isinf(m.options.pace_prior_s) and m.hparams["options"]["pace_prior_s"] == math.inf
    for key, bad, message in (("switch_margin", "1", r"in \[0, 1\)"), ("grammar_weight", "nan", "finite"),
                              ("next_weight", "0.5", "does not change at test time")):
        with pytest.raises(ConfigError, match=message):
            m.set_test_option(key, bad)


def test_no_task_or_regime_constructor_takes_loose_keywords():
    classes = {TaskModule, *TASKS.values(), *(c for regime in MODULES.values() for c in regime.values())}
    for cls in classes:
        for klass in cls.__mro__:
            if "__init__" in vars(klass) and issubclass(klass, TaskModule):
                kinds = [p.kind for p in inspect.signature(klass.__init__).parameters.values()]
                assert inspect.Parameter.VAR_KEYWORD not in kinds, f"{klass.__name__}.__init__ takes **kw"
