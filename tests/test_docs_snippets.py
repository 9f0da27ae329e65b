"""Every Python and shell example of README.md and docs/*.md runs as written.

Rules (also stated in README.md):
- A fenced block tagged ``python``/``py`` is Python; ``shell``/``bash``/``sh``/``console`` is a
  shell script (``acciturn`` is the installed command). Untagged blocks and other tags (``json``,
  ``text``) are layouts or formats, not examples, and are not run.
- A block right after a ``<!-- no-run: REASON -->`` line is not run; the reason must say why it
  cannot run here (network, GPU, a full build, data we cannot ship).
- Names in the text that stand for a release are replaced: ``path/to/release`` by a fixture
  release (:func:`acciturn_data.testing.make_release`) and ``https://mirror/acciturn-cars`` by a
  real HTTP server on 127.0.0.1 serving that release.
- Per document, the Python blocks run first, in order, as one script, then the shell blocks in
  one ``bash -e``, both in the same scratch folder (the cache in it too).
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from acciturn_data.testing import make_release
from http_server import FileServer

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
PYTHON, SHELL = {"python", "py"}, {"shell", "bash", "sh", "console"}
FENCE = re.compile(r"^```([\w-]*)\s*$")
NO_RUN = re.compile(r"^<!--\s*no-run:\s*(.*?)\s*-->\s*$")


def blocks(path):
    """(language, code, no-run reason or None, line) of every fenced block of ``path``."""
    out, lines, i = [], path.read_text(encoding="utf-8").splitlines(), 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, lang = i, m.group(1).lower()
        j = i + 1
        while j < len(lines) and not lines[j].startswith("```"):
            j += 1
        prev = next((lines[k] for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        reason = NO_RUN.match(prev)
        out.append((lang, "\n".join(lines[start + 1 : j]), reason.group(1) if reason else None, start + 1))
        i = j + 1
    return out


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    rel = make_release(tmp_path_factory.mktemp("docs") / "release", videos=6, frames=6, seed=2, shard_target_bytes=1)
    with FileServer(rel) as srv:
        yield rel, srv.url


def test_no_run_markers_give_a_reason():
    for path in DOCS:
        for lang, _, reason, line in blocks(path):
            if reason is not None:
                assert len(reason) > 8, f"{path.name}:{line}: a no-run marker needs its reason"
                assert lang in PYTHON | SHELL, f"{path.name}:{line}: no-run on a block that would not run anyway"


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_snippets_run_as_written(path, served, tmp_path):
    rel, url = served
    runnable = [(lang, code) for lang, code, reason, _ in blocks(path) if reason is None and lang in PYTHON | SHELL]
    if not runnable:
        pytest.skip(f"{path.name} has no runnable block")

    def fill(code):
        return code.replace("https://mirror/acciturn-cars", url).replace("path/to/release", str(rel))

    env = dict(os.environ, ACCITURN_CACHE=str(tmp_path / "cache"), PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    for k in ("ACCITURN_SOURCE", "ACCITURN_OFFLINE", "HF_HUB_OFFLINE"):
        env.pop(k, None)
    python = "\n\n".join(fill(code) for lang, code in runnable if lang in PYTHON)
    if python:
        res = subprocess.run([sys.executable, "-c", python], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 0, f"{path.name}: Python blocks failed:\n{res.stderr[-3000:]}"
    shell = "\n".join(fill(code) for lang, code in runnable if lang in SHELL)
    if shell:
        res = subprocess.run(["bash", "-e", "-c", shell], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 0, f"{path.name}: shell blocks failed:\n{res.stdout[-1500:]}\n{res.stderr[-3000:]}"
