"""README and docs: short enough to read, every link resolves, nothing cites a file users do not have, and no
module outside the task definitions branches on a task's name."""

import re

from tests.conftest import REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def test_readme_is_at_most_150_lines():
    assert len((REPO / "README.md").read_text().splitlines()) <= 150


def test_every_link_in_readme_and_docs_resolves_to_a_file_in_the_repo():
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if target.startswith(("http://", "https://", "#", "mailto:")):
                continue
            path = (doc.parent / target.split("#")[0]).resolve()
            assert path.exists() and REPO.resolve() in path.parents, f"{doc.name}: broken link {target}"


def test_no_file_cites_the_private_spec():
    for path in [*DOCS, *REPO.glob("conf/**/*.yaml"), *REPO.glob("surgformer/**/*.py"), *REPO.glob("tests/*.py")]:
        if path.name == "test_docs.py":
            continue
        assert "SPEC.md" not in path.read_text(), path


def test_no_branch_on_a_task_name_outside_the_task_definitions():
    names = "gesture_recog|gesture_pred|traj_pred"
    branch = re.compile(rf"(==|!=)\s*[\"']({names})[\"']|[\"']({names})[\"']\s*(==|!=)|\.NAME\s*(==|!=)")
    for path in REPO.glob("surgformer/**/*.py"):
        if "tasks" in path.parts:
            continue
        for no, line in enumerate(path.read_text().splitlines(), start=1):
            assert not branch.search(line), f"{path.relative_to(REPO)}:{no}: {line.strip()}"
