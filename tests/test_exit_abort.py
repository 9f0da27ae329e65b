"""Opening a release never aborts the interpreter at exit.

Parsing the index from Python-owned bytes with Arrow's thread pool made about half of fresh
processes end with exit 134 ("terminate called without an active exception") after all their
output: a pool thread released the bytes while the interpreter was finishing (see
``acciturn_data.loader.read_parquet_bytes``). Each run here is a fresh process that opens a
release and exits at once, the pattern that aborted.
"""

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

CODE = "import sys, acciturn_data; r = acciturn_data.open_release(sys.argv[1]); print(len(r.index))"


def _runs(release, n, workers):
    def one(_):
        res = subprocess.run([sys.executable, "-c", CODE, str(release)], capture_output=True, text=True, timeout=120)
        return res.returncode, res.stderr

    with ThreadPoolExecutor(workers) as pool:
        results = list(pool.map(one, range(n)))
    bad = [(rc, err.strip()[-200:]) for rc, err in results if rc != 0 or "terminate called" in err]
    assert not bad, f"{len(bad)} of {n} fresh processes failed: {bad[:3]}"


def test_ten_fresh_processes_open_a_release_and_exit_cleanly(release):
    _runs(release, 10, workers=1)  # one at a time: the timing in which the abort was most frequent


@pytest.mark.slow
def test_fifty_fresh_processes_open_a_release_and_exit_cleanly(release):
    _runs(release, 50, workers=2)
