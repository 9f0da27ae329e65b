"""SfM in a child process that dies with its parent: a native abort or a hang costs the clip,
not the build. The child's output (COLMAP's log) goes to ``<work>/colmap.log``."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import traceback
from dataclasses import asdict
from typing import Any, Dict, Optional

from .job import SfmJob, SfmResult


def _child(job: Dict[str, Any], parent_pid: int) -> None:
    from acciturn_data.atomic import write_atomic

    from ..process import die_with_parent
    from ..terminal import native_output_to
    from .run import run_sfm

    die_with_parent(parent_pid)
    sfm_job = SfmJob.from_dict(job)
    out = sfm_job.work / "sfm_result.json"
    try:
        with native_output_to(sfm_job.work / "colmap.log", append=True):  # COLMAP's log, not the build's terminal
            res = run_sfm(sfm_job)
    except Exception as exc:  # reported to the parent as the clip's failure reason
        res = SfmResult(False, f"SfM raised {type(exc).__name__}: {exc}", num_images=len(sfm_job.names))
        (sfm_job.work / "sfm_traceback.txt").write_text(traceback.format_exc())
    write_atomic(out, json.dumps(asdict(res)))


def run_sfm_isolated(job: SfmJob, timeout_s: Optional[float] = None) -> SfmResult:
    """:func:`builders.sfm.run.run_sfm` in a child process; a crash becomes a failed result, and
    so does a clip still running after ``timeout_s`` (default ``job.opts.time_budget_s``): the
    child is killed and the reason says "gave up: budget"."""
    timeout_s = job.opts.time_budget_s if timeout_s is None else timeout_s
    job.work.mkdir(parents=True, exist_ok=True)
    (job.work / "sfm_result.json").unlink(missing_ok=True)
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=_child, args=(job.to_dict(), os.getpid()))
    proc.start()
    proc.join(timeout_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
        return SfmResult(False, f"gave up: budget (SfM still running after {timeout_s:g} s; "
                                f"sfm.time_budget_s allows more)", num_images=len(job.names),
                         timings_s={"gave_up_after_s": float(timeout_s)})
    result = job.work / "sfm_result.json"
    if proc.exitcode != 0 or not result.exists():
        return SfmResult(False, f"SfM process died (exit code {proc.exitcode})", num_images=len(job.names))
    return SfmResult(**json.loads(result.read_text()))
