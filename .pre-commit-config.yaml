# The README's lint command as pre-commit hooks (`pre-commit install`). They run the ruff and
# mypy installed by `pip install -e ".[dev]"` (language: system), so no hook repository is fetched.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        # Formats in place; pre-commit then fails the commit so the result can be reviewed.
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy
        # Whole-project run with the [tool.mypy] settings (files = ["src"]), not per changed file.
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
