"""Entry point of the ``mhch`` command.

Each command group lives in its own module and declares its commands on its own
module-level ``commands`` (top-level commands; those of ``embeddings_commands`` go under
``mhch embeddings ...``) or ``data_commands`` (``mhch data ...``) Typer; this module imports
those modules explicitly and merges their commands into ``app`` and its sub-apps. Command
modules never import this module, so there is no import cycle, and ``python -m mhch.cli.main``
builds the same ``app`` as the ``mhch`` script.
"""

from __future__ import annotations

import typer

from mhch.cli import (
    data_commands,
    embeddings_commands,
    experiment_commands,
    models_command,
    serve_commands,
    synth_command,
    train_commands,
)

app = typer.Typer(
    name="mhch",
    help="Machine-Human Chatting Handoff: data, training, evaluation, experiments and serving.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
data_app = typer.Typer(help="Datasets: list, download, stats, export, synthesise.", no_args_is_help=True)
app.add_typer(data_app, name="data")
embeddings_app = typer.Typer(
    help="Word vectors: train word2vec on a fold's training part.", no_args_is_help=True
)
app.add_typer(embeddings_app, name="embeddings")

# Registration order is the order `mhch --help` lists the commands in.
for _module in (train_commands, experiment_commands, serve_commands, models_command):
    app.registered_commands.extend(_module.commands.registered_commands)
for _module in (data_commands, synth_command):
    data_app.registered_commands.extend(_module.data_commands.registered_commands)
embeddings_app.registered_commands.extend(embeddings_commands.commands.registered_commands)


@app.callback()
def _root() -> None:
    """mhch: decide, utterance by utterance, when a chatbot should hand over to a human."""


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover - `python -m mhch.cli.main`
    main()
