"""Output files written atomically: into a temporary file beside the target, then
renamed over it (``os.replace``), so that a reader, or a run killed mid-write, never
leaves or sees half a file: the target is the old version or the new one.

A temporary file is named ``.<name>.<pid>-<random>.tmp<suffix>`` (the suffix kept,
so that e.g. matplotlib picks the format from it); one left by a killed writer is
removed by the next write into that folder (:func:`remove_stale`).

Atomic against a killed process, not against a power loss: nothing is fsynced.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

_TAG = ".tmp"


@contextlib.contextmanager
def replacing(path):
    """Yield a temporary path beside ``path``; when the block ends without an error,
    rename it to ``path``, else remove it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{_TAG}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_text(path, text: str) -> Path:
    """``Path(path).write_text(text)``, atomically."""
    with replacing(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_csv(path, frame, **kw) -> Path:
    """``frame.to_csv(path, **kw)``, atomically."""
    with replacing(path) as tmp:
        frame.to_csv(tmp, **kw)
    return Path(path)


def savefig(fig, path, **kw) -> Path:
    """``fig.savefig(path, **kw)``, atomically (the format from ``path``'s suffix)."""
    path = Path(path)
    with replacing(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or None, **kw)
    return path


def remove_stale(folder) -> list[Path]:
    """Remove the temporary files in ``folder`` whose writer process is gone."""
    removed = []
    for p in Path(folder).glob(f".*{_TAG}*"):
        try:
            pid = _pid(p.name)
        except ValueError:
            continue
        if not _alive(pid):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            removed.append(p)
    return removed


def _pid(name: str) -> int:
    """The writer's pid in ``.<name>.<pid>-<random>.tmp<suffix>``."""
    stem = name[: name.rindex(_TAG)]
    return int(stem.rsplit(".", 1)[1].split("-")[0])


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
