"""Sphinx configuration of the reference site (built by ``bash .ci/docs``).

The API pages (``docs/api/*.rst``) are generated from the docstrings by autodoc; napoleon
reads their Google sections (Args:, Returns:, Raises:), and their reST roles
(``:class:``, ``:func:``, ``:math:``, ...) are Sphinx's own. The guides are the Markdown
files beside this one, parsed by myst-parser. The build is offline: no intersphinx, no
download of any kind. ``tests/test_docs.py`` reuses these settings.
"""

from __future__ import annotations

import sys
from pathlib import Path

from sphinx.ext.napoleon.docstring import GoogleDocstring

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout's package, whether or not it is installed

project = "constrained_servo"
author = "constrained_servo contributors"
copyright = "constrained_servo contributors, BSD-3-Clause"
release = version = "0.1.0"

sys.path.insert(0, str(Path(__file__).resolve().parent / "_ext"))

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "myst_parser",
    "xref_by_object",  # docs/_ext: names resolved as Python sees them (see its docstring)
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# A cross-reference that resolves to nothing is a warning (so an error under -W), naming
# the target. Names that exist in Python but have no page here (internal modules, numpy,
# Pinocchio, pink, ...) are shown as code without a link (docs/_ext/xref_by_object.py).
nitpicky = True

# autodoc: every public member, in source order, with its bases; signatures carry the hints
autodoc_default_options = {
    "members": True,
    "member-order": "bysource",
    "show-inheritance": True,
    "undoc-members": True,
}
autodoc_typehints = "signature"
# signatures name the package's type aliases, not what they expand to (numpy's ArrayLike
# is a union of eight private protocols)
autodoc_type_aliases = {
    name: name
    for name in (
        "ArrayLike",
        "NDArray",
        "FloatArray",
        "IntArray",
        "BoolArray",
        "CameraName",
        "Clock",
        "Fallback",
        "FrameCallback",
        "GoalTransform",
        "JacobianMode",
        "Measure",
        "PointKind",
        "Reference",
        "Series",
        "Sizes",
        "Sleep",
        "StepCallback",
        "Transforms",
    )
}
autodoc_preserve_defaults = True
autoclass_content = "class"
add_module_names = False

napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_include_init_with_doc = False
napoleon_use_rtype = False
napoleon_use_ivar = True  # Attributes: as fields, not a second description of each member


def _prose_attribute_docstring(self: GoogleDocstring) -> list[str]:
    """An attribute's docstring parsed as prose.

    Napoleon reads an attribute's (or property's) first line as ``type: description``; here
    these docstrings are sentences ("What was commanded: ...", "(3, 6) linear part ..."),
    whose text before a colon is no type.
    """
    lines = [self._lines.next(), *self._dedent(self._consume_to_end())]
    return GoogleDocstring(lines, self._config).lines()


GoogleDocstring._parse_attribute_docstring = _prose_attribute_docstring  # type: ignore[method-assign]

# myst: [x](other.md#heading) links resolve to the page and its heading's anchor
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]

html_theme = "furo"
html_title = "constrained_servo"
html_static_path: list[str] = []
html_show_sourcelink = False

# Guides are Markdown pages first: a heading that skips a level (studies.md) and a JSON
# sample with an ellipsis (calibration.md) render as written, without a warning.
suppress_warnings = ["myst.header", "misc.highlighting_failure"]
