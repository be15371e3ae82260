"""Sphinx configuration for the ttp documentation.

Build (warnings are errors; a broken reference fails the build)::

    .venv/bin/python -m sphinx -W --keep-going -b html docs docs/_build/html

and run the examples of the narrative pages with the doctest builder::

    .venv/bin/python -m sphinx -W --keep-going -b doctest docs docs/_build/doctest
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# Import the working tree's ttp even where it is not installed.
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import ttp  # noqa: E402

project = "ttp"
author = "the ttp authors"
copyright = "the ttp authors"
release = ttp.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.doctest",
    "sphinx.ext.intersphinx",
    "sphinx.ext.mathjax",
    "sphinx.ext.napoleon",
    "sphinx.ext.viewcode",
]

templates_path: list[str] = []
exclude_patterns = ["_build", "_inventories", "Thumbs.db", ".DS_Store"]
root_doc = "index"
default_role = "code"  # single backticks are literal code, never a dangling reference

# A reference that does not resolve is an error (with -W).
nitpicky = True
nitpick_ignore: list[tuple[str, str]] = []

# -- autodoc / autosummary ---------------------------------------------------------------------
# One committed page per subpackage under api/; each holds a ``.. api-members:: ttp.X`` line that
# _expand_api_members (below) replaces, as the page is read, with a summary table and the full
# entry of every name in the subpackage's __all__. The build writes nothing into the source tree.
autosummary_generate = False
autodoc_default_options = {"member-order": "bysource"}
# Type hints go into the parameter descriptions, where every name they use resolves through the
# local intersphinx inventories; "documented" keeps undocumented parameters out.
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_typehints_format = "short"
autodoc_preserve_defaults = True
autoclass_content = "class"
# Classes built on torch (the solvers are nn.Module subclasses) document their own members only:
# ``forward``, properties such as ``camera``, dataclass fields. The class template asks for
# ``:members:`` without ``:inherited-members:``; _skip_torch_inherited below drops whatever a class
# inherits unchanged from torch even where a page asks for inherited members; and a method
# without a docstring of its own shows none rather than torch's (nn.Module.forward's and the
# other torch docstrings use references that do not resolve against the local inventories).
autodoc_inherit_docstrings = False

# -- napoleon (Google style) -------------------------------------------------------------------
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_include_init_with_doc = False
napoleon_use_rtype = False
napoleon_preprocess_types = True

# -- doctest: only the explicit ``.. doctest::`` blocks of the narrative pages --------------------
# The docstring examples (plain ``>>>`` blocks) are run by pytest --doctest-modules already, with
# the option flags of pyproject.toml; running them twice with other flags would only disagree.
doctest_test_doctest_blocks = ""
# One intra-op thread: the examples use tiny tensors, where threads only add overhead, and on a
# busy machine (a parallel test run) an oversubscribed thread pool makes a 20 ms solve take 1 s.
doctest_global_setup = "import torch\ntorch.set_num_threads(1)"

# -- intersphinx, offline ----------------------------------------------------------------------
# The inventories are small local files written by _inventories/make_inventories.py; the links
# they produce point at the real public pages.
intersphinx_mapping = {
    "python": ("https://docs.python.org/3", "_inventories/python.inv"),
    "torch": ("https://pytorch.org/docs/stable", "_inventories/torch.inv"),
    "numpy": ("https://numpy.org/doc/stable", "_inventories/numpy.inv"),
}

# -- HTML --------------------------------------------------------------------------------------
html_theme = "alabaster"
html_title = f"ttp {release}"
html_static_path: list[str] = []
html_theme_options = {
    "description": "Differentiable geometry for correspondence-driven 3D reconstruction",
    "fixed_sidebar": True,
    "sidebar_collapse": True,
}
html_sidebars = {"**": ["about.html", "navigation.html", "relations.html", "searchbox.html"]}


def _skip_namedtuple_fields(app, what, name, obj, skip, options):
    """Leave NamedTuple fields to the class docstring's ``Attributes:`` section.

    Their own docstrings are only "Alias for field number k", and documenting them as members as
    well as in ``Attributes:`` would describe each one twice.
    """
    if what == "class" and (getattr(obj, "__doc__", None) or "").startswith(
        "Alias for field number"
    ):
        return True
    return None


def _skip_torch_inherited(app, what, name, obj, skip, options):
    """Skip a class member that is inherited unchanged from ``torch.nn.Module`` (or
    ``torch.autograd.Function``), so a solver's page lists ``forward`` but none of ``to``,
    ``register_forward_hook``, ``train``, ... and none of their docstrings.

    An override (``forward``) is a different object from the base's and is kept.
    """
    if what != "class":
        return None
    for base in (torch.nn.Module, torch.autograd.Function):
        for klass in base.__mro__[:-1]:  # not object
            if name not in vars(klass):
                continue
            # vars() holds a staticmethod or classmethod wrapper; getattr() what autodoc sees.
            if obj is vars(klass)[name] or obj is getattr(base, name, None):
                return True
    return None


# ``(*batch_shape, 3, 3)``: in shape notation a star right after the opening parenthesis starts
# no emphasis, but reST reads it as one ("Inline emphasis start-string without end-string").
_SHAPE_STAR = re.compile(r"(?<=\()\*(?=[A-Za-z_]\w*,)")


def _escape_shape_stars(app, what, name, obj, options, lines):
    """Escape the star of a ``(*batch, ...)`` shape in a docstring (see ``_SHAPE_STAR``).

    Only outside double-backquoted inline literals, where the backslash would show.
    """
    for i, line in enumerate(lines):
        parts = line.split("``")
        parts[::2] = [_SHAPE_STAR.sub(r"\\*", part) for part in parts[::2]]
        lines[i] = "``".join(parts)


_API_MEMBERS = re.compile(r"^\.\. api-members:: (?P<module>[\w.]+)[ \t]*$", re.MULTILINE)


def _api_members(module_name: str) -> str:
    """reST for every name in ``module_name.__all__``: a table per kind, then each entry."""
    module = importlib.import_module(module_name)
    kinds: dict[str, list[str]] = {"Functions": [], "Classes": [], "Exceptions": [], "Data": []}
    for name in module.__all__:
        obj = getattr(module, name)
        if inspect.isclass(obj) and issubclass(obj, BaseException):
            kinds["Exceptions"].append(name)
        elif inspect.isclass(obj):
            kinds["Classes"].append(name)
        elif callable(obj):
            kinds["Functions"].append(name)
        else:
            kinds["Data"].append(name)
    directive = {
        "Functions": ".. autofunction:: {}",
        "Classes": ".. autoclass:: {}\n   :members:\n   :show-inheritance:",
        "Exceptions": ".. autoexception:: {}\n   :show-inheritance:",
        "Data": ".. autodata:: {}\n   :no-value:",
    }
    lines = [f".. currentmodule:: {module_name}", ""]
    for kind, names in kinds.items():
        if names:
            lines += [f".. rubric:: {kind}", "", ".. autosummary::", "   :nosignatures:", ""]
            lines += [f"   {name}" for name in names] + [""]
    for kind, names in kinds.items():
        for name in names:
            lines += [directive[kind].format(name), ""]
    return "\n".join(lines)


def _expand_api_members(app, docname, source):
    """Replace each ``.. api-members:: ttp.X`` line of a page with :func:`_api_members`."""
    source[0] = _API_MEMBERS.sub(lambda m: _api_members(m.group("module")), source[0])


def setup(app):
    app.connect("source-read", _expand_api_members)
    app.connect("autodoc-skip-member", _skip_namedtuple_fields)
    app.connect("autodoc-skip-member", _skip_torch_inherited)
    app.connect("autodoc-process-docstring", _escape_shape_stars)
