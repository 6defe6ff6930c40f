"""The API reference, written from the package on every build: one page per subpackage (the
layers, top to bottom, as ``[tool.importlinter]`` lists them), one section per module, autodoc of
every public name; and a page of ``import jaxmobman as jm``'s names, each linked to its home.

At the end of reading, every public function and class of every module must have an entry (a
missing one is a warning, an error in ``make docs``): the reference cannot fall behind the code."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import tomllib
from pathlib import Path

from sphinx.util import logging

LOG = logging.getLogger(__name__)
DOCS = Path(__file__).resolve().parent.parent
ROOT = DOCS.parent
OUT = DOCS / "reference" / "api"

#: Modules kept under their earlier names for one release: their names are documented at their homes.
SHIMS = {"jaxmobman.cli", "jaxmobman.tuning", "jaxmobman.sweep", "jaxmobman._version"}


def layers() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (contract,) = [c for c in config["tool"]["importlinter"]["contracts"] if c["id"] == "layers"]
    return contract["layers"]


def modules(package: str) -> list[str]:
    root = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(root.__path__, package + "."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        names.append(info.name)
    return sorted(names, key=lambda n: (n != package, n))  # the package first, then its modules


def public_names(module_name: str) -> list[str]:
    """The public functions and classes a module defines (not those it imports)."""
    module = importlib.import_module(module_name)
    names = []
    for name, value in vars(module).items():
        if name.startswith("_") or not (inspect.isfunction(value) or inspect.isclass(value)):
            continue
        if getattr(value, "__module__", None) == module_name:
            names.append(name)
    return names


def _module_section(name: str) -> str:
    title = f"`{name}`"
    return (
        f"## {title}\n\n```{{eval-rst}}\n.. automodule:: {name}\n   :members:\n   :undoc-members:\n"
        f"   :ignore-module-all:\n   :show-inheritance:\n```\n\n"
    )


def write_pages(app) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for stale in OUT.glob("*.md"):
        stale.unlink()
    order = []
    for index, layer in enumerate(layers()):
        package = f"jaxmobman.{layer}"
        doc = importlib.import_module(package).__doc__ or ""
        first = doc.strip().split("\n\n")[0].replace("\n", " ")
        text = f"# `{package}`\n\n{first}\n\n"
        for name in modules(package):
            text += _module_section(name)
        page = f"{index:02d}-{layer}"
        (OUT / f"{page}.md").write_text(text)
        order.append(page)
    import jaxmobman

    rows = []
    for name in sorted(jaxmobman.__all__):
        value = getattr(jaxmobman, name)
        home = getattr(value, "__module__", None)
        if inspect.ismodule(value):
            rows.append(f"| `jm.{name}` | {{py:mod}}`{value.__name__}` |")
        elif home and (inspect.isclass(value) or inspect.isfunction(value)):
            rows.append(f"| `jm.{name}` | {{py:obj}}`{home}.{value.__name__}` |")
        else:
            rows.append(f"| `jm.{name}` | a constant, see {{py:mod}}`{_constant_home(name)}` |")
    table = "\n".join(["| name | defined in |", "|---|---|", *rows])
    (OUT / "top-level.md").write_text(
        "# `import jaxmobman as jm`\n\nThe names the package exports at its top, each linked to the module "
        f"that defines it.\n\n{table}\n\n## `jaxmobman`\n\n```{{eval-rst}}\n.. automodule:: jaxmobman\n"
        "   :no-members:\n```\n"
    )


def _constant_home(name: str) -> str:
    for module_name in modules("jaxmobman.model") + modules("jaxmobman.constraints") + modules("jaxmobman.controllers"):
        if name in vars(importlib.import_module(module_name)) and not name.startswith("_"):
            module = importlib.import_module(module_name)
            if name in getattr(module, "__annotations__", {}) or _assigned_here(module, name):
                return module_name
    return "jaxmobman"


def _assigned_here(module, name: str) -> bool:
    source = inspect.getsource(module)
    return any(line.startswith((f"{name} =", f"{name}:")) for line in source.splitlines())


def check_coverage(app, env) -> None:
    documented = set(env.get_domain("py").objects)
    for layer in layers():
        for module_name in modules(f"jaxmobman.{layer}"):
            for name in public_names(module_name):
                if f"{module_name}.{name}" not in documented:
                    LOG.warning(f"API reference: {module_name}.{name} has no entry")


def setup(app):
    app.connect("builder-inited", write_pages)
    app.connect("env-check-consistency", check_coverage)
    return {"parallel_read_safe": True, "version": "1"}
