"""What ``acciturn info`` prints about a release: :func:`release_summary`.

Below the command line, so that other commands and the builders (``builders.calibrate``) print
the same summary without importing :mod:`acciturn_data.cli`.
"""

from __future__ import annotations

__all__ = ["WELL_CALIBRATED_DEG", "release_summary"]

# the calibration error (degrees) below which `acciturn info` calls a clip well calibrated: the
# paper's threshold, and the default max_cali_err of stage 2
WELL_CALIBRATED_DEG = 7.0


def release_summary(source: str) -> str:
    """What ``acciturn info`` prints about release ``source``: name and version, counts per
    split, clips by status and, when calibrated, the histogram of the calibration errors."""
    from collections import Counter

    import numpy as np

    from .loader import open_release

    release = open_release(source)
    m = release.manifest
    parent = m.get("parent")
    lines = [f"{m['name']} {m['version']} (schema {m['schema_version']}, written by acciturn-data {m['library_version']})",
             f"calibrated: {m['calibrated']}   categories: {', '.join(m['categories']) or '-'}"
             + (f"   parent: {parent['name']} {parent['version']}" if parent else ""),
             f"{'split':<8}{'videos':>8}{'samples':>10}{'shards':>8}"]
    lines += [f"{split:<8}{info['videos']:>8}{info['samples']:>10}{info['shards']:>8}" for split, info in m["splits"].items()]
    statuses = Counter(release.videos.column("status").to_pylist())
    lines.append("clips by status: " + ", ".join(f"{s}={statuses[s]}" for s in sorted(statuses)))
    if m["calibrated"]:
        from .baseline.calibrate import cali_err_histogram

        hist = cali_err_histogram(release)
        lines.append(f"calibration error per clip (deg; < {WELL_CALIBRATED_DEG:g} is well calibrated, the default "
                     "max_cali_err of stage 2; > 25 usually a front/back confusion):")
        lines += [f"  [{lo:>3}, {hi:>3})  {n:>5}  {'#' * int(n)}" for lo, hi, n in zip(hist.edges[:-1], hist.edges[1:], hist.counts)]
        not_calibrated = int(np.isnan(hist.errors).sum())
        if not_calibrated:
            lines.append(f"  clips not calibrated (NaN): {not_calibrated}")
        lines.append(f"  clips with cali_err_deg <= {WELL_CALIBRATED_DEG:g}: {hist.at_most(WELL_CALIBRATED_DEG)} "
                     f"of {len(hist.errors)}")
    return "\n".join(lines)
