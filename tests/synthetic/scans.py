"""Laser worlds as point sets: ``room_walls`` is an asymmetric room with a pillar (scan matching
and scan loop closures)."""

from __future__ import annotations

import numpy as np


def room_walls(rng: np.random.Generator) -> np.ndarray:
    """Ordered points along the walls of an asymmetric room with a pillar, metres."""
    corners = np.array([[-3, -2], [5, -2], [5, 1], [2, 1], [2, 4], [-3, 4], [-3, -2]], float)
    pts = [np.linspace(a, b, int(np.linalg.norm(b - a) / 0.05), endpoint=False) for a, b in zip(corners[:-1], corners[1:], strict=True)]
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    pts.append(np.column_stack([0.5 + 0.3 * np.cos(ang), 1.0 + 0.3 * np.sin(ang)]))
    return np.vstack(pts) + rng.normal(0, 0.005, (sum(len(p) for p in pts), 2))
