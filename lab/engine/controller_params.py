"""The ``[[controller]]`` entries of a study: read, checked against the registry, and
resolved into the parameters a controller is built with.

:func:`read_controllers` is the schema's reader (a section like those of
:mod:`lab.engine.sections`); :func:`check_controllers` needs the controller registry
and builds each controller once on the study's model (so it needs CasADi):
:func:`lab.engine.study.load` runs it with ``runnable=True``, so that its mistakes are
reported with the schema's, in one ``ValueError``.
"""

from __future__ import annotations

import itertools
import math

from lab.core.models import model_params
from lab.core.paper import paper_data
from lab.engine.checks import MAX_GRID_POINTS, Errors, Table, table_params
from lab.engine.spec import ControllerSpec, ModelSpec, Params, Study, freeze, params_dict, thaw


def check_runnable(study: Study) -> dict[tuple[str, str], str]:
    """Controllers registered, their parameter names known and their values accepted
    (each is built once on the study's model), else a ``ValueError`` naming each
    missing controller or bad key and the file.  Returns each (name, variant)'s kind,
    ``"continuous"`` or ``"sampled"``; a study loaded with ``runnable=True`` was checked
    then, and its kinds are returned without building the controllers again."""
    if study.controller_kinds:
        import controllers

        controllers.load_plugins(study.plugins)
        return dict(study.controller_kinds)
    errors = Errors(study.path)
    kinds = check_controllers(study, errors)
    errors.raise_if_any()
    return kinds


def check_controllers(
    study: Study, errors: Errors, build: bool = True
) -> dict[tuple[str, str], str]:
    """:func:`check_runnable`'s checks, each mistake added to ``errors`` (with the
    schema's, by :func:`lab.engine.study.from_dict`); returns the kinds of the
    controllers that passed.  ``build=False`` checks the names only (registered
    controllers, known parameters), for a study whose model cannot be built."""
    import controllers

    try:
        controllers.load_plugins(study.plugins)
    except ValueError as err:
        errors.add(f"{study.path}: [study] plugins: {err}")
        return {}
    registered = set(controllers.available())
    missing = sorted({c.name for c in study.controllers} - registered)
    if missing:
        errors.add(
            f"{study.path}: study {study.name!r} needs controller(s) {', '.join(missing)}, "
            f"which {'is' if len(missing) == 1 else 'are'} not registered; "
            f"available: {', '.join(controllers.available())}"
        )
    known = [c for c in study.controllers if c.name in registered]
    named = []
    for c in known:
        allowed = controllers.parameters(c.name)
        unknown = [k for k, _ in c.params if k not in allowed]
        if unknown:
            errors.add(
                f"{study.path}: [[controller]] {c.name!r} params.{', params.'.join(unknown)} "
                f"{'is not a parameter' if len(unknown) == 1 else 'are not parameters'} of "
                f"{c.name!r}; allowed: {', '.join(allowed)}"
            )
        else:
            named.append(c)
    if not build:
        return {}
    from lab.core.models import build_model

    model = build_model(_model_params(study.model))
    kinds = {}
    for c in named:
        try:
            ctrl = controllers.make(c.name, model, **resolved_controller_params(study, c))
        except (TypeError, ValueError) as err:
            errors.add(
                f"{study.path}: [[controller]] {c.name!r} variant {c.variant!r} params: {err}"
            )
            continue
        kinds[(c.name, c.variant)] = getattr(ctrl, "kind", "continuous")
    return kinds


def _model_params(spec: ModelSpec):
    return model_params(spec.builder, params_dict(spec.params))


