"""The runnable examples in the depth modules' docstrings."""
import doctest
import importlib

import pytest
import torch


@pytest.mark.parametrize("name", ["resnet", "nets", "geometry", "losses", "discriminator"])
def test_docstring_examples(name):
    module = importlib.import_module(f"stages.depth.{name}")
    result = doctest.testmod(module, extraglobs={"torch": torch}, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"stages.depth.{name} has no docstring example"
    assert result.failed == 0, f"{result.failed} docstring example(s) failed in stages.depth.{name}"
