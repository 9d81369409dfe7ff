"""The README's setup, test and lint commands are the ones CI runs."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _ci_command(name: str) -> str:
    text = (REPO / ".ci" / "run").read_text()
    match = re.search(rf"^{name}='(.+)'$", text, re.MULTILINE)
    assert match, f"{name} not found in .ci/run"
    return match.group(1)


def test_readme_shows_the_commands_ci_runs() -> None:
    readme = (REPO / "README.md").read_text()
    for name in ("SETUP", "TEST", "LINT"):
        command = _ci_command(name)
        assert f"\n{command}\n" in readme, f"README lacks the CI {name.lower()} command {command!r}"
