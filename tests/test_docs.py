"""Examples that cannot rot: every ```python and ```sh block of README.md and docs/ is
run here, and the site builds with warnings as errors.

A block right after a ``<!-- no-test -->`` line is skipped (``make run``, a cluster's
set-up, a minutes-long study); the counts are checked by
:func:`test_the_examples_are_found_and_counted`.  A page's Python blocks run in order
in one namespace (a later block may use an earlier one's names), in a temporary
folder; its shell blocks run in ``bash -euo pipefail`` in a temporary folder holding a
copy of ``docs/examples``, with this interpreter's ``bin`` first on ``PATH`` (its
``balance-lab``) and the source tree first on ``PYTHONPATH``.  A line
``--8<-- "path"`` (a MkDocs snippet) is replaced by the file it names, as the site
renders it.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

from controllers import registry

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SKIP_MARK = "<!-- no-test -->"
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w-]*)\s*$")
SNIPPET = re.compile(r'^\s*--8<--\s+"(?P<path>[^"]+)"\s*$')
LANGS = {"python": "python", "sh": "sh", "bash": "sh", "shell": "sh"}


@dataclass
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str  # "python", "sh" or another fence language
    code: str
    skipped: bool


def blocks(page: Path) -> list[Block]:
    """The fenced code blocks of a Markdown page (indented ones in lists too)."""
    lines = page.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m or not m["lang"]:
            i += 1
            continue
        indent, start = m["indent"], i
        body = []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            body.append(lines[i])
            i += 1
        prev = next((ln.strip() for ln in reversed(lines[:start]) if ln.strip()), "")
        code = textwrap.dedent("\n".join(body)) if indent else "\n".join(body)
        out.append(Block(page, start + 1, m["lang"], _snippets(code) + "\n", prev == SKIP_MARK))
        i += 1
    return out


def _snippets(code: str) -> str:
    lines = []
    for ln in code.splitlines():
        m = SNIPPET.match(ln)
        lines.append((ROOT / m["path"]).read_text() if m else ln)
    return "\n".join(lines)


def runnable(lang: str) -> list[tuple[Path, list[Block]]]:
    out = []
    for page in PAGES:
        bs = [b for b in blocks(page) if LANGS.get(b.lang) == lang and not b.skipped]
        if bs:
            out.append((page, bs))
    return out


def _id(item) -> str:
    return item[0].relative_to(ROOT).as_posix()


@pytest.fixture
def clean_registry():
    """The lab's own controllers only, as a reader has them (another test may have
    loaded a plug-in of the same name), and what the blocks register undone after."""
    before = (dict(registry._REGISTRY), dict(registry._DEFAULT_MODEL))
    for name, factory in before[0].items():
        if not getattr(factory, "__module__", "").startswith("controllers."):
            registry._REGISTRY.pop(name)
            registry._DEFAULT_MODEL.pop(name)
    yield
    registry._REGISTRY.clear()
    registry._REGISTRY.update(before[0])
    registry._DEFAULT_MODEL.clear()
    registry._DEFAULT_MODEL.update(before[1])


@pytest.mark.parametrize("item", runnable("python"), ids=_id)
def test_python_examples_run(item, tmp_path, monkeypatch, clean_registry):
    page, bs = item
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__"}  # as `python example.py` runs it
    for b in bs:
        where = f"{page.relative_to(ROOT)}:{b.line}"
        try:
            exec(compile(b.code, where, "exec"), namespace)
        except Exception as err:  # noqa: BLE001 - say which block failed
            pytest.fail(f"the Python example at {where} fails: {type(err).__name__}: {err}")


@pytest.mark.parametrize("item", runnable("sh"), ids=_id)
def test_shell_examples_run(item, tmp_path):
    page, bs = item
    shutil.copytree(ROOT / "docs" / "examples", tmp_path / "docs" / "examples")
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    for b in bs:
        where = f"{page.relative_to(ROOT)}:{b.line}"
        proc = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", b.code],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, (
            f"the shell example at {where} exits {proc.returncode}:\n{b.code}\n"
            f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        )


def test_the_examples_are_found_and_counted(capsys):
    counts = {"python": [0, 0], "sh": [0, 0]}  # [run, skipped]
    for page in PAGES:
        for b in blocks(page):
            lang = LANGS.get(b.lang)
            if lang:
                counts[lang][b.skipped] += 1
    summary = ", ".join(f"{k}: {r} run, {s} skipped" for k, (r, s) in counts.items())
    with capsys.disabled():
        print(f"\ndocs examples: {summary}")
    # The pages hold more than this many runnable examples; fewer means the extraction
    # broke (a changed fence style), not that the docs lost them.
    assert counts["python"][0] >= 8 and counts["sh"][0] >= 5, summary
    readme = [b for b in blocks(ROOT / "README.md") if LANGS.get(b.lang)]
    assert any(not b.skipped for b in readme), "README.md has no tested example"


def test_no_test_marks_only_precede_code_blocks():
    for page in PAGES:
        lines = page.read_text().splitlines()
        for i, ln in enumerate(lines):
            if ln.strip() == SKIP_MARK:
                nxt = next((x for x in lines[i + 1 :] if x.strip()), "")
                assert FENCE.match(nxt), f"{page.name}:{i + 1}: {SKIP_MARK} before no block"


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    if importlib.util.find_spec("mkdocs") is None:  # part of `make test`: never skipped
        pytest.fail("the docs packages are missing: pip install -e '.[test]'")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert (tmp_path / "site" / "controllers" / "copr" / "index.html").exists()
