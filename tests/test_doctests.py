"""Every docstring example in the package runs and prints what it says (the Examples are part of the docs)."""

import doctest
import importlib
import pkgutil

import pytest

import torchrl_cadm

MODULES = sorted(
    info.name for info in pkgutil.walk_packages(torchrl_cadm.__path__, prefix="torchrl_cadm.")
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} docstring examples of {name} failed"