def resolved_controller_params(study: Study, c: ControllerSpec) -> dict:
    """The controller's parameters as built, every default written out (so that two
    descriptions of the same controller are one case, and a case records what ran).

    The study's foot (``[failure] foot_m``) is passed to every controller that takes
    ``foot_m`` and does not set it, so a controller and the failure check always agree
    on the foot."""
    import controllers

    given = params_dict(c.params)
    params = {}
    for k, default in controllers.parameters(c.name).items():
        plain = _json_plain(default)
        if plain is not _NOT_JSON:
            params[k] = plain
    for k, v in given.items():
        # 1 and 1.0 are one gain: an integer where the default is a float becomes a float.
        if isinstance(params.get(k), float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        params[k] = v
    if "foot_m" in controllers.parameters(c.name) and "foot_m" not in given:
        params["foot_m"] = list(params_dict(study.failure)["foot_m"])
    delay = latency_delay_periods(study, c)
    if delay is not None:
        params["delay_periods"] = delay
    return params


def latency_delay_periods(study: Study, c: ControllerSpec) -> int | None:
    """The ``delay_periods`` a controller that has the parameter gets when the study
    declares a latency (``[timing] latency``) and the controller does not set it: the
    latency in whole control periods of its ``period_s`` (``"one_period"``: 1; seconds:
    rounded to the nearest whole period), so that it compensates what the study
    declares.  None when nothing is filled in (no latency, the parameter set, or no
    such parameter)."""
    import controllers

    if study.timing is None or study.timing.latency == "ideal":
        return None
    allowed = controllers.parameters(c.name)
    if "delay_periods" not in allowed or "delay_periods" in dict(c.params):
        return None
    latency = study.timing.latency
    if latency == "one_period":
        return 1
    period = dict(c.params).get("period_s", allowed.get("period_s"))
    if not isinstance(period, (int, float)) or not period > 0:
        return None
    return max(0, math.floor(float(latency) / float(period) + 0.5))  # half a period up


_NOT_JSON = object()


def _json_plain(value):
    """``value`` as JSON-able data (tuples become lists), or ``_NOT_JSON``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        out = [_json_plain(v) for v in value]
        return _NOT_JSON if any(v is _NOT_JSON for v in out) else out
    return _NOT_JSON


# --- the [[controller]] entries ------------------------------------------------------


def read_controllers(top: Table, model: ModelSpec) -> tuple[ControllerSpec, ...]:
    """``[[controller]]`` entries, each expanded over its sweep; (name, variant) unique."""
    file = top.file
    ctrl_list = top.get("controller", [])
    if not isinstance(ctrl_list, list) or not ctrl_list:
        raise ValueError(f"{file}: [[controller]] is missing: a study needs at least one")
    paper = paper_data()
    out = []
    for i, entry in enumerate(ctrl_list):
        try:
            out.extend(_controllers(entry, i, file, paper, is_fig4(model)))
        except ValueError as err:
            top.errors.add(str(err))
    seen = set()
    for c in out:
        if (c.name, c.variant) in seen:
            top.errors.add(
                f"{file}: [[controller]] {c.name!r} variant {c.variant!r} appears twice; "
                "give each entry a distinct variant"
            )
        seen.add((c.name, c.variant))
    return tuple(out)


def is_fig4(model: ModelSpec) -> bool:
    """Is this the Fig. 4 model, the one the paper's published impulses are for?"""
    p = params_dict(model.params)
    fig4 = {"m1": 35.0, "m2": 35.0, "L1": 1.0, "L2": 1.0}
    return model.builder == "double_pendulum" and all(p.get(k, v) == v for k, v in fig4.items())


def _controllers(entry, i: int, file: str, paper: dict, fig4: bool = True) -> list[ControllerSpec]:
    t = Table(entry, f"[[controller]] #{i + 1} ", file)
    name = t.get("name", None, str)
    if not name:
        raise t.err("name", "is missing: name a registered controller")
    t.where = f"[[controller]] {name!r} "
    variant = t.get("variant", None, str)
    params = table_params(t, "params")
    paper_key = t.get("paper", None, str)
    sweep = t.get("sweep", {}, dict)
    t.finish()
    if paper_key is not None and paper_key not in paper.get("max_impulse", {}):
        raise t.err(
            "paper",
            f"= {paper_key!r} is not allowed: data/paper.toml has "
            f"{', '.join(paper.get('max_impulse', {}))}",
        )
    # the paper's numbers are for the Fig. 4 model: attach them by default only there
    if paper_key is None and fig4 and name in paper.get("max_impulse", {}):
        paper_key = name
    for k, values in sweep.items():
        if not isinstance(values, list) or not values:
            raise t.err(f"sweep.{k}", f"= {values!r} is not allowed: give a non-empty list")
        if k in dict(params):
            raise t.err(f"sweep.{k}", "is also in params: give it in one place")
    if math.prod(len(v) for v in sweep.values()) > MAX_GRID_POINTS:
        raise t.err("sweep", f"has more than {MAX_GRID_POINTS} combinations, which is not allowed")
    base = variant or ("default" if not params else _label(params))
    if not sweep:
        return [ControllerSpec(name, base, params, paper_key)]
    out = []
    for combo in itertools.product(*sweep.values()):
        extra = tuple(zip(sweep.keys(), (freeze(v) for v in combo)))
        label = _label(extra)
        out.append(
            ControllerSpec(
                name,
                label if base == "default" else f"{base},{label}",
                params + extra,
                paper_key,
            )
        )
    return out


def _label(params: Params) -> str:
    return ",".join(f"{k}={thaw(v)}" for k, v in params)
