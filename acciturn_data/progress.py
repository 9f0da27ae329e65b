"""Progress bars of the long steps (build, train, calibrate, the demo, held-out rendering).

Every bar is a tqdm bar on stderr with a count, a rate and an ETA; stdout stays for results.
Bars show whether or not stderr is a terminal, so a run under ``make``, CI or ``| tee`` shows
its progress too: on a terminal a bar redraws in place (at most ten times a second), elsewhere
it writes a new state at most every :data:`LOG_INTERVAL_S` seconds (and always its first and
last), so a log stays short. ``ACCITURN_PROGRESS=0`` switches every bar off;
``ACCITURN_PROGRESS=1`` redraws at the terminal rate wherever stderr goes.

tqdm is imported on the first bar, not with this module.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Iterable, Optional

# seconds between two states of a bar written to something that is not a terminal
LOG_INTERVAL_S = 10.0


def enabled() -> bool:
    """False when ``ACCITURN_PROGRESS=0`` switches progress bars off."""
    return os.environ.get("ACCITURN_PROGRESS", "").strip().lower() not in ("0", "false", "no", "off")


def bar(iterable: Optional[Iterable[Any]] = None, *, desc: str, unit: str = "it", total: Optional[float] = None,
        disable: bool = False, **kwargs: Any) -> Any:
    """A tqdm bar on stderr over ``iterable`` (or updated by hand with ``total``), labelled
    ``desc``, counting ``unit``; ``disable`` (e.g. on ranks other than 0) or
    ``ACCITURN_PROGRESS=0`` make it a silent pass-through. Other keywords go to tqdm."""
    from tqdm import tqdm

    stream = sys.stderr
    forced = os.environ.get("ACCITURN_PROGRESS", "").strip() == "1"
    tty = forced or (hasattr(stream, "isatty") and stream.isatty())
    kwargs.setdefault("mininterval", 0.1 if tty else LOG_INTERVAL_S)
    if not tty:  # a log: fixed width, plain characters
        kwargs.setdefault("ncols", 100)
        kwargs.setdefault("ascii", True)
    return tqdm(iterable, desc=desc, unit=unit, total=total, file=stream, disable=disable or not enabled(),
                dynamic_ncols=tty, **kwargs)
