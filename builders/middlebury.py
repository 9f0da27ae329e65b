"""Ground truth of the Middlebury multi-view sets (``*_par.txt``; Seitz et al., CVPR 2006).

One line per image after the count: ``name k11..k33 r11..r33 t1 t2 t3`` with ``x ~ K [R | t] X``
(world to camera, OpenCV camera axes, pixels with the origin at the top-left corner), so ``R`` is
directly comparable with COLMAP's ``cam_from_world`` rotation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np


def read_par(folder: "str | Path") -> Tuple[Path, List[str], Dict[str, np.ndarray], Dict[str, np.ndarray]]:
    """``(folder, names sorted, K per name (3×3), R per name (3×3))`` of the folder's ``*_par.txt``."""
    folder = Path(folder)
    pars = sorted(folder.glob("*_par.txt"))
    if not pars:
        raise FileNotFoundError(f"{folder}: no *_par.txt ground-truth file")
    names, Ks, Rs = [], {}, {}
    for n, line in enumerate(pars[0].read_text().splitlines()[1:], 2):
        v = line.split()
        if not v:
            continue
        if len(v) != 22:
            raise ValueError(f"{pars[0]}:{n}: expected a name and 21 numbers, got {len(v)} fields")
        nums = np.array(v[1:], dtype=float)
        names.append(v[0])
        Ks[v[0]], Rs[v[0]] = nums[:9].reshape(3, 3), nums[9:18].reshape(3, 3)
    return folder, sorted(names), Ks, Rs
