"""Plug-ins: modules or ``.py`` files imported for what they register (controllers).

A plug-in is given as a module name (``my_controllers``, imported like any module) or
as a path to a ``.py`` file (imported once per process under a private module name).
:func:`resolve_plugin` makes a file's path absolute, so that a worker process started
anywhere on the machine finds it; :func:`load_plugins` imports them.  Registering the
controllers is the plug-in's business (``@controllers.register``); this module only
imports, and turns any failure into a ``ValueError`` naming the plug-in and the reason.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from collections.abc import Iterable
from pathlib import Path

_LOADED_FILES: dict[str, str] = {}  # resolved .py path -> module name, once per process


def is_plugin_file(spec: str) -> bool:
    """A plug-in given as a file (``my_controllers.py``, ``lib/ctrl.py``), not a module."""
    return spec.endswith(".py") or "/" in spec or "\\" in spec


def resolve_plugin(spec: str, base: str | Path | None = None) -> str:
    """A plug-in as a worker can import it anywhere: a module name unchanged, a ``.py``
    path made absolute (relative to ``base``, the study file's folder, or the current
    folder).  A file that does not exist is a ``ValueError``."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(
            f"plugin = {spec!r} is not allowed: it must be a module name or a .py path"
        )
    if not is_plugin_file(spec):
        return spec
    path = Path(spec).expanduser()
    if not path.is_absolute():
        path = Path(base or ".") / path
    path = path.resolve()
    if not path.is_file():
        raise ValueError(f"plugin {spec!r} failed to import: no such file {str(path)!r}")
    return str(path)


def load_plugins(specs: Iterable[str], base: str | Path | None = None) -> list[str]:
    """Import each plug-in (a module name or a ``.py`` path) once per process, so that
    the controllers it registers are available; return the resolved specs.  A plug-in
    that fails to import is a ``ValueError`` naming it and the reason."""
    out = []
    for spec in specs:
        spec = resolve_plugin(spec, base)
        try:
            if is_plugin_file(spec):
                _import_file(spec)
            else:
                importlib.import_module(spec)
        except Exception as err:  # noqa: BLE001 - any failure of foreign code is reported
            raise ValueError(
                f"plugin {spec!r} failed to import: {type(err).__name__}: {err}"
            ) from None
        out.append(spec)
    return out


def _import_file(path: str) -> None:
    if path in _LOADED_FILES:
        return
    # One module name per file stem: another copy of the same plug-in (a study in
    # another folder) replaces the first one's controllers instead of clashing.
    name = "_balance_lab_plugin_" + re.sub(r"\W", "_", Path(path).stem)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path} is not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    _LOADED_FILES[path] = name
