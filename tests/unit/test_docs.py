"""Docs that cannot drift: settings, commands and the two README commands are checked here."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from pydantic import BaseModel

from service.cli import build_parser
from service.settings import DEFAULT_CONFIG, Settings

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _fields(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, field in model.model_fields.items():
        if name in ("areas", "config_path"):
            continue
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _fields(ann, f"{prefix}{name}.")
        elif _table_array(ann) is not None:
            continue  # an array of tables ([[alerts.rules]]): checked by the test below
        else:
            out.append(f"{prefix}{name}")
    return out


def test_every_setting_is_in_the_default_config_with_a_comment() -> None:
    text = DEFAULT_CONFIG.read_text(encoding="utf-8")
    data = tomllib.loads(text)
    lines = text.splitlines()
    for dotted in _fields(Settings):
        parts = dotted.split(".")
        section, key = parts[0], parts[-1]
        if len(parts) == 3:  # a nested table of optional mappings, documented by commented examples
            assert f"[{section}.{parts[1]}]" in text
            assert re.search(rf"^#\s*{key}\s*=", text, re.M), f"{dotted} has no commented example"
            continue
        assert key in data.get(section, {}), f"{dotted} missing from {DEFAULT_CONFIG.name}"
        line = next(ln for ln in lines if re.match(rf"^{key}\s*=", ln))
        assert "#" in line.split("=", 1)[1], f"{dotted} has no comment in {DEFAULT_CONFIG.name}"


def _table_array(ann: object) -> type[BaseModel] | None:
    """The model of a ``tuple[Model, ...]`` setting (a TOML array of tables), else None."""
    args = getattr(ann, "__args__", ())
    if getattr(ann, "__origin__", None) is tuple and args and isinstance(args[0], type) and issubclass(args[0], BaseModel):
        return args[0]
    return None


def test_every_array_of_tables_is_shown_with_each_key() -> None:
    # [[section.key]] entries: the header appears (as a table or in a commented example), and every
    # key of the entry appears in a line of the example or in the comment block that describes it.
    text = DEFAULT_CONFIG.read_text(encoding="utf-8")
    for section, sfield in Settings.model_fields.items():
        model = sfield.annotation
        if section in ("areas", "config_path") or not (isinstance(model, type) and issubclass(model, BaseModel)):
            continue
        for name, field in model.model_fields.items():
            entry = _table_array(field.annotation)
            if entry is None:
                continue
            assert re.search(rf"^#?\s*\[\[{section}\.{name}\]\]", text, re.M), f"[[{section}.{name}]] not shown"
            for key in entry.model_fields:
                assert re.search(rf"\b{key}\b", text), f"[[{section}.{name}]] {key} is not documented"


def test_the_default_config_validates_and_lists_areas() -> None:
    data = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    settings = Settings.model_validate(data)
    assert [a.name for a in settings.areas][:1] == ["messina"]


def test_readme_shows_the_two_commands_and_ci_runs_the_test_one() -> None:
    assert "make run" in README and "make test" in README
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    assert re.search(r"^run:", makefile, re.M) and re.search(r"^test:", makefile, re.M)
    ci = [ln for ln in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
          if ln.strip() and not ln.lstrip().startswith("#")]
    assert ci[-1].strip() == "make test"


def test_readme_lists_every_subcommand() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in sub.choices:
        assert f"deci {name}" in README, f"README does not mention `deci {name}`"
