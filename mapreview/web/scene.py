"""The 3D scene of the review app: trajectories, projected scans, trees, loop closures.

:class:`MapScene` owns the scene nodes under stable names (``/map/traj/<name>/line``,
``/map/points/<name>/cloud``, ``/map/trees/discs``, ``/map/loops/<status>``, ``/timeline/...``)
so a redraw replaces a node instead of piling up new ones. It holds no review logic; the app
tells it what to draw.

Per-browser layers: the map nodes are the server's (drawn once for every browser); each
layer (:data:`LAYERS`) hangs below a group ``/map/<layer>`` that every browser creates in its
own scope (:func:`layer_groups`). viser renders a browser's own node of a name in place of the
server's and hides the children of a hidden node, so a browser's group decides whether that
browser sees the layer — B's toggles never reach A. A browser's own point style (colour by
time or height, point size) is a point cloud of the same name in its scope
(:meth:`MapScene.client_points`), which viser shows instead of the shared one. Every method may be called from any thread: one lock serializes them, so a handle
is never touched after another call replaced or removed it (viser raises on a removed handle).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Concatenate, ParamSpec, TypeVar

import numpy as np

from mapreview.geometry import compose, inverse, quat_from_yaw, transform_points, wrap_angle
from mapreview.lazy import lazy_module
from mapreview.web.plots import STATUS_COLOURS, TRAJ_COLOURS

if TYPE_CHECKING:
    import viser
else:
    viser = lazy_module("viser")

log = logging.getLogger(__name__)

#: at most this many points per projected-scan layer go to the browser
MAX_LAYER_POINTS = 50_000
#: keyframes per scan chunk; 0: each scan layer is one cloud in the world frame, sent whole
#: after every solve (the default: in software WebGL the page applies it as fast as chunks and
#: draws the first scene sooner, ``bench.bench_review_browser``). With N > 0 a chunk is one point
#: cloud in the frame of one of its keyframes, under a frame node at that keyframe's pose: after a
#: re-optimization the frames move (a pose each, a few bytes) and only a chunk whose keyframes
#: moved relative to each other by more than :data:`CHUNK_TOLERANCE_M` is sent again — 9–30 times
#: fewer bytes per decision, for a reviewer on a slow network.
SCAN_CHUNK_KEYFRAMES = 0
#: how far (m) a drawn scan point may be from where the newest poses put it before its chunk is sent again
CHUNK_TOLERANCE_M = 0.02
#: a frame, line or disc that moved less than this (m) is not sent again
MOVE_EPS_M = 1e-3
TREE_COLOUR = (150, 100, 50)  # a tree landmark in the solve: brown
REJECTED_TREE_COLOUR = (140, 60, 220)  # left out (moving, inconsistent, by the reviewer...): violet
#: the scans projected on each trajectory: muted tints of their own, never a trajectory's colour
POINT_COLOURS = {"frontend": (120, 175, 120), "window": (125, 150, 205), "global": (70, 70, 85)}
#: line widths (px): the lower a trajectory is drawn, the wider, so each stays visible as a band
TRAJ_THICKNESS = {"frontend": 10.0, "truth": 7.5, "window": 5.5, "global": 3.0}
POSE_COLOUR = (255, 200, 0)
#: the layers a browser can show or hide (its own choice): key -> label in the Layers tab
LAYERS = {
    "traj/frontend": "Trajectory front-end (green)", "traj/window": "Trajectory windowed (blue)",
    "traj/global": "Trajectory global / reviewed (red)", "traj/truth": "Trajectory ground truth (black)",
    "points/frontend": "Scans on front-end", "points/window": "Scans on windowed", "points/global": "Scans on reviewed",
    "trees": "Tree landmarks", "loops": "Loop closures",
}
#: what a browser shows when it connects
DEFAULT_VISIBLE = {key: key not in ("points/frontend", "points/window") for key in LAYERS}
DEFAULT_POINT_SIZE = 0.06


def colormap(values: np.ndarray, name: str = "viridis") -> np.ndarray:
    """``(N, 3)`` uint8 colours of ``values`` ``(N,)`` scaled to their range."""
    from matplotlib import colormaps

    v = np.asarray(values, float)
    lo, hi = (np.nanmin(v), np.nanmax(v)) if v.size else (0.0, 1.0)
    u = (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v)
    return (colormaps[name](u)[:, :3] * 255).astype(np.uint8)


def ground_hit(ray_origin: Sequence[float], ray_direction: Sequence[float], z0: float) -> np.ndarray | None:
    """Where a click's ray (viser's ``ray_origin``, ``ray_direction``, world frame) meets the
    horizontal plane ``z = z0``: ``(3,)``, or None for a ray parallel to it or pointing away."""
    o, d = np.asarray(ray_origin, float), np.asarray(ray_direction, float)
    if abs(d[2]) < 1e-9:
        return None
    t = (z0 - o[2]) / d[2]
    return o + d * t if t >= 0 else None


def _disc_mesh(height_m: float, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A unit-radius closed cylinder along z, ``height_m`` tall, centred on the origin:
    ``vertices`` ``(2S + 2, 3)``, ``faces`` ``(4S, 3)``."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a)])
    h = height_m / 2
    vertices = np.vstack([np.column_stack([ring, np.full(segments, -h)]), np.column_stack([ring, np.full(segments, h)]), [[0, 0, -h], [0, 0, h]]])
    k = np.arange(segments)
    n = (k + 1) % segments
    bottom_c, top_c = 2 * segments, 2 * segments + 1
    faces = np.vstack([
        np.column_stack([k, n, segments + n]), np.column_stack([k, segments + n, segments + k]),  # side
        np.column_stack([np.full(segments, bottom_c), n, k]), np.column_stack([np.full(segments, top_c), segments + k, segments + n]),  # caps
    ])
    return vertices.astype(np.float32), faces.astype(np.int32)


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _locked(method: Callable[Concatenate[MapScene, _P], _R]) -> Callable[Concatenate[MapScene, _P], _R]:
    """Run a MapScene method under the scene's lock."""

    @functools.wraps(method)
    def wrapper(self: MapScene, /, *args: _P.args, **kwargs: _P.kwargs) -> _R:
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


