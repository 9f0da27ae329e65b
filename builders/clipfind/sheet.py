"""Contact sheet of one video's proposals: a timeline (cuts, unstable stretches, tracked
stretches, proposed segments; seconds) and, per proposed segment, four frames spread over it with
the followed object's box, labelled with the segment's clip id, times and estimated turn."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np


def write_contact_sheet(path: "str | Path", title: str, duration_s: float, timeline: Dict[str, List[Any]],
                        rows: Sequence[Dict[str, Any]], thumbs: Sequence[Sequence[np.ndarray]], message: str) -> Path:
    """Write the PNG contact sheet to ``path`` (see the module docstring) and return the path."""
    from PIL import Image, ImageDraw

    tw = max((t.shape[1] for ts in thumbs for t in ts), default=112)
    th = max((t.shape[0] for ts in thumbs for t in ts), default=84)
    label_w, pad = 230, 4
    width = max(label_w + 4 * (tw + pad) + pad, 640)
    line_h = 56
    height = 40 + line_h + len(rows) * (th + pad) + pad + 10
    im = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    d.text((pad, 4), title[:110], fill=(0, 0, 0))
    d.text((pad, 18), message[:120], fill=(90, 90, 90))
    x0, x1, y = pad + 40, width - pad - 10, 40
    dur = max(duration_s, 1e-6)

    def x(t: float) -> int:
        return int(x0 + (x1 - x0) * min(max(t / dur, 0.0), 1.0))

    d.rectangle([x0, y + 8, x1, y + 44], outline=(180, 180, 180))
    for a, b in timeline.get("unstable", []):
        d.rectangle([x(a), y + 8, max(x(b), x(a) + 1), y + 44], fill=(230, 230, 230))
    for a, b in timeline.get("tracked", []):
        d.rectangle([x(a), y + 30, max(x(b), x(a) + 1), y + 36], fill=(120, 160, 230))
    for r in rows:
        d.rectangle([x(r["start"]), y + 14, max(x(r["end"]), x(r["start"]) + 1), y + 26], fill=(230, 80, 60))
    for t in timeline.get("cuts", []):
        d.line([x(t), y + 4, x(t), y + 48], fill=(0, 0, 0))
    d.text((pad, y + 12), "0 s", fill=(0, 0, 0))
    d.text((x1 - 30, y + 48), f"{duration_s:.0f} s", fill=(0, 0, 0))
    y += line_h
    for r, ts in zip(rows, thumbs):
        d.text((pad, y + 4), str(r["clip_id"])[:34], fill=(0, 0, 0))
        d.text((pad, y + 18), f"{r['start']:.2f}-{r['end']:.2f} s", fill=(0, 0, 0))
        d.text((pad, y + 32), f"turn {r['turn_deg']:.0f} deg, shot {r['shot']}", fill=(0, 0, 0))
        d.text((pad, y + 46), f"track stability {r['track_stability']:.2f}", fill=(0, 0, 0))
        for k, t in enumerate(ts[:4]):
            im.paste(Image.fromarray(t), (label_w + k * (tw + pad), y))
        y += th + pad
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.png")
    im.save(tmp)
    tmp.replace(path)
    return path
