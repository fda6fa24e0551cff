"""The house rules of issue 18: no import circle, no lower layer importing a higher one, models that own their
keys, regimes in one place, and the design card's depth sweep building three different Transformers."""

import ast
from pathlib import Path

import pytest
import yaml

from surgformer.config import implied_model
from surgformer.errors import ConfigError
from surgformer.models import MODELS, model_kwargs
from surgformer.run import build
from tests.conftest import CONF, REPO, TINY, compose_cfg, run_python

PKG = REPO / "surgformer"
# lower layers first: a module may import its own layer and the layers before it, never one after it
LAYERS = [("errors", "files"), ("data", "metrics", "segmental", "plots", "paper", "forecasts"), ("models",), ("tasks",),
          ("regimes",), ("config", "checkpoints", "export", "callbacks", "folders"),
          ("run", "calibrate", "evaluate", "stream", "cascade", "baselines", "report", "bench", "bench_streaming",
           "annotate"),
          ("sweep",)]


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        name = ".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
        out[name] = p
    return out


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Every surgformer module each module imports, at any depth (a lazy import inside a function counts)."""
    def resolve(name):
        while name not in mods and "." in name:
            name = name.rsplit(".", 1)[0]
        return name if name in mods else None

    graph = {}
    for m, p in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(p.read_text())):
            names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names += [f"{node.module}.{a.name}" for a in node.names]
            deps |= {r for n in names if n.startswith("surgformer") and (r := resolve(n))}
        graph[m] = deps - {m}
    return graph


def _layer(module: str) -> int:
    part = module.split(".")[1] if "." in module else ""
    return next(i for i, names in enumerate(LAYERS) if part in names)


def test_the_import_graph_has_no_circle_and_no_arrow_up():
    graph = _imports(_modules())
    state = {}

    def visit(u, path):
        state[u] = "open"
        for v in graph[u]:
            assert state.get(v) != "open", "import circle: " + " -> ".join([*path[path.index(v):], v])
            if v not in state:
                visit(v, [*path, v])
        state[u] = "done"

    for m in graph:
        if m not in state:
            visit(m, [m])
    up = [(m, d) for m, deps in graph.items() if m != "surgformer" for d in deps
          if d != "surgformer" and _layer(d) > _layer(m)]
    assert not up, f"lower layers import higher ones: {up}"


def test_the_regime_is_decided_in_the_regime_modules_only():
    hits = [f"{p.relative_to(REPO)}:{i}" for p in PKG.rglob("*.py") if "regimes" not in p.parts
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if "whole_trial" in line and "whole_trials" not in line]
    assert len(hits) <= 5, hits
    assert all(len(p.read_text().splitlines()) < 300 for p in (PKG / "tasks").glob("*.py"))


@pytest.mark.parametrize("name", sorted(MODELS))
def test_each_model_config_is_the_whole_truth_of_its_model(name):
    cfg = yaml.safe_load((CONF / "model" / f"{name}.yaml").read_text())
    assert cfg["name"] == name and set(cfg) - {"name"} == set(MODELS[name].KEYS)
    with pytest.raises(ConfigError, match=f"model.foo is not a key of model {name}"):
        model_kwargs({**cfg, "foo": 1})


def test_sized_variants_set_only_their_models_keys():
    """transformer_<row>.yaml: the paper's sizes per task, on top of transformer.yaml (a choice of the model
    group, so model=lstm after +experiment=paper_recog_mtm leaves no Transformer key behind)."""
    variants = [p for p in (CONF / "model").glob("*.yaml") if p.stem not in MODELS]
    assert {p.stem for p in variants} == {"transformer_recog", "transformer_pred", "transformer_traj"}
    for p in variants:
        cfg = yaml.safe_load(p.read_text())
        assert cfg.pop("defaults")[0] == "transformer" and set(cfg) <= set(MODELS["transformer"].KEYS)
    lstm = compose_cfg("+experiment=paper_recog_mtm", "model=lstm").model
    assert set(lstm) - {"name"} == set(MODELS["lstm"].KEYS)


def test_task_configs_set_no_model_key():
    for p in (CONF / "task").glob("*.yaml"):
        assert "model" not in (yaml.safe_load(p.read_text()) or {}), p.name


def test_a_models_own_sizes_are_what_it_builds():
    cfg = compose_cfg(*TINY, "model=long_transformer")
    assert cfg.model.N == 2
    module, _ = build(cfg, 0)
    assert len(module.net.layers) == 2 and module.REGIME == "trial"


@pytest.mark.slow
def test_an_unknown_model_key_exits_2_naming_it(tmp_path):
    r = run_python(["train.py", "+model.foo=1", f"hydra.run.dir={tmp_path}"])
    assert r.returncode == 2 and "model.foo is not a key of model mstcn" in r.stderr
    assert not (tmp_path / "checkpoints").exists()
    with pytest.raises(ConfigError, match="model.N is not a key of model mstcn"):  # another model's key
        build(compose_cfg(*TINY, "+model.N=2"), 0)


def test_the_design_cards_depth_sweep_builds_three_transformers_of_different_depth():
    args = implied_model(["-m", "task=gesture_pred", "model.N=1,2,4"], CONF)
    assert "model=transformer" in args
    depths = []
    for n in (1, 2, 4):  # the three jobs of the sweep, as Hydra composes them
        job = [a if not a.startswith("model.N=") else f"model.N={n}" for a in args if a != "-m"]
        module, _ = build(compose_cfg(*TINY, *job), 0)
        assert module.NAME == "gesture_pred" and module.REGIME == "window"
        depths.append((len(module.net.encoder), len(module.net.decoder)))
    assert depths == [(1, 1), (2, 2), (4, 4)]
    # a key the default model has, or a model named, is left alone
    assert implied_model(["model.layers=5"], CONF) == ["model.layers=5"]
    assert implied_model(["model=long_transformer", "model.N=3"], CONF) == ["model=long_transformer", "model.N=3"]


def test_choosing_a_window_model_is_enough(tmp_path):
    """The recogniser's default turns augmentation on; a window model is built without it, not refused."""
    module, dm = build(compose_cfg(*TINY, "model=bilstm", output_dir=tmp_path), 0)
    assert module.REGIME == "window" and type(dm).__name__ == "WindowDataModule"


def test_the_paper_settings_are_read_from_the_paper_experiments():
    from surgformer.paper import paper_setting

    assert paper_setting("gesture_recog") == {"hz": 30, "model": {"N": 1, "h_enc": 1, "h_dec": 1}}
    assert paper_setting("gesture_pred") == {"hz": 10, "model": {"N": 4, "h_enc": 1, "h_dec": 4}}
    assert paper_setting("traj_pred") == {"hz": 10, "model": {"N": 1, "h_enc": 6, "h_dec": 11}}


def test_modules_and_functions_stay_short():
    """No module in surgformer/ over 400 lines; a function over 60 lines says why in its docstring ("Kept whole")."""
    for path in PKG.rglob("*.py"):
        text = path.read_text()
        assert len(text.splitlines()) <= 400, f"{path.relative_to(REPO)}: over 400 lines"
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef) and node.end_lineno - node.lineno >= 60:
                assert "Kept whole" in (ast.get_docstring(node) or ""), f"{path.relative_to(REPO)}:{node.name}"
