"""Project-level promises: CI runs exactly the README's test command."""

from conftest import ROOT


def test_ci_runs_the_readme_test_command():
    ci_command = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci_command in (ROOT / "README.md").read_text().splitlines()
    assert "pytest" in ci_command


def test_the_top_level_holds_only_the_cards_entries():
    """The user's card fixes the top level: algos/, tests/, plots/, requirements.txt, README.md and .ci/."""
    import subprocess

    import pytest

    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout: the tracked files cannot be listed")
    top_level = {path.split("/")[0] for path in listed.stdout.splitlines()}
    assert top_level - {"algos", "tests", "plots", "requirements.txt", "README.md", ".ci", ".gitignore"} == set()
