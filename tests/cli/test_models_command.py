"""`mhch models`: every model --model can name, and each one's --param keys, read from the
catalog so they are the keys `mhch train` accepts."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from mhch.catalog import get_spec, model_names
from mhch.cli.main import app


def test_the_list_names_every_model_with_its_documented_training() -> None:
    result = CliRunner().invoke(app, ["models", "--json"])
    assert result.exit_code == 0, result.output
    listed = {m["name"]: m for m in json.loads(result.output)}
    assert set(listed) == set(model_names())
    assert listed["dami"]["default_mode"] == "causal" and listed["rssn"]["default_mode"] == "faithful"
    assert listed["cem-rssn-full"]["backbone"] == "rssn" and listed["rssn"]["user_network"]
    assert listed["logreg"]["training_defaults"] == get_spec("logreg").training.model_dump()


def test_one_model_lists_its_param_keys_with_types_defaults_and_bounds() -> None:
    result = CliRunner().invoke(app, ["models", "dami", "--json"])
    assert result.exit_code == 0, result.output
    params = {p["key"]: p for p in json.loads(result.output)["parameters"]}
    assert set(params) == set(get_spec("dami").config_cls.model_fields)
    mode = {"key": "mode", "type": '"faithful" | "causal"', "default": "causal", "bounds": ""}
    assert params["mode"] == mode
    assert params["dropout"]["bounds"] == ">= 0, < 1" and params["rnn_dim"]["default"] == 128
    cem = json.loads(CliRunner().invoke(app, ["models", "cem-rssn-full", "--json"]).output)
    backbone = next(p for p in cem["parameters"] if p["key"] == "backbone")
    assert "mhch models rssn" in backbone["type"]
    table = CliRunner().invoke(app, ["models", "rssn"])
    assert table.exit_code == 0 and "--param keys of rssn" in table.output
