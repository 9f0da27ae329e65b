"""A killed build leaves no process behind: pool workers and SfM children die with their parent."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")


def _descendants(pid: int) -> set:
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), set()).add(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), ()):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG are Linux's")
@pytest.mark.parametrize("workers", [1, 2])
def test_killed_build_leaves_no_children(tmp_path, workers):
    recipe = tmp_path / "r.json"
    recipe.write_text(json.dumps({"name": "kill", "version": "0.1.0", "config": {"crop_size": 128, "sfm": {"num_threads": 1}},
                                  "synthetic": [{"clip_id": f"c{k}", "mesh": "box", "texture": "photo:chelsea",
                                                 "frames": 60, "image_size": 160, "seed": k} for k in range(2)]}))
    proc = subprocess.Popen([sys.executable, "-m", "acciturn_data.cli", "build", str(recipe), "--out", str(tmp_path / "out"),
                             "--workers", str(workers)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and not list((tmp_path / "out.work").glob("*/sfm/database.db")):
        time.sleep(0.1)
    assert list((tmp_path / "out.work").glob("*/sfm/database.db")), "SfM never started"
    tree = _descendants(proc.pid)
    assert tree, "the build has no child processes to test with"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in tree):
        time.sleep(0.2)
    assert not [p for p in tree if _alive(p)]
