"""The documentation site (`make docs`): Sphinx, because the docstrings are reStructuredText
(``:math:``, ``:func:``, ``.. math::``) and render as written; MyST for the pages; myst-nb
executes the notebooks at their small sizes; the result tables come from the JSON records in
``docs/records/`` (the ``record`` directive, ``_ext/records.py``); the API reference is written
from the package itself on every build (``_ext/reference.py``)."""

import json
import os
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE / "_ext"), str(ROOT)]

from jaxmobman import __version__  # noqa: E402

project = "jaxmobman"
author = "the jaxmobman developers"
release = version = __version__
copyright = "2026, the jaxmobman developers"

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinx_copybutton",
    "records",
    "reference",
]
source_suffix = {".md": "myst-nb", ".ipynb": "myst-nb", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "records/**", "_ext/**", "README.md"]
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = f"jaxmobman {version}"

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_mock_imports: list[str] = []
# The docstrings' sections (Attributes:, Args:, Returns:, Raises:) are Google style.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True
python_display_short_literal_types = True
# A role without a domain in a docstring (`x`) is literal text, as the docstrings mean it.
default_role = "literal"
nitpicky = False


# The notebooks, executed in the build at the small sizes their tests use (below).
nb_execution_mode = os.environ.get("JAXMOBMAN_DOCS_EXECUTE", "force")
nb_execution_timeout = 900
nb_execution_raise_on_error = True
nb_execution_show_tb = True
#: Each notebook's small sizes, the ones its test uses (notebooks/small_sizes.json).
NOTEBOOK_SIZES = json.loads((ROOT / "notebooks" / "small_sizes.json").read_text())
OUTPUTS = HERE / "_build" / "notebook-runs"


def _notebook_sizes(app, docname, source):
    """Before a notebook is read (and executed in a kernel started from this process's
    environment): its small sizes, and its outputs under ``_build/``."""
    name = docname.rsplit("/", 1)[-1] + ".ipynb"
    if not docname.startswith("studies/notebooks/"):
        return
    for key in {k for sizes in NOTEBOOK_SIZES.values() for k in sizes}:
        os.environ.pop(key, None)
    os.environ.update(NOTEBOOK_SIZES[name])
    out = OUTPUTS / name.removesuffix(".ipynb")
    os.environ.update(
        JAXMOBMAN_NB_OUT=str(out),
        JAXMOBMAN_NB_TUNE_DIR=str(out),
        JAXMOBMAN_NB_STUDY_DIR=str(out / "study"),
        JAXMOBMAN_NB_CONTROLLERS_DIR=str(out / "controllers"),
        JAXMOBMAN_NB_PARETO_DIR=str(out / "pareto"),
        JAXMOBMAN_HOST_DEVICES="1",
    )


def _copy_notebooks(app):
    """The notebooks live in ``notebooks/`` (where users open them); the build reads a copy."""
    target = HERE / "studies" / "notebooks"
    target.mkdir(parents=True, exist_ok=True)
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        shutil.copyfile(notebook, target / notebook.name)


def setup(app):
    app.connect("builder-inited", _copy_notebooks, priority=100)
    app.connect("source-read", _notebook_sizes)
