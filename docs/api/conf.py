"""Sphinx configuration of the API documentation: built from the docstrings (autodoc, numpy
style through napoleon), every cross-reference checked (nitpicky) and every warning an error
in CI (``scripts/docs``)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "src"))

project = "ndmpc"
author = "the ndmpc developers"
copyright = "the ndmpc developers, MIT licence"
release = __import__("ndmpc").__version__

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.intersphinx"]
intersphinx_mapping: dict = {}  # no network here: references outside ndmpc are not linked
autodoc_typehints = "none"  # the docstrings state shapes, units and frames; signatures stay short
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "undoc-members": True, "show-inheritance": False}
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_param = False  # "name : (4,) meaning [unit]" reads as written
napoleon_use_rtype = False
nitpicky = True  # every :class:, :func:, :meth:, :data: must resolve
# outside this project (no intersphinx here: the build has no network), and pydantic's private base
nitpick_ignore = [("py:class", "enum.Enum"), ("py:class", "ndmpc.config._Strict")]
nitpick_ignore_regex = [("py:class", r"'?dict\[str.*")]
html_theme = "alabaster"
html_static_path: list[str] = []
exclude_patterns = ["_build"]
# "name : (shape) meaning [unit]" on one line, as the docstrings write attributes: rendered like
# parameters (emphasised, never taken for a type to cross-reference)
napoleon_custom_sections = [("Attributes", "params_style"), ("Returns", "params_style")]


def _no_inline_types(app, what, name, obj, options, lines) -> None:
    """An attribute's or property's docstring reads "(K + 1,) the time of each sample [s]: ...":
    its first colon is prose, not napoleon's inline "type: description". Run after napoleon,
    this puts back what napoleon took for a type."""
    if what not in ("attribute", "property", "data"):
        return
    for n, line in enumerate(lines):
        if line.startswith(":type: "):
            text = line[len(":type: ") :]
            del lines[n]
            if n > 0 and not lines[n - 1].strip():
                del lines[n - 1]
            first = next((j for j, x in enumerate(lines) if x.strip()), None)
            if first is None:
                lines.append(text)
            else:
                lines[first] = f"{text}: {lines[first].lstrip()}"
            return


def setup(app) -> None:
    app.connect("autodoc-process-docstring", _no_inline_types, priority=600)  # after napoleon's 500
