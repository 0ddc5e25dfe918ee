"""Small hand-made CARMEN logs: ``flaser_log`` writes ODOM/FLASER lines over known poses,
``write_text_log`` stores text plain or gzip."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np


def flaser_poses(n: int) -> np.ndarray:
    t = np.arange(n)
    return np.column_stack([0.5 * t, 0.1 * t, np.radians(10.0) * t - 1.0])


def flaser_ranges(n_beams: int, k: int) -> np.ndarray:
    r = 2.0 + 0.01 * np.arange(n_beams) + 0.1 * k
    r[5] = 81.91  # a SICK no-return
    return r


def flaser_log(n: int = 6, beams: int = 180, odom_offset: float = 0.0, params: tuple[str, ...] = (),
                extra: tuple[str, ...] = ()) -> tuple[str, np.ndarray]:
    poses = flaser_poses(n)
    lines = ["# message formats defined: PARAM SYNC ODOM FLASER RLASER TRUEPOS"]
    lines += [f"PARAM {p} nohost 0" for p in params]
    for k, (x, y, th) in enumerate(poses):
        t = 10.0 + 2.5 * k
        lines.append(f"ODOM {x + odom_offset:.6f} {y:.6f} {th:.6f} 0.3 0.1 0 {t - 0.1:.6f} pippo {t - 0.1:.6f}")
        rs = " ".join(f"{v:.2f}" for v in flaser_ranges(beams, k))
        lines.append(f"FLASER {beams} {rs} {x:.6f} {y:.6f} {th:.6f} {x + odom_offset:.6f} {y:.6f} {th:.6f} "
                     f"{t:.6f} pippo {t:.6f}")
        lines.append("NEFF 30")
    lines += list(extra)
    return "\n".join(lines) + "\n", poses


def write_text_log(path: Path, text: str) -> Path:
    if path.name.endswith(".gz"):
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    return path
