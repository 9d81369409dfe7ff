"""mhch.catalog: every model family in one place, and a models layer that never imports CEM."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from mhch import catalog
from mhch.models import registry

MODELS_DIR = Path(__file__).resolve().parents[1] / "src" / "mhch" / "models"


def test_catalog_lists_every_family() -> None:
    assert catalog.model_names() == [
        "bert",
        "bert-lstm",
        "casa",
        "cem-dami-c",
        "cem-rssn-c",
        "cem-rssn-full",
        "cem-rssn-u",
        "cesta",
        "crf-asn",
        "dami",
        "dami-cem-backbone",
        "dcr-net",
        "dialoguernn",
        "han",
        "hblstm-crf",
        "hec",
        "hrn",
        "jointbilstm",
        "logreg",
        "lstmlca",
        "mt-es",
        "rssn",
        "rssn-cem-backbone",
    ]
    assert catalog.get_spec is registry.get_spec and catalog.build_model is registry.build_model
    for name in catalog.model_names():
        spec = catalog.get_spec(name)
        assert spec.is_cem == name.startswith("cem-")
        assert spec.backbone in (None, "dami", "rssn")


def test_the_models_layer_does_not_import_cem() -> None:
    modules = ", ".join(
        f"mhch.models.{m}"
        for m in ("base", "registry", "layers", "encoders", "dami", "rssn", "logreg", "reference")
        + ("baselines.hrn", "baselines.han", "baselines.hec", "baselines.dialoguernn", "baselines.cesta")
        + ("baselines.mt_es", "baselines.jointbilstm", "baselines.dcr_net", "baselines.bert")
        + ("baselines.crf_asn", "baselines.casa", "baselines.lstmlca")
    )
    above = "('mhch.cem', 'mhch.catalog')"
    code = f"import sys, {modules}; print(sorted(m for m in sys.modules if m.startswith({above})))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
    cem_import = re.compile(r"^\s*(from|import)\s+mhch\.cem|[\"']mhch\.cem|importlib", re.MULTILINE)
    for source in MODELS_DIR.rglob("*.py"):  # no import statement, lazy or by string (baselines/ too)
        assert not cem_import.search(source.read_text()), source.name


def test_an_unknown_model_name_is_a_key_and_value_error_naming_the_closest() -> None:
    """Lookups catch KeyError, argument checks ValueError: the one error is both, and its text
    is the message itself (a plain KeyError's would be quoted)."""
    with pytest.raises(ValueError) as caught:
        catalog.get_spec("logregg")
    assert isinstance(caught.value, KeyError)
    assert str(caught.value).startswith("unknown model 'logregg'; did you mean 'logreg'? (known models: ")
