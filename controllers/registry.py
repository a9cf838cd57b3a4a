"""Controllers by name: ``register`` (a decorator), ``make`` and ``available``.

A factory is a class or function taking ``(model, **params)``.  ``make`` checks the
parameter names against the factory's signature, so a misspelt gain is an error
that lists what is allowed, never silently ignored.

Controllers from outside the lab are plug-ins, imported once per process:

- installed packages declare the entry-point group ``balance_lab.controllers``
  (``name = "package.module"``: importing the module registers its controllers;
  ``name = "package.module:Factory"``: the factory is registered as ``name``), loaded by
  :func:`load_entry_points` when :mod:`controllers` is imported;
- a module name or a ``.py`` file given by a study (``[study] plugins``) or by the CLI
  (``--plugin``) is imported by :func:`load_plugins`, in the driver and in every worker
  (the list travels in each case description).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable

from lab.core.models import MODEL_PARAMS, ROBOTS, make_model
from lab.core.plugins import is_plugin_file, load_plugins, resolve_plugin  # noqa: F401

_REGISTRY: dict[str, Callable] = {}
_DEFAULT_MODEL: dict[str, str] = {}


def register(name: str, *, default_model: str = "double_pendulum"):
    """Class or function decorator: ``@register("my_lqr")``.

    ``default_model`` names the ``lab`` model builder (``"double_pendulum"`` or
    ``"planar_biped"``) the controller is meant for; registry-wide tests and the
    CLI build that model for it.
    """

    if default_model not in MODEL_PARAMS and default_model not in ROBOTS:
        raise ValueError(
            f"default_model = {default_model!r} is not allowed: choose one of "
            f"{', '.join([*MODEL_PARAMS, *ROBOTS])}"
        )

    def deco(factory):
        old = _REGISTRY.get(name)
        if old is not None and old is not factory and _origin(old) != _origin(factory):
            raise ValueError(
                f"controller name {name!r} is already registered (by {'.'.join(_origin(old))})"
            )
        _REGISTRY[name] = factory
        _DEFAULT_MODEL[name] = default_model
        return factory

    return deco


def _origin(factory) -> tuple[str, str]:
    """(module, qualified name): a plug-in file imported again (another copy of it, or
    an edited one) replaces its own controllers; another module taking the name is an
    error."""
    return (getattr(factory, "__module__", "?"), getattr(factory, "__qualname__", "?"))


def default_model(name: str):
    """A fresh instance of the model ``name`` is meant for."""
    _factory(name)
    return make_model(_DEFAULT_MODEL[name])


def available() -> list[str]:
    """Registered controller names, sorted."""
    return sorted(_REGISTRY)


def parameters(name: str) -> dict[str, object]:
    """The parameters ``name`` accepts and their defaults.  A class whose ``__init__``
    passes ``**kwargs`` on to its base class also accepts the base's parameters, so a
    variant names only what it adds (``controllers.copr_hip`` does this)."""
    return _parameters(_factory(name))


def _parameters(factory) -> dict[str, object]:
    sig = inspect.signature(factory)
    own = {
        p.name: p.default
        for i, p in enumerate(sig.parameters.values())
        if i > 0 and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    forwards = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    if forwards and inspect.isclass(factory):
        base = next((b for b in factory.__mro__[1:] if "__init__" in vars(b)), object)
        if base is not object:
            return {**_parameters(base), **own}
    return own


def _factory(name: str):
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"controller = {name!r} is not registered; available: {', '.join(available())}"
        ) from None


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_like_default(name: str, key: str, value, default) -> None:
    """A parameter whose default is a bool, a number, a string or a tuple of numbers
    must be one too (a tuple: as many finite numbers), else a ``ValueError`` naming it."""
    if isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, want = _is_number(value) and math.isfinite(value), "a finite number"
    elif isinstance(default, str):
        ok, want = isinstance(value, str), "a string"
    elif isinstance(default, tuple) and default and all(_is_number(x) for x in default):
        ok = (
            isinstance(value, (list, tuple))
            and len(value) == len(default)
            and all(_is_number(x) and math.isfinite(x) for x in value)
        )
        want = f"{len(default)} finite numbers"
    else:
        return
    if not ok:
        raise ValueError(
            f"{key} = {value!r} is not allowed for controller {name!r}: it must be {want}"
        )


def make(name: str, model, **params):
    """Build controller ``name`` for ``model``.  On a robot that names the controller it
    is ``driven_by`` (TALOS: ``"wholebody"``), any other controller of the registry is
    its template: ``make("copr", talos)`` is ``make("wholebody", talos, template="copr",
    template_params=params)``."""
    driver = getattr(model, "driven_by", None)
    if driver is not None and name != driver:
        _factory(name)  # an unknown name is named as such
        return make(driver, model, template=name, template_params=params or None)
    factory = _factory(name)
    allowed = parameters(name)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {unknown} for controller {name!r}; "
            f"allowed: {', '.join(allowed) or '(none)'}"
        )
    for k, v in params.items():
        _check_like_default(name, k, v, allowed[k])
    try:
        ctrl = factory(model, **params)
    except (TypeError, ValueError, ArithmeticError, IndexError, KeyError) as err:
        # A parameter whose default gives no type (None: a matrix, an option) can still
        # be wrong in a way the factory only finds by using it: say which were given.
        if not params or (isinstance(err, ValueError) and any(k in str(err) for k in params)):
            raise
        given = ", ".join(f"{k} = {v!r}" for k, v in params.items())
        raise ValueError(f"controller {name!r} with {given} is not allowed: {err}") from None
    if not hasattr(ctrl, "name"):
        try:
            ctrl.name = name
        except AttributeError:
            pass
    return ctrl


# --- plug-ins ------------------------------------------------------------------------

ENTRY_POINT_GROUP = "balance_lab.controllers"
_ENTRY_POINTS_LOADED = False


def load_entry_points() -> list[str]:
    """Load the installed plug-ins of the entry-point group ``balance_lab.controllers``
    (once per process); return their names.  One that fails to load is a
    ``ValueError`` naming the entry point, its module and the reason."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return []
    from importlib.metadata import entry_points

    names = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
        except Exception as err:  # noqa: BLE001 - any failure of foreign code is reported
            raise ValueError(
                f"plugin {ep.value!r} (entry point {ep.name!r} of {ENTRY_POINT_GROUP}) failed "
                f"to import: {type(err).__name__}: {err}"
            ) from None
        if callable(obj) and not inspect.ismodule(obj) and ep.name not in _REGISTRY:
            register(ep.name)(obj)
        names.append(ep.name)
    _ENTRY_POINTS_LOADED = True  # only when all loaded: a broken plug-in fails every time
    return names