def _quat_wxyz(yaw: float) -> np.ndarray:
    x, y, z, w = quat_from_yaw(yaw)
    return np.array([w, x, y, z])


def _same(a: Any, b: Any) -> bool:
    """Equal content: float arrays within :data:`MOVE_EPS_M` (NaN where NaN), others exactly."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
            return False
        if a.dtype.kind == "f":
            return a is b or bool(np.allclose(a, b, rtol=0.0, atol=MOVE_EPS_M, equal_nan=True))
        return bool(np.array_equal(a, b))
    return bool(a == b)


def _rotation(wxyz: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = np.asarray(wxyz, float) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclasses.dataclass
class _Chunk:
    """Consecutive keyframes of a scan layer drawn as one cloud in the frame of ``anchor``."""

    points: slice  # its points in the layer's arrays
    first: int  # its first keyframe
    count: int  # how many keyframes
    anchor: int  # the keyframe whose pose its frame node takes; -1: the world frame, no frame node
    pose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # the frame's drawn pose (x, y, yaw)
    rel: np.ndarray | None = None  # (count, 3) the keyframes' poses in the frame its points were drawn with
    local: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.float32))  # (n, 3) its points in the frame
    reach: float = 0.0  # the largest distance (m) of a point from the frame's origin
    version: int = 0  # counts the clouds sent
    frame: Any = None
    cloud: Any = None


class _ScanLayer:
    """The display points of one scan layer (subsampled, in the keyframes' body frames) and its
    chunks as drawn."""

    def __init__(self, name: str, kf: np.ndarray, xy: np.ndarray, z: np.ndarray, z_kf: np.ndarray, chunks: list[_Chunk], *, body: bool, source: object = None) -> None:
        self.name, self.kf, self.xy, self.z, self.z_kf, self.chunks = name, kf, xy, z, z_kf, chunks
        self.body = body  # xy in the keyframes' body frames (else: in the world frame, drawn as given)
        self.source = source  # the array the points came from (a new one builds a new layer)
        self.chunk_keyframes = 0
        n_kf = int(kf.max()) + 1 if len(kf) else 0
        self.reach_kf = np.zeros(n_kf)  # per keyframe, the farthest point from the body origin (m)
        if len(kf):
            np.maximum.at(self.reach_kf, kf, np.hypot(xy[:, 0], xy[:, 1]))

    @staticmethod
    def _subsample(n: int) -> slice:
        return slice(None, None, max(1, int(np.ceil(n / MAX_LAYER_POINTS))))

    @classmethod
    def of_scans(cls, name: str, scans_body: np.ndarray, z_m: np.ndarray, chunk_keyframes: int) -> _ScanLayer:
        pts = np.asarray(scans_body, float)
        kf, beam = np.nonzero(np.isfinite(pts).all(-1))  # row-major: the order of project_scans
        step = cls._subsample(len(kf))
        kf, beam = kf[step], beam[step]
        z_kf = np.asarray(z_m, float).copy()
        n_kf = pts.shape[0]
        size = chunk_keyframes if chunk_keyframes > 0 else max(n_kf, 1)
        chunks = []
        for first in range(0, n_kf, size):
            count = min(size, n_kf - first)
            lo, hi = np.searchsorted(kf, [first, first + count])
            chunks.append(_Chunk(slice(int(lo), int(hi)), first, count, first + count // 2 if chunk_keyframes > 0 else -1))
        layer = cls(name, kf, pts[kf, beam], z_kf[kf].astype(np.float32), z_kf, chunks, body=True, source=scans_body)
        layer.chunk_keyframes = chunk_keyframes
        return layer

    @classmethod
    def of_world(cls, name: str, xyz_m: np.ndarray, keyframe: np.ndarray) -> _ScanLayer:
        step = cls._subsample(len(xyz_m))
        xyz = np.asarray(xyz_m, np.float32)[step]
        kf = np.asarray(keyframe, np.int64)[step]
        layer = cls(name, kf, xyz[:, :2].astype(float), xyz[:, 2].copy(), np.zeros(0), [_Chunk(slice(0, len(xyz)), 0, 0, -1)], body=False)
        layer.chunks[0].local = xyz
        return layer

    def frame_name(self, c: int) -> str:
        return f"/map/points/{self.name}/c{c:03d}"

    def cloud_name(self, c: int) -> str:
        ch = self.chunks[c]
        return f"{self.frame_name(c)}/cloud" if ch.anchor >= 0 else f"/map/points/{self.name}/cloud"

    def place(self, poses: np.ndarray | None) -> tuple[list[int], list[int]]:
        """Put the chunks on ``poses`` ``(K, 3)``: rebuild the points of a chunk whose keyframes
        moved relative to its frame by more than :data:`CHUNK_TOLERANCE_M` (or that is in the world
        frame), move the frame of one whose anchor moved. Returns the chunks to send again and the
        frames to move."""
        stale, moved = [], []
        for c, ch in enumerate(self.chunks):
            if not self.body:  # given in the world frame: sent as given
                ch.version += 1
                stale.append(c)
                continue
            assert poses is not None
            kfs = slice(ch.first, ch.first + ch.count)
            if ch.anchor < 0:  # one cloud in the world frame: projected and sent whole, always
                rel = poses[kfs]
                ch.pose = np.zeros(3)
            else:
                rel = compose(inverse(poses[ch.anchor]), poses[kfs])
            if ch.anchor < 0 or ch.rel is None or self._deviation(ch, rel) > CHUNK_TOLERANCE_M:
                k = self.kf[ch.points] - ch.first
                xy = self.xy[ch.points]
                c_, s_ = np.cos(rel[k, 2]), np.sin(rel[k, 2])
                x = c_ * xy[:, 0] - s_ * xy[:, 1] + rel[k, 0]
                y = s_ * xy[:, 0] + c_ * xy[:, 1] + rel[k, 1]
                ch.local = np.column_stack([x, y, self.z[ch.points]]).astype(np.float32)
                ch.reach = float(np.hypot(x, y).max()) if len(x) else 0.0
                ch.rel = rel
                ch.version += 1
                stale.append(c)
            if ch.anchor >= 0:
                new = np.asarray(poses[ch.anchor], float)
                d = new - ch.pose
                if (stale and stale[-1] == c) or np.hypot(d[0], d[1]) + abs(float(wrap_angle(d[2]))) * max(ch.reach, 1.0) > MOVE_EPS_M:
                    ch.pose = new.copy()
                    moved.append(c)
        return stale, moved

    def _deviation(self, ch: _Chunk, rel: np.ndarray) -> float:
        """How far (m) at most a point of the chunk is from where ``rel`` puts it, drawn with ``ch.rel``."""
        assert ch.rel is not None
        d = rel - ch.rel
        reach = self.reach_kf[ch.first:ch.first + ch.count] if len(self.reach_kf) >= ch.first + ch.count else np.zeros(ch.count)
        return float(np.max(np.hypot(d[:, 0], d[:, 1]) + np.abs(wrap_angle(d[:, 2])) * reach)) if ch.count else 0.0

    def remove(self) -> None:
        for ch in self.chunks:
            remove_node(ch.cloud)
            remove_node(ch.frame)
            ch.cloud = ch.frame = None


@dataclasses.dataclass
class _OwnLayer:
    """One browser's own clouds of a scan layer (its colouring or point size)."""

    client: Any
    layer: _ScanLayer
    colour_by: str
    point_size: float
    handles: dict[int, Any] = dataclasses.field(default_factory=dict)
    drawn: dict[int, tuple[int, str, float]] = dataclasses.field(default_factory=dict)  # chunk -> (version, colour_by, point size)
    removed: bool = False

    def remove(self) -> None:
        for h in self.handles.values():
            remove_node(h)
        self.handles.clear()
        self.drawn.clear()
        self.removed = True


class LayerCloud:
    """A drawn scan layer as one handle: the shared chunks (``own`` None) or one browser's own
    clouds of them. ``points``, ``colors`` read back what the scene nodes hold (``points`` in the
    world frame: each cloud's points through its frame's pose), ``visible`` and ``point_size`` set
    every chunk, ``remove()`` takes them away."""

    def __init__(self, layer: _ScanLayer, own: _OwnLayer | None, *, lock: threading.RLock | None = None) -> None:
        self.layer, self.own = layer, own
        self._lock = lock or threading.RLock()
        self._visible = True

    def _clouds(self) -> list[tuple[_Chunk, Any]]:
        if self.own is None:
            return [(ch, ch.cloud) for ch in self.layer.chunks if ch.cloud is not None]
        return [(self.layer.chunks[c], h) for c, h in sorted(self.own.handles.items())]

    @property
    def visible(self) -> bool:
        return self._visible

    @visible.setter
    def visible(self, visible: bool) -> None:
        with self._lock:
            self._visible = bool(visible)
            for ch, h in self._clouds():
                node = ch.frame if self.own is None and ch.frame is not None else h
                node.visible = self._visible

    @property
    def point_size(self) -> float:
        clouds = self._clouds()
        return float(clouds[0][1].point_size) if clouds else float("nan")

    @point_size.setter
    def point_size(self, size: float) -> None:
        with self._lock:
            for _, h in self._clouds():
                h.point_size = float(size)

    @property
    def points(self) -> np.ndarray:
        """``(N, 3)`` the drawn points in the world frame."""
        with self._lock:
            out = []
            for ch, h in self._clouds():
                pts = np.asarray(h.points, float)
                if ch.frame is not None:
                    pts = pts @ _rotation(ch.frame.wxyz).T + np.asarray(ch.frame.position, float)
                out.append(pts)
            return np.vstack(out) if out else np.zeros((0, 3))

    @property
    def colors(self) -> np.ndarray:
        """``(N, 3)`` uint8 the drawn points' colours."""
        with self._lock:
            out = [np.broadcast_to(np.asarray(h.colors, np.uint8), (len(h.points), 3)) for _, h in self._clouds()]
            return np.vstack(out) if out else np.zeros((0, 3), np.uint8)

    def remove(self) -> None:
        with self._lock:
            if self.own is not None:
                self.own.remove()
            else:
                self.layer.remove()


class MapScene:
    """Scene layers on a viser server. ``z_m`` ``(K,)`` is the keyframes' height (trajectories
    are drawn at it); ``stamp_ns`` ``(K,)`` for colouring by time."""

    def __init__(self, server: viser.ViserServer, stamp_ns: np.ndarray, z_m: np.ndarray) -> None:
        self.server = server
        self.stamp_ns = np.asarray(stamp_ns)
        self.z_m = np.asarray(z_m, float)
        self.visible: dict[str, bool] = {}
        self.point_size = DEFAULT_POINT_SIZE
        self.colour_by = "trajectory"
        self._layers: dict[str, _ScanLayer] = {}
        #: each browser's own clouds of a layer: (client id, layer) -> what was sent to it
        self._own: dict[tuple[int, str], _OwnLayer] = {}
        self._handles: dict[str, Any] = {}  # scene nodes by layer key (a scan layer: its LayerCloud)
        self._drawn: dict[str, tuple[Any, ...]] = {}  # what each node was drawn from (nothing is sent again for the same)
        self._tree_click: Callable[[int], None] | None = None
        self._tree_pick: Callable[[int, Any], None] | None = None
        self._tree_handles: list[viser.SceneNodeHandle] = []
        self._lock = threading.RLock()

    # ---------------------------------------------------------------------------- helpers
    def _set(self, key: str, handle: viser.SceneNodeHandle) -> None:
        self._handles[key] = handle
        if not self.visible.get(key, True):
            handle.visible = False

    def _unchanged(self, key: str, *content: Any) -> bool:
        """Whether node ``key`` was last drawn with this ``content`` (float arrays equal within
        :data:`MOVE_EPS_M`, anything else equal); records it as drawn when not."""
        old = self._drawn.get(key)
        present = bool(self._tree_handles) if key == "trees" else key in self._handles
        if old is not None and present and len(old) == len(content) and all(_same(a, b) for a, b in zip(old, content, strict=True)):
            return True
        self._drawn[key] = content
        return False

    @_locked
    def set_visible(self, key: str, visible: bool) -> None:
        self.visible[key] = visible
        if key == "trees":
            for h in self._tree_handles:
                h.visible = visible
        elif key in self._handles:
            self._handles[key].visible = visible

    @_locked
    def clear(self) -> None:
        for h in list(self._handles.values()) + self._tree_handles:
            remove_node(h)
        for layer in self._layers.values():
            layer.remove()
        for own in self._own.values():
            own.remove()
        self._handles.clear()
        self._tree_handles = []
        self._layers.clear()
        self._own.clear()
        self._drawn.clear()

    # ---------------------------------------------------------------------------- trajectories
    @_locked
    def trajectory(self, name: str, poses: np.ndarray, z_m: np.ndarray | None = None) -> None:
        """A polyline through ``poses`` ``(K, 3)`` in the trajectory's colour."""
        z = self.z_m if z_m is None else np.asarray(z_m, float)
        # drawn a little above the scan plane so the top view shows them over the points
        lift = {"frontend": 0.30, "truth": 0.45, "window": 0.60}.get(name, 0.75)  # reviewed on top, apart enough not to z-fight
        p = np.column_stack([poses[:, 0], poses[:, 1], z[: len(poses)] + lift])
        if len(p) < 2:
            return
        seg = np.stack([p[:-1], p[1:]], axis=1)
        key = f"traj/{name}"
        if self._unchanged(key, seg):
            return
        self._set(key, self.server.scene.add_line_segments(
            f"/map/traj/{name}/line", seg.astype(np.float32), TRAJ_COLOURS.get(name, (90, 90, 90)), thickness=TRAJ_THICKNESS.get(name, 4.0), thickness_units="screen"))

    # ---------------------------------------------------------------------------- points
    @_locked
    def scans(self, name: str, poses: np.ndarray, scans_body: np.ndarray, z_m: np.ndarray) -> None:
        """Every keyframe's scan ``scans_body`` ``(K, B, 2)`` (body frame, NaN where a beam has
        no return) placed on ``poses`` ``(K, 3)`` at the heights ``z_m`` ``(K,)``: the map of one
        trajectory. The same points as ``project_scans`` on those poses, subsampled by the same
        fixed stride as :meth:`points`. Drawn in chunks of :data:`SCAN_CHUNK_KEYFRAMES`
        keyframes; called again with new poses it moves the chunks' frames and sends again only
        the chunks that changed shape (and, for every browser with its own style, those)."""
        layer = self._layers.get(name)
        chunk = SCAN_CHUNK_KEYFRAMES
        if (layer is None or layer.source is not scans_body or len(layer.z_kf) != len(poses) or not np.array_equal(layer.z_kf, z_m)
                or layer.chunk_keyframes != chunk):
            self._drop_layer(name)
            layer = self._layers[name] = _ScanLayer.of_scans(name, scans_body, z_m, chunk)
        self._place(layer, np.asarray(poses, float))

    @_locked
    def points(self, name: str, xyz_m: np.ndarray, keyframe: np.ndarray) -> None:
        """The scans projected on one trajectory, ``xyz_m`` ``(N, 3)`` world frame, as one cloud
        (sent whole on every call); subsampled by a fixed stride so every layer keeps the same
        beams and layers stay comparable."""
        self._drop_layer(name)
        layer = self._layers[name] = _ScanLayer.of_world(name, xyz_m, keyframe)
        self._place(layer, None)

    def _drop_layer(self, name: str) -> None:
        """Remove a scan layer's nodes, the shared ones and every browser's own."""
        layer = self._layers.pop(name, None)
        if layer is None:
            return
        for key, own in list(self._own.items()):
            if own.layer is layer:
                try:
                    own.remove()
                except Exception:  # a browser that went away
                    pass
                del self._own[key]
        layer.remove()

    def _place(self, layer: _ScanLayer, poses: np.ndarray | None) -> None:
        """Move ``layer``'s chunks to ``poses`` (None: the world frame) and send again the shared
        clouds that changed shape (a browser's own clouds follow in :meth:`client_points`)."""
        stale, moved = layer.place(poses)
        colours = self._colours(layer, self.colour_by) if stale else None
        with self.server.atomic():
            for c in moved:
                ch = layer.chunks[c]
                if ch.frame is not None:
                    ch.frame.position = (float(ch.pose[0]), float(ch.pose[1]), 0.0)
                    ch.frame.wxyz = _quat_wxyz(float(ch.pose[2]))
            for c in stale:
                self._draw_chunk(self.server.scene, layer, c, colours, self.point_size, shared=True)
        key = f"points/{layer.name}"
        handle = self._handles.get(key)
        if not isinstance(handle, LayerCloud) or handle.layer is not layer:
            handle = self._handles[key] = LayerCloud(layer, None, lock=self._lock)
            handle._visible = self.visible.get(key, True)

    def _colours(self, layer: _ScanLayer, colour_by: str) -> np.ndarray | None:
        """``(N, 3)`` colours of the layer's points, scaled over the whole layer; None: its single colour."""
        if colour_by == "time":
            return colormap(self.stamp_ns[layer.kf].astype(float)) if len(layer.kf) else None
        if colour_by == "height":
            return colormap(layer.z, "plasma") if len(layer.z) else None
        return None

    def _draw_chunk(self, scene_api: Any, layer: _ScanLayer, c: int, colours: np.ndarray | None, point_size: float, *, shared: bool) -> Any:
        """Send chunk ``c``'s cloud (and, for the shared scope, its frame's pose) to ``scene_api``."""
        ch = layer.chunks[c]
        shown = self.visible.get(f"points/{layer.name}", True) if shared else True
        if shared and ch.anchor >= 0 and ch.frame is None:
            ch.frame = self.server.scene.add_frame(
                layer.frame_name(c), show_axes=False, position=(float(ch.pose[0]), float(ch.pose[1]), 0.0), wxyz=_quat_wxyz(float(ch.pose[2])), visible=shown)
        rgb: Any = colours[ch.points] if colours is not None else np.asarray(POINT_COLOURS.get(layer.name, (90, 90, 90)), np.uint8)
        n = len(ch.local)
        handle = scene_api.add_point_cloud(
            layer.cloud_name(c), ch.local if n else np.zeros((0, 3), np.float32), rgb if n else (0, 0, 0),
            point_size=float(point_size), point_shape="circle", precision="float32", point_shading="flat", visible=shown or ch.anchor >= 0)
        if shared:
            ch.cloud = handle
        return handle

    def _update_own(self, own: _OwnLayer) -> None:
        """Bring a browser's own clouds of a layer up to date: chunks drawn from older points or in
        another colouring are sent again, a new point size is set."""
        layer = own.layer
        colours = None
        for c, ch in enumerate(layer.chunks):
            drawn = own.drawn.get(c)
            if drawn is not None and drawn[0] == ch.version and drawn[1] == own.colour_by:
                if drawn[2] != own.point_size:
                    own.handles[c].point_size = own.point_size
                    own.drawn[c] = (ch.version, own.colour_by, own.point_size)
                continue
            if colours is None:
                colours = self._colours(layer, own.colour_by)
            own.handles[c] = self._draw_chunk(own.client.scene, layer, c, colours, own.point_size, shared=False)
            own.drawn[c] = (ch.version, own.colour_by, own.point_size)

    @_locked
    def client_points(self, client: Any, colour_by: str, point_size: float, names: Sequence[str] | None = None) -> dict[str, LayerCloud]:
        """The scan layers ``names`` (default: all drawn) in one browser's own style, in its
        scope (shown there instead of the shared clouds, in the shared chunks' frames, so they
        move with them); ``{name: handle}`` (:class:`LayerCloud`; ``remove()`` takes them away).
        Chunks this browser already has in this style are not sent again."""
        out: dict[str, LayerCloud] = {}
        connected = set(self.server.get_clients())
        for key in [k for k in self._own if k[0] not in connected and k[0] != client.client_id]:
            del self._own[key]  # a browser that went away
        with self.server.atomic():
            for name in names or list(self._layers):
                layer = self._layers.get(name)
                if layer is None:
                    continue
                key = (client.client_id, name)
                own = self._own.get(key)
                if own is None or own.layer is not layer or own.removed:
                    own = self._own[key] = _OwnLayer(client, layer, colour_by, float(point_size))
                own.colour_by, own.point_size = colour_by, float(point_size)
                self._update_own(own)
                out[name] = LayerCloud(layer, own, lock=self._lock)
        return out

    @_locked
    def restyle(self, *, point_size: float | None = None, colour_by: str | None = None) -> None:
        if point_size is not None:
            self.point_size = float(point_size)
            if colour_by is None:
                for layer in self._layers.values():
                    for ch in layer.chunks:
                        if ch.cloud is not None:
                            ch.cloud.point_size = self.point_size
        if colour_by is not None:
            self.colour_by = colour_by
            for layer in self._layers.values():
                colours = self._colours(layer, colour_by)
                with self.server.atomic():
                    for c in range(len(layer.chunks)):
                        self._draw_chunk(self.server.scene, layer, c, colours, self.point_size, shared=True)

    @property
    def ground_z(self) -> float:
        """The height of the map's plane: the median keyframe height (the trees' discs sit on
        it; the measuring tool and a tree click meet it)."""
        return float(np.nanmedian(self.z_m)) if self.z_m.size else 0.0

    # ---------------------------------------------------------------------------- trees
    @_locked
    def trees(
        self,
        xy_m: np.ndarray,
        radius_m: np.ndarray,
        on_click: Callable[[int], None] | None = None,
        rejected: np.ndarray | None = None,
        on_pick: Callable[[int, Any], None] | None = None,
    ) -> None:
        """Tree landmarks as discs at their fitted radius, one batched mesh (one draw call for
        hundreds of trees); ``rejected`` ``(N,)`` bool marks trees left out of the solve, drawn
        violet (:data:`REJECTED_TREE_COLOUR`). A click picks the tree: viser's instance index, or
        else the tree nearest to where the click ray meets the scan plane."""
        z0 = self.ground_z
        ok = np.isfinite(xy_m).all(1) & np.isfinite(radius_m)
        idx = np.flatnonzero(ok)
        self._tree_ids = idx
        self._tree_xy = np.asarray(xy_m, float)[idx]
        self._tree_click, self._tree_pick = on_click, on_pick
        out = np.zeros(len(idx), bool) if rejected is None else np.asarray(rejected, bool)[idx]
        if self._unchanged("trees", self._tree_xy, np.asarray(radius_m, float)[idx], idx, out, on_click is None, on_pick is None, z0):
            return  # the same discs: a click still reaches the newest on_click / on_pick
        for h in self._tree_handles:
            remove_node(h)
        self._tree_handles = []
        if not len(idx):
            self._drawn.pop("trees", None)
            return
        vertices, faces = _disc_mesh(0.25)
        pos = np.column_stack([self._tree_xy, np.full(len(idx), z0)]).astype(np.float32)
        r = np.maximum(np.asarray(radius_m, float)[idx], 0.03)
        scales = np.column_stack([r, r, np.ones_like(r)]).astype(np.float32)
        colours = np.tile(np.array(TREE_COLOUR, np.uint8), (len(idx), 1))
        if rejected is not None:
            colours[np.asarray(rejected, bool)[idx]] = REJECTED_TREE_COLOUR
        h = self.server.scene.add_batched_meshes_simple(
            "/map/trees/discs", vertices, faces, np.tile([1.0, 0.0, 0.0, 0.0], (len(idx), 1)), pos,
            batched_scales=scales, batched_colors=colours, flat_shading=True, cast_shadow=False, receive_shadow=False)
        h.visible = self.visible.get("trees", True)
        if on_click is not None:
            h.on_click(lambda event: self._tree_clicked(event, z0, self._tree_click or on_click))
        if on_pick is not None:  # the click's tree and the browser that clicked (the newest on_pick)
            h.on_click(lambda event: self._tree_clicked(event, z0, lambda k: (self._tree_pick or on_pick)(k, event.client)))
        self._tree_handles.append(h)

    def _tree_clicked(self, event: viser.SceneNodePointerEvent[Any], z0: float, on_click: Callable[[int], None]) -> None:
        k = getattr(event, "instance_index", None)
        if k is None or not 0 <= int(k) < len(self._tree_ids):
            hit = ground_hit(event.ray_origin, event.ray_direction, z0)
            if hit is None:
                return
            k = int(np.argmin(np.hypot(*(self._tree_xy - hit[:2]).T)))
        on_click(int(self._tree_ids[int(k)]))

    # ---------------------------------------------------------------------------- loops
    @_locked
    def loops(self, poses: np.ndarray, pairs: np.ndarray, status: list[str], selected: int | None) -> None:
        """Loop-closure edges ``pairs`` ``(C, 2)`` keyframe indices between ``poses``,
        coloured by status, the ``selected`` one (index into pairs) highlighted."""
        z = self.z_m
        for st, rgb in STATUS_COLOURS.items():
            idx = [c for c, s in enumerate(status) if s == st]
            key = f"loops/{st}"
            if not idx:
                remove_node(self._handles.pop(key, None))
                self._drawn.pop(key, None)
                continue
            a = np.column_stack([poses[pairs[idx, 0], :2], z[pairs[idx, 0]] + 0.05])
            b = np.column_stack([poses[pairs[idx, 1], :2], z[pairs[idx, 1]] + 0.05])
            if self._unchanged(key, a, b):
                continue
            self._set(key, self.server.scene.add_line_segments(
                f"/map/loops/{st}", np.stack([a, b], 1).astype(np.float32), rgb, thickness=2.5, thickness_units="screen"))
            self._handles[key].visible = self.visible.get("loops", True)
        if selected is not None and len(pairs) > selected:
            i, j = pairs[selected]
            seg = np.array([[[*poses[i, :2], z[i] + 0.1], [*poses[j, :2], z[j] + 0.1]]], np.float32)
            if self._unchanged("loops/selected", seg.astype(float)):
                return
            self._handles["loops/selected"] = self.server.scene.add_line_segments(
                "/map/loops/selected", seg, (255, 220, 0), thickness=8.0, thickness_units="screen")
        else:
            remove_node(self._handles.pop("loops/selected", None))
            self._drawn.pop("loops/selected", None)

    @_locked
    def set_loops_visible(self, visible: bool) -> None:
        self.visible["loops"] = visible
        for key, h in self._handles.items():
            if key.startswith("loops/"):
                h.visible = visible

    # ---------------------------------------------------------------------------- timeline
    @_locked
    def current(self, pose: np.ndarray, z: float, scan_body: np.ndarray, scene_api: viser.SceneApi | None = None) -> dict[str, viser.SceneNodeHandle]:
        """The pose of the timeline's keyframe and its live scan ``(B, 2)`` body frame, in
        ``scene_api`` (a browser's own scene: shown there instead of the shared nodes of the
        same names; default: the shared scene). Returns the nodes."""
        api = self.server.scene if scene_api is None else scene_api
        pos = (float(pose[0]), float(pose[1]), float(z))
        nodes: dict[str, viser.SceneNodeHandle] = {}
        nodes["timeline/pose"] = api.add_frame(
            "/timeline/pose", axes_length=2.5, axes_radius=0.12, position=pos, wxyz=_quat_wxyz(float(pose[2])))
        # a disc around the pose, large enough to find in the overview
        nodes["timeline/marker"] = api.add_icosphere(
            "/timeline/marker", radius=1.2, color=POSE_COLOUR, position=(pos[0], pos[1], pos[2] + 0.4), subdivisions=2)
        pts = scan_body[np.isfinite(scan_body).all(1)]
        world = transform_points(pose, pts) if len(pts) else np.zeros((0, 2))
        xyz = np.column_stack([world, np.full(len(world), z)]).astype(np.float32)
        nodes["timeline/scan"] = api.add_point_cloud(
            "/timeline/scan", xyz if len(xyz) else np.zeros((1, 3), np.float32), (255, 200, 0),
            point_size=max(self.point_size * 1.5, 0.08), point_shape="circle", precision="float32", point_shading="flat")
        if scene_api is None:
            self._handles.update(nodes)
        return nodes


def layer_groups(client: Any, visible: Mapping[str, bool] | None = None) -> dict[str, viser.SceneNodeHandle]:
    """One browser's groups of the map layers (:data:`LAYERS`), in its own scope, shown or
    hidden as ``visible`` says (default :data:`DEFAULT_VISIBLE`); ``{layer: frame handle}``."""
    shown = {**DEFAULT_VISIBLE, **(visible or {})}
    return {key: client.scene.add_frame(f"/map/{key}", show_axes=False, visible=bool(shown[key])) for key in LAYERS}


def legend_html(counts: Mapping[str, int | str]) -> str:
    """The map's legend: every colour of the 3D view with what it stands for and how many
    there are (``counts`` keyed like the layers: ``traj/<name>``, ``points/<name>``, ``trees``,
    ``trees_out``, ``loops/<status>``)."""
    def swatch(rgb: tuple[int, int, int] | np.ndarray, label: str, key: str, line: bool = False) -> str:
        c = f"rgb{tuple(int(v) for v in rgb)}"
        shape = f"display:inline-block;width:18px;height:{4 if line else 10}px;background:{c};border-radius:{0 if line else 5}px;margin-right:4px;vertical-align:middle"
        n = counts.get(key)
        return f"<span style='white-space:nowrap;margin-right:10px'><span style='{shape}'></span>{label}{f' <b>{n}</b>' if n not in (None, '') else ''}</span>"

    labels = {"frontend": "front-end", "window": "windowed", "global": "reviewed", "truth": "truth"}
    parts = [swatch(TRAJ_COLOURS[k], v, f"traj/{k}", line=True) for k, v in labels.items() if f"traj/{k}" in counts]
    parts += [swatch(POINT_COLOURS[k], f"scans on {labels[k]}", f"points/{k}") for k in POINT_COLOURS if f"points/{k}" in counts]
    parts += [swatch(TREE_COLOUR, "trees", "trees"), swatch(REJECTED_TREE_COLOUR, "left out", "trees_out")]
    names = {"accepted": "accepted", "rejected": "rejected", "undecided-kept": "kept", "undecided-dropped": "dropped"}
    parts += [swatch(rgb, f"loop {names[k]}", f"loops/{k}", line=True) for k, rgb in STATUS_COLOURS.items()]
    parts += [swatch((255, 220, 0), "selected loop", "", line=True), swatch(POSE_COLOUR, "timeline pose", "")]
    return "<div style='font-size:11px;line-height:1.7'>" + " ".join(parts) + "</div>"


def remove_node(handle: viser.SceneNodeHandle | LayerCloud | None) -> None:
    """Remove a scene node; one already gone (with its parent, or replaced) is no error."""
    if handle is None:
        return
    try:
        handle.remove()
    except Exception:  # already removed
        pass


def fly_to(clients: Mapping[int, viser.ClientHandle], target_xy: np.ndarray, z: float, *, distance_m: float = 18.0) -> None:
    """Point every client's camera at ``target_xy`` from above and slightly south."""
    for client in clients.values():
        cam = client.camera
        # position first: viser's position setter drags look_at along by the same offset
        cam.position = (float(target_xy[0]), float(target_xy[1]) - 0.35 * distance_m, float(z) + distance_m)
        cam.look_at = (float(target_xy[0]), float(target_xy[1]), float(z))
