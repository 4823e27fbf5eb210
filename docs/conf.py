"""Sphinx configuration for torchrl-trgppo."""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

project = "torchrl-trgppo"
author = "torchrl-trgppo developers"
copyright = "2026, torchrl-trgppo developers"
release = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # MathJax served from the built site: readable offline
    "sphinx.ext.viewcode",
    "sphinx.ext.intersphinx",
    # the results' Markdown (results/*/NOTES.md, table.md) parsed where it is included:
    # its tables are HTML tables
    "myst_parser",
]
# the included Markdown links to files of the repository, not to pages of this site, and
# its fragments start at "##" (a section of the page that includes them)
suppress_warnings = ["myst.xref_missing", "myst.header"]
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
# TorchRL's and tensordict's own docstrings are not ours to keep warning-free
autodoc_inherit_docstrings = False
nitpicky = False
intersphinx_mapping = {}
html_theme = "furo"
html_title = "torchrl-trgppo"
exclude_patterns = ["_build"]


# the overview figure is drawn from the package's own functions at every build
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "_scripts"))
import clip_ranges  # noqa: E402

clip_ranges.main(os.path.join(os.path.dirname(__file__), "_static", "clip_ranges.png"))
html_static_path = ["_static"]
# wide tables scroll inside their box instead of running off the page
html_css_files = ["tables.css"]
