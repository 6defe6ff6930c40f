"""The testbed's controllers, one protocol (:class:`Controller`), made by name.

- ``"paper"``: :class:`~jaxmobman.PaperController`, the paper's scheme with every fix of
  :data:`~jaxmobman.FIXES` on;
- ``"paper-2006"``: the same class with every fix off (:meth:`~jaxmobman.PaperController.original`);
- ``"qp"``: :class:`WholeBodyQP`, the Holistic / NEO whole-body reactive QP;
- ``"paper-qp"``: :class:`PaperQP`, the paper's command certified by that QP.

:func:`load_controller` also takes ``"module:attribute"`` or ``"path/to/file.py:attribute"``: a
user's controller (an instance, or a class or function called with the options), checked
against the protocol.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import sys
from pathlib import Path

from jaxmobman.controllers.paper import PaperController
from jaxmobman.controllers.protocol import Controller, check_controller, constraint_names
from jaxmobman.controllers.wholebody import PaperQP, QPState, WholeBodyQP, solve_task_qp

#: Controller names :func:`make_controller` knows.
CONTROLLERS = ("paper", "paper-2006", "qp", "paper-qp")

_FACTORIES = {
    "paper": PaperController,
    "paper-2006": PaperController.original,
    "qp": WholeBodyQP,
    "paper-qp": PaperQP,
}
_CLASSES = {"paper": PaperController, "paper-2006": PaperController, "qp": WholeBodyQP, "paper-qp": PaperQP}


def make_controller(name: str = "paper", **options) -> Controller:
    """A controller by name (:data:`CONTROLLERS`), with ``options`` setting its fields
    (``make_controller("paper-2006", soft_start=True)``, ``make_controller("qp", iterations=16)``).

    Raises:
      ValueError: for an unknown name or option, naming what is known.
    """
    if name not in _FACTORIES:
        raise ValueError(f"controller {name!r}: expected one of {CONTROLLERS} (or module:attribute for your own)")
    known = {f.name for f in dataclasses.fields(_CLASSES[name])}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"make_controller({name!r}): unknown options {unknown}; expected some of {sorted(known)}")
    return _FACTORIES[name](**options)


def _import_attribute(spec: str):
    target, _, attribute = spec.rpartition(":")
    if not target or not attribute:
        raise ValueError(f"controller {spec!r}: expected a name of {CONTROLLERS} or 'module:attribute'")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise ValueError(f"controller {spec!r}: file {target} not found")
        module_name = f"_jaxmobman_user_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(module_name)
        if module is None:
            loader_spec = importlib.util.spec_from_file_location(module_name, path)
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[module_name] = module
            loader_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise ValueError(f"controller {spec!r}: cannot import {target!r} ({exc})") from None
    if not hasattr(module, attribute):
        raise ValueError(f"controller {spec!r}: {target} has no attribute {attribute!r}")
    return getattr(module, attribute)


def load_controller(spec: str, **options) -> Controller:
    """:func:`make_controller` for a known name; otherwise ``"module:attribute"`` or
    ``"file.py:attribute"`` naming a controller instance, or a class or function returning one
    (called with ``options``). The result is checked against :class:`Controller`."""
    if spec in _FACTORIES:
        return make_controller(spec, **options)
    obj = _import_attribute(spec)
    if isinstance(obj, type) or (callable(obj) and not hasattr(obj, "step")):
        try:
            obj = obj(**options)
        except TypeError as exc:
            raise ValueError(
                f"controller {spec!r}: calling it failed ({exc}); expected a controller instance, or a class or "
                "function returning one"
            ) from None
    elif options:
        raise ValueError(f"controller {spec!r} is an instance: options {sorted(options)} cannot be applied")
    check_controller(obj)
    return obj


def controller_label(controller) -> str:
    """A short name for tables: the registry name of a built-in controller, else its class."""
    if isinstance(controller, PaperController):
        if controller == PaperController():
            return "paper"
        if controller == PaperController.original():
            return "paper-2006"
        return "paper (custom)"
    if isinstance(controller, WholeBodyQP):
        return "qp"
    if isinstance(controller, PaperQP):
        return "paper-qp"
    return type(controller).__name__


def _plain(value):
    """A JSON-ready view of a controller option (dataclasses by their class and fields)."""
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            "class": type(value).__name__,
            **{f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)},
        }
    return repr(value)


def controller_record(controller) -> dict:
    """What ``summary.json`` says of a controller: its name (:func:`controller_label`), class,
    every option and the names of its constraints."""
    cls = type(controller)
    record = {"name": controller_label(controller), "class": f"{cls.__module__}.{cls.__qualname__}"}
    if dataclasses.is_dataclass(controller):
        record.update({f.name: _plain(getattr(controller, f.name)) for f in dataclasses.fields(controller)})
    record["constraints"] = list(constraint_names(controller))
    return record


__all__ = [
    "CONTROLLERS",
    "Controller",
    "PaperController",
    "PaperQP",
    "QPState",
    "WholeBodyQP",
    "check_controller",
    "constraint_names",
    "controller_label",
    "controller_record",
    "load_controller",
    "make_controller",
    "solve_task_qp",
]
