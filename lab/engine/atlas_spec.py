"""The atlas study's file (``studies/atlas/<name>.toml``), read with the study schema's
machinery (:mod:`lab.engine.checks`, and the readers of :mod:`lab.engine.sections` for
the sections it shares with every study: ``[model]``, ``[simulation]``, ``[failure]``).

Its keys and defaults are written once, in ``docs/study-schema.md`` (the atlas).  An
unknown key or a bad value is a mistake naming the file, the key, the value and what
is allowed, and every mistake of the file is reported in one ``ValueError``.  The
search of an atlas is on the fraction ``f`` of the kernel's extent along a ray
(:class:`AtlasSearchSpec`), not on an impulse.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lab.core.failure import FailureCriteria
from lab.core.paper import ROOT
from lab.engine import sections as R
from lab.engine.checks import Errors, Table, is_kind
from lab.engine.spec import ModelSpec, SearchSpec, SimulationSpec, freeze, params_dict
from lab.engine.study import read_toml

ATLAS_DIR = ROOT / "studies" / "atlas"
SLICES = ("push", "lean")
# kernel_ray keywords an atlas does not set in [kernel]: the ray and the model are the
# atlas's, the foot and the criteria come from [failure]
_KERNEL_FROM_ELSEWHERE = (
    "model",
    "direction",
    "foot",
    "criteria",
    "friction",
    "min_normal_N",
    "torso_above_horizontal",
)


@dataclass(frozen=True)
class AtlasSearchSpec:
    """``[search]`` of an atlas: the largest surviving start ``f s_K d`` along a ray,
    ``f`` a fraction of the kernel's extent ``s_K``, on ``[0, high_frac]`` to
    ``resolution_frac``, after ``probes`` evenly spaced coarse probes."""

    high_frac: float = 1.25
    resolution_frac: float = 0.01
    probes: int = 6

    def bisection(self) -> SearchSpec:
        """The grid :class:`lab.engine.search.Search` walks, whose bracket is named for
        an impulse: here its values are fractions of the kernel."""
        return SearchSpec(
            low_Ns=0.0,
            high_Ns=self.high_frac,
            resolution_Ns=self.resolution_frac,
            probes=self.probes,
        )


@dataclass(frozen=True)
class AtlasSpec:
    """An atlas study, as its TOML file declares it (see ``studies/atlas/atlas.toml``);
    ``model``, ``simulation`` and ``failure`` are the plain dicts of its cases."""

    name: str
    title: str
    description: str
    model: dict
    slices: tuple[str, ...]
    rays: int
    kernel: dict
    search: AtlasSearchSpec
    simulation: dict
    failure: dict
    controllers: tuple[str, ...]
    file: str = ""
    resolved: dict = field(default_factory=dict, repr=False)  # every default written out

    kind = "atlas"  # beside a TOML study's "search" | "grid" and a Python study's "python"

    @property
    def path(self) -> str:
        return self.file

    @property
    def foot(self) -> tuple[float, float]:
        return tuple(self.failure["foot_m"])

    @property
    def chain(self) -> bool:
        """``[kernel] chain`` (default true): one case per slice solves its rays in
        order, each warm-started from its neighbour (:func:`lab.analysis.kernel.kernel_rays`);
        false: one independent, cold case per ray."""
        return bool(self.kernel.get("chain", True))

    @property
    def kernel_params(self) -> dict:
        """The ``[kernel]`` keys that are :func:`lab.analysis.kernel.kernel_ray` keywords."""
        return {k: v for k, v in self.kernel.items() if k != "chain"}


def available() -> list[str]:
    """Names of the shipped atlas studies (``studies/atlas/*.toml``)."""
    return sorted(p.stem for p in ATLAS_DIR.glob("*.toml"))


def atlas_path(name_or_path) -> Path:
    """A shipped atlas's name (``atlas``) or a path to a TOML file."""
    p = Path(str(name_or_path))
    if p.suffix == ".toml":
        if not p.exists():
            raise ValueError(f"atlas study file {str(p)!r} does not exist")
        return p
    cand = ATLAS_DIR / f"{name_or_path}.toml"
    if not cand.exists():
        raise ValueError(
            f"atlas study {str(name_or_path)!r} is not defined; available: "
            f"{', '.join(available())}"
        )
    return cand


def is_atlas(name_or_path) -> bool:
    """True for a shipped atlas name or a TOML file with ``[study] kind = "atlas"`` (a
    file that cannot be read is no atlas: the study loader names its mistake)."""
    p = Path(str(name_or_path))
    if p.suffix == ".toml" and p.exists():
        try:
            study = read_toml(p).get("study", {})
        except ValueError:
            return False
        return isinstance(study, dict) and study.get("kind") == "atlas"
    return str(name_or_path) in available()


def load(name_or_path) -> AtlasSpec:
    """Load and check an atlas study; every mistake in one ``ValueError``."""
    path = atlas_path(name_or_path)
    return from_dict(read_toml(path), file=str(path), default_name=path.stem)


def from_dict(data: dict, file: str = "<dict>", default_name: str = "atlas") -> AtlasSpec:
    """Validate an atlas study given as a dict (the parsed TOML): every section is
    checked even after a mistake in another, as :func:`lab.engine.study.from_dict`."""
    errors = Errors(file)
    top = Table(data, "", file, errors)
    sec = errors.section
    name, title, description = sec(
        "study", _read_header, top, default_name, fallback=(default_name, default_name, "")
    )
    model = sec("model", R.read_model, top, fallback=ModelSpec())
    slices, rays = sec("atlas", _read_atlas, top, fallback=(SLICES, 36))
    kernel = sec("kernel", _read_kernel, top, fallback={})
    sim = sec("simulation", _read_simulation, top, fallback=SimulationSpec())
    failure = sec("failure", R.read_failure, top, fallback=freeze(FailureCriteria().as_dict()))
    search = sec("search", _read_search, top, fallback=AtlasSearchSpec())
    ctrls = sec("controller", _read_controllers, top, fallback=())
    top.finish()
    errors.raise_if_any()
    model_d = {"builder": model.builder, "params": params_dict(model.params)}
    sim_d = {"t_final_s": sim.t_final_s, "dt_s": sim.dt_s, "record_dt_s": sim.record_dt_s}
    failure_d = params_dict(failure)
    resolved = {
        "study": {"kind": "atlas", "name": name, "title": title, "description": description},
        "model": model_d,
        "atlas": {"slices": list(slices), "rays": rays},
        "kernel": dict(kernel),
        "simulation": {**sim_d, "note": sim.note},
        "failure": failure_d,
        "search": asdict(search),
        "controller": [{"name": c} for c in ctrls],
    }
    return AtlasSpec(
        name=name,
        title=title,
        description=description,
        model=model_d,
        slices=slices,
        rays=rays,
        kernel=kernel,
        search=search,
        simulation=sim_d,
        failure=failure_d,
        controllers=ctrls,
        file=file,
        resolved=resolved,
    )


def _read_header(top: Table, default_name: str) -> tuple[str, str, str]:
    """``[study]``: ``kind = "atlas"``, name, title, description."""
    s = top.table("study", "[study] ")
    kind = s.get("kind", None)
    if kind != "atlas":
        s.bad("kind", f"= {kind!r} is not allowed: an atlas study has kind = 'atlas'")
    name = s.get("name", default_name, str)
    title = s.get("title", default_name, str)
    description = s.get("description", "", str)
    s.finish()
    return name, title, description


def _read_atlas(top: Table) -> tuple[tuple[str, ...], int]:
    """``[atlas]``: the slices (of :data:`SLICES`) and the rays per slice (>= 4)."""
    a = top.table("atlas", "[atlas] ")
    slices = a.get("slices", list(SLICES), list)
    if not slices or not all(isinstance(x, str) and x in SLICES for x in slices):
        a.bad("slices", f"= {slices!r} is not allowed: a non-empty list of {', '.join(SLICES)}")
        slices = list(SLICES)
    if len(set(slices)) != len(slices):
        a.bad("slices", f"= {slices!r} is not allowed: each slice once")
    rays = a.number("rays", 36, integer=True)
    if rays < 4:
        a.bad("rays", f"= {rays!r} is not allowed: an integer >= 4")
    a.finish()
    return tuple(slices), rays


def _read_kernel(top: Table) -> dict:
    """``[kernel]``: ``chain`` (true) and keywords of :func:`lab.analysis.kernel.kernel_ray`
    (each of the kind of its default), kept as written: they are the kernel cases'."""
    from lab.analysis.kernel import kernel_ray

    k = top.table("kernel", "[kernel] ")
    params = inspect.signature(kernel_ray).parameters
    # every keyword an atlas may set is allowed, so that a misspelt one is named with them
    k.used.update({"chain"} | set(params) - set(_KERNEL_FROM_ELSEWHERE))
    out = {}
    for key, value in k.data.items():
        if key == "chain":
            out[key] = k.get(key, True, bool)
        elif key in params and key not in _KERNEL_FROM_ELSEWHERE:
            default = params[key].default
            if isinstance(default, (bool, int)):  # counts and switches: of their kind
                out[key] = k.get(key, default, type(default))
            elif isinstance(default, float) and not (is_kind(value, float) or is_kind(value, list)):
                k.get(key)
                k.bad(key, f"= {value!r} is not allowed: it must be a number (or one per joint)")
            else:
                out[key] = k.get(key)
    k.finish()
    return out


def _read_simulation(top: Table) -> SimulationSpec:
    """``[simulation]`` as every study's, on the lab's engine by its rule: the kernel is
    the lab's pinned-ankle model, judged by the paper's criteria."""
    sim = R.read_simulation(top)
    for key, value, only in (("engine", sim.engine, "lab"), ("criterion", sim.criterion, "rule")):
        if value != only:
            top.errors.add(
                f"{top.file}: [simulation] {key} = {value!r} is not allowed in an atlas "
                f"study: the kernel is the lab's model under the paper's rule; use {only!r}"
            )
    return sim


def _read_search(top: Table) -> AtlasSearchSpec:
    """``[search]``: the bracket ``[0, high_frac]`` (a whole multiple of
    ``resolution_frac``) and the coarse probes (between 2 and the grid's points)."""
    q = top.table("search", "[search] ")
    search = AtlasSearchSpec(
        high_frac=q.number("high_frac", 1.25, positive=True),
        resolution_frac=q.number("resolution_frac", 0.01, positive=True),
        probes=q.number("probes", 6, integer=True),
    )
    q.finish()
    r, high = search.resolution_frac, search.high_frac
    n = round(high / r)
    if not r < high:
        q.bad(
            "resolution_frac",
            f"= {r!r} is not allowed: it must lie in (0, high_frac = {high!r})",
        )
    elif abs(n * r - high) > 1e-9 * max(1.0, high):
        q.bad("high_frac", f"= {high!r} is not allowed: a whole multiple of resolution_frac")
    elif not 2 <= search.probes <= n + 1:
        q.bad(
            "probes",
            f"= {search.probes!r} is not allowed: it must lie in [2, {n + 1}] (the bracket "
            f"holds {n + 1} grid points)",
        )
    return search


def _read_controllers(top: Table) -> tuple[str, ...]:
    """``[[controller]]`` entries: ``name``, a registered controller, each once."""
    import controllers

    entries = top.get("controller", [])
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{top.file}: [[controller]] is missing: an atlas needs at least one")
    names = []
    for i, entry in enumerate(entries):
        t = Table(entry, f"[[controller]] #{i + 1} ", top.file, top.errors)
        name = t.get("name", None, str)
        t.finish()
        if name is None:
            t.bad("name", "is missing: name a registered controller")
        elif name not in controllers.available():
            t.bad(
                "name",
                f"= {name!r} is not allowed: it is not registered; available: "
                f"{', '.join(controllers.available())}",
            )
        elif name in names:
            t.bad("name", f"= {name!r} is not allowed: each controller once")
        else:
            names.append(name)
    return tuple(names)
