"""The README's two set-up commands stay true: .ci/run runs the README's test command verbatim."""

from motoekf.config import REPO_ROOT


def readme_commands() -> list[str]:
    text = (REPO_ROOT / "README.md").read_text()
    block = text.split("```sh", 1)[1].split("```", 1)[0]
    return [line.strip() for line in block.splitlines() if line.strip() and not line.strip().startswith("#")]


def test_readme_starts_with_two_commands_and_ci_runs_the_test_one():
    demo, tests = readme_commands()
    assert "motoekf demo" in demo
    assert "pytest" in tests
    ci = (REPO_ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in [line.strip() for line in ci]
