"""Entry point of the ``mhch`` command. Each command group lives in its own module and
registers itself on the sub-app it is given, so groups never edit each other's files."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="mhch",
    help="Machine-Human Chatting Handoff: data, training, evaluation, experiments and serving.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
data_app = typer.Typer(help="Datasets: list, download, stats, export, synthesise.", no_args_is_help=True)
app.add_typer(data_app, name="data")

# Modules that add commands to `app` / `data_app` when imported.
COMMAND_MODULES = (
    "mhch.cli.data_commands",
    "mhch.cli.synth_command",
    "mhch.cli.train_commands",
    "mhch.cli.experiment_commands",
    "mhch.cli.serve_commands",
)

for _module in COMMAND_MODULES:
    _imported = importlib.import_module(_module)
    if hasattr(_imported, "commands"):  # a module that declares its own `commands` Typer
        app.registered_commands.extend(_imported.commands.registered_commands)


@app.callback()
def _root() -> None:
    """mhch: decide, utterance by utterance, when a chatbot should hand over to a human."""


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover - `python -m mhch.cli.main`
    main()
