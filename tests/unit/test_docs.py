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
