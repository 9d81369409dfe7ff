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


def _python_api_example() -> str:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Python API", 1)[1].split("\n## ", 1)[0]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "README's Python API section has no python code block"
    return match.group(1)


def test_readme_python_api_example_runs(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    from mhch.data.readers.jsonl import write_jsonl
    from mhch.data.synth import generate_dialogues

    write_jsonl(generate_dialogues(60, seed=0), tmp_path / "dialogues.jsonl")  # what its comment says
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(
        [sys.executable, "-c", _python_api_example()], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("test macro F1 ") and lines[1].startswith("validation F1 ")
    first = generate_dialogues(1, seed=0)[0]
    assert len(lines) == 2 + len(first.utterances) + 2  # one line per utterance of the first dialogue
    assert lines[-2].startswith("live: ")
    assert (tmp_path / "runs" / "api-demo" / "metrics.json").exists()
