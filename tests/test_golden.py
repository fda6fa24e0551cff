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
