"""The numpydoc Examples of the numeric modules run as doctests, with zero failures."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["service.engine", "ingest.units", "ingest.radius", "ingest.counts"]


@pytest.mark.parametrize("name", MODULES)
def test_examples_pass(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False, report=True)
    assert result.attempted > 0, f"{name} has no Examples to run"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (see output)"
