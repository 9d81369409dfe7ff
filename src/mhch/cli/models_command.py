"""`mhch models [NAME]`: what `--model` can name, and what `--param` keys each model takes.

The table is read from the catalog (each model's registered spec and its pydantic config class),
so it cannot drift from what `mhch train` accepts.
"""

from __future__ import annotations

import json
import types
import typing
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from mhch.cli.output import fail

commands = typer.Typer()  # merged into the top-level app by mhch.cli.main

_out = Console()


def _type_name(annotation: Any) -> str:
    """A field's type as a reader writes it: ``faithful | causal``, ``int | None``, ``float``."""
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return " | ".join(json.dumps(v) for v in typing.get_args(annotation))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return "null"
    if origin is not None:
        return getattr(origin, "__name__", str(origin))
    return getattr(annotation, "__name__", str(annotation))


def _constraints(metadata: list[Any]) -> str:
    """pydantic's bounds (annotated_types Gt/Ge/Lt/Le) as ``> 0``, ``>= 0, < 1``."""
    signs = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    parts = []
    for item in metadata:
        for attr, sign in signs.items():
            value = getattr(item, attr, None)
            if value is not None:
                parts.append(f"{sign} {value:g}" if isinstance(value, float) else f"{sign} {value}")
    return ", ".join(parts)


def model_parameters(name: str) -> list[dict[str, Any]]:
    """One row per ``--param`` key of model ``name``: key, type, default, bounds."""
    from mhch.catalog import get_spec

    spec = get_spec(name)
    rows = []
    for key, info in spec.config_cls.model_fields.items():
        if info.default_factory is not None:
            default: Any = info.default_factory()  # type: ignore[call-arg]
        else:
            default = None if info.is_required() else info.default
        if key == "backbone" and spec.backbone is not None:
            kind = f"dict ({spec.backbone}'s parameters, `mhch models {spec.backbone}`)"
        else:
            kind = _type_name(info.annotation)
        rows.append({"key": key, "type": kind, "default": default, "bounds": _constraints(info.metadata)})
    return rows


def model_summary(name: str) -> dict[str, Any]:
    from mhch.catalog import get_spec

    spec = get_spec(name)
    mode = spec.config_cls.model_fields.get("mode")
    return {
        "name": name,
        "description": spec.description,
        "default_mode": None if mode is None else mode.default,
        "backbone": spec.backbone,
        "like_for_like": spec.like_for_like,
        "user_network": spec.user_network,
        "masked_lm": spec.masked_lm,
        "training_defaults": spec.training.model_dump(),
    }


@commands.command("models")
def models_command(
    name: Annotated[
        str | None, typer.Argument(help="A model name: list its --param keys with types and defaults.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """The models `--model` can name, or one model's `--param` keys (types, defaults, bounds)."""
    from mhch.catalog import get_spec, model_names

    names = model_names()
    if name is not None:
        try:
            get_spec(name)
        except KeyError as err:  # it names the closest model
            raise fail(str(err)) from None
    if name is None:
        summaries = [model_summary(n) for n in names]
        if as_json:
            typer.echo(json.dumps(summaries, indent=2))
            return
        table = Table(title="models (`mhch models NAME` lists one model's --param keys)")
        for column in ("model", "mode", "epochs", "batch", "lr", "description"):
            table.add_column(column, overflow="fold")
        for s in summaries:
            t = s["training_defaults"]
            mode = s["default_mode"] or "-"
            table.add_row(
                s["name"], mode, str(t["epochs"]), str(t["batch_size"]), f"{t['lr']:g}", s["description"]
            )
        _out.print(table)
        return
    summary, rows = model_summary(name), model_parameters(name)
    if as_json:
        typer.echo(json.dumps({**summary, "parameters": rows}, indent=2, default=str))
        return
    t = summary["training_defaults"]
    _out.print(f"[bold]{name}[/]: {summary['description']}", highlight=False)
    _out.print(
        f"documented training: {t['epochs']} epochs, batch {t['batch_size']}, lr {t['lr']:g}, "
        f"L2 {t['weight_decay']:g}, selection on validation {t['selection_metric']}",
        highlight=False,
    )
    table = Table(title=f"--param keys of {name} (e.g. --param {rows[0]['key']}=...)" if rows else None)
    for column in ("key", "type", "default", "bounds"):
        table.add_column(column, overflow="fold")
    for row in rows:
        table.add_row(row["key"], row["type"], json.dumps(row["default"], default=str), row["bounds"])
    _out.print(table)
