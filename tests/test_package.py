"""The package's front door: lazy re-exports, and a command line that starts without torch."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import facetorch


def test_every_exported_name_is_the_object_of_its_module():
    for name in facetorch.__all__:
        value = getattr(facetorch, name)
        if name in facetorch._SUBMODULES:
            assert value is importlib.import_module(f"facetorch.{facetorch._SUBMODULES[name]}")
        else:
            assert value is getattr(importlib.import_module(f"facetorch.{facetorch._EXPORTS[name]}"), name)
    assert set(facetorch.__all__) <= set(dir(facetorch))


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'TalkingHeads'"):
        facetorch.TalkingHeads  # noqa: B018 — the attribute access is what is tested


def test_the_command_line_loads_without_torch():
    code = "import sys, facetorch.cli; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
    done = subprocess.run([sys.executable, "-m", "facetorch.cli", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "usage: facetorch" in done.stdout
