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


def test_readme_lines_are_at_most_110_characters():
    long = [n for n, ln in enumerate((REPO / "README.md").read_text().splitlines(), 1) if len(ln) > 110]
    assert not long, f"README.md lines over 110 characters: {long}"


def test_docs_and_configs_speak_of_the_project_not_of_its_history():
    """No diary words, no issue numbers, no run folders a reader does not have."""
    files = [*DOCS, *REPO.glob("conf/**/*.yaml")]
    for path in files:
        text = path.read_text()
        for pattern in (r"\b[Ss]ession", r"\b[Ii]ssue \d+", r"\bruns/"):
            assert not re.search(pattern, text), f"{path.relative_to(REPO)}: {pattern}"


def test_configs_hold_no_figures():
    """A config comment says what a value does; why it is the default is a link to the results that chose it."""
    for path in REPO.glob("conf/**/*.yaml"):
        for no, line in enumerate(path.read_text().splitlines(), 1):
            comment = line.split("#", 1)[1] if "#" in line else ""
            assert not re.search(r"\d+\.\d+ (against|vs)|\d+ of \d+ folds|val(idation)? \w+ [+-]\d", comment), \
                f"{path.relative_to(REPO)}:{no}: {line.strip()}"


def test_the_docs_tables_are_what_the_records_give():
    """`make results` regenerates every marked table of README.md and docs/ from results/: nothing to change."""
    from surgformer.report import records

    assert records.update(REPO / "results", REPO, check=True) == []
