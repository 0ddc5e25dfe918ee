"""Static transforms: compose a ``/tf_static`` tree into ``T_body_sensor``.

Rotations are quaternions ``(x, y, z, w)`` handled by SciPy's ``Rotation`` (same order).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from mapreview.lazy import lazy_module
from mapreview.types import StaticTransform

if TYPE_CHECKING:
    from scipy.spatial import transform
else:
    transform = lazy_module("scipy.spatial.transform")

BODY_NAMES = ("base_link", "base_footprint", "body", "base", "base_frame")


def from_xyz_yaw(parent: str, child: str, values: list[float] | tuple[float, ...]) -> StaticTransform:
    """A transform from config ``[x, y, z, yaw_rad]`` (a 3-list means ``[x, y, yaw]``)."""
    v = [float(x) for x in values]
    if len(v) == 3:
        v = [v[0], v[1], 0.0, v[2]]
    if len(v) != 4:
        raise ValueError(f"expected [x, y, z, yaw] (4 numbers), got {len(v)}")
    q = transform.Rotation.from_euler("z", v[3]).as_quat()
    return StaticTransform(parent, child, np.array(v[:3]), np.asarray(q, float))


def identity(parent: str, child: str) -> StaticTransform:
    return StaticTransform(parent, child, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))


def _compose(a: StaticTransform, b: StaticTransform) -> StaticTransform:
    """``T_a.parent_b.child = T_a * T_b`` (requires ``a.child == b.parent``)."""
    ra, rb = transform.Rotation.from_quat(a.rotation_xyzw), transform.Rotation.from_quat(b.rotation_xyzw)
    t = a.translation_m + ra.apply(b.translation_m)
    return StaticTransform(a.parent, b.child, t, (ra * rb).as_quat())


def _inverse(a: StaticTransform) -> StaticTransform:
    r = transform.Rotation.from_quat(a.rotation_xyzw).inv()
    return StaticTransform(a.child, a.parent, -r.apply(a.translation_m), r.as_quat())


class TfTree:
    """The static transforms of a log; the last one wins for a repeated ``(parent, child)``."""

    def __init__(self, transforms: list[StaticTransform]) -> None:
        self.edges: dict[tuple[str, str], StaticTransform] = {}
        for t in transforms:
            self.edges[(t.parent, t.child)] = t
        self.parent_of = {c: p for (p, c) in self.edges}

    @property
    def frames(self) -> set[str]:
        return {f for e in self.edges for f in e}

    def root_of(self, frame: str) -> str:
        seen = {frame}
        while frame in self.parent_of and self.parent_of[frame] not in seen:
            frame = self.parent_of[frame]
            seen.add(frame)
        return frame

    def lookup(self, parent: str, child: str) -> StaticTransform | None:
        """``T_parent_child`` through the tree (edges walked either way), or None."""
        if parent == child:
            return StaticTransform(parent, child, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
        adj: dict[str, list[tuple[str, StaticTransform]]] = {}
        for (p, c), t in self.edges.items():
            adj.setdefault(p, []).append((c, t))
            adj.setdefault(c, []).append((p, _inverse(t)))
        prev: dict[str, tuple[str, StaticTransform]] = {}
        queue, seen = deque([parent]), {parent}
        while queue:
            f = queue.popleft()
            if f == child:
                break
            for g, t in adj.get(f, []):
                if g not in seen:
                    seen.add(g)
                    prev[g] = (f, t)
                    queue.append(g)
        if child not in prev:
            return None
        chain = []
        f = child
        while f != parent:
            f, t = prev[f][0], prev[f][1]
            chain.append(t)
        out = chain.pop()
        while chain:
            out = _compose(out, chain.pop())
        return out

    def body_frame(self, wanted: str, sensor_frame: str) -> str:
        """``wanted`` if the tree has it, else a usual body name, else the sensor's tree root."""
        frames = self.frames
        if wanted in frames:
            return wanted
        for name in BODY_NAMES:
            if name in frames:
                return name
        return self.root_of(sensor_frame)
