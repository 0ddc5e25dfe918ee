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

import functools
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Concatenate, ParamSpec, TypeVar

import numpy as np

from mapreview.geometry import quat_from_yaw, transform_points
from mapreview.lazy import lazy_module
from mapreview.web.plots import STATUS_COLOURS, TRAJ_COLOURS

if TYPE_CHECKING:
    import viser
else:
    viser = lazy_module("viser")

log = logging.getLogger(__name__)

#: at most this many points per projected-scan layer go to the browser
MAX_LAYER_POINTS = 50_000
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
        self._clouds: dict[str, np.ndarray] = {}
        self._cloud_kf: dict[str, np.ndarray] = {}
        self._handles: dict[str, viser.SceneNodeHandle] = {}
        self._tree_handles: list[viser.SceneNodeHandle] = []
        self._lock = threading.RLock()

    # ---------------------------------------------------------------------------- helpers
    def _set(self, key: str, handle: viser.SceneNodeHandle) -> None:
        self._handles[key] = handle
        handle.visible = self.visible.get(key, True)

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
        self._handles.clear()
        self._tree_handles = []
        self._clouds.clear()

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
        self._set(key, self.server.scene.add_line_segments(
            f"/map/traj/{name}/line", seg.astype(np.float32), TRAJ_COLOURS.get(name, (90, 90, 90)), thickness=TRAJ_THICKNESS.get(name, 4.0), thickness_units="screen"))

    # ---------------------------------------------------------------------------- points
    @_locked
    def points(self, name: str, xyz_m: np.ndarray, keyframe: np.ndarray) -> None:
        """The scans projected on one trajectory, ``xyz_m`` ``(N, 3)``; subsampled by a
        fixed stride so every layer keeps the same beams and layers stay comparable."""
        stride = max(1, int(np.ceil(len(xyz_m) / MAX_LAYER_POINTS)))
        self._clouds[name] = np.asarray(xyz_m[::stride], np.float32)
        self._cloud_kf[name] = np.asarray(keyframe[::stride])
        self._draw_points(name)

    def _draw_points(self, name: str) -> None:
        self._set(f"points/{name}", self._point_cloud(self.server.scene, name, self.colour_by, self.point_size))

    def _point_cloud(self, scene_api: Any, name: str, colour_by: str, point_size: float) -> Any:
        xyz = self._clouds[name]
        if colour_by == "time":
            colours = colormap(self.stamp_ns[self._cloud_kf[name]].astype(float))
        elif colour_by == "height":
            colours = colormap(xyz[:, 2], "plasma")
        else:
            colours = np.asarray(POINT_COLOURS.get(name, (90, 90, 90)), np.uint8)
        return scene_api.add_point_cloud(
            f"/map/points/{name}/cloud", xyz if len(xyz) else np.zeros((0, 3), np.float32), colours if len(xyz) else (0, 0, 0),
            point_size=float(point_size), point_shape="circle", precision="float32", point_shading="flat")

    @_locked
    def client_points(self, client: Any, colour_by: str, point_size: float, names: Sequence[str] | None = None) -> dict[str, viser.SceneNodeHandle]:
        """The scan layers ``names`` (default: all drawn) in one browser's own style, in its
        scope (shown there instead of the shared clouds); ``{name: handle}``."""
        return {name: self._point_cloud(client.scene, name, colour_by, point_size) for name in (names or list(self._clouds)) if name in self._clouds}

    @_locked
    def restyle(self, *, point_size: float | None = None, colour_by: str | None = None) -> None:
        if point_size is not None:
            self.point_size = float(point_size)
            for name in self._clouds:
                h = self._handles.get(f"points/{name}")
                if isinstance(h, viser.PointCloudHandle) and colour_by is None:
                    h.point_size = self.point_size
        if colour_by is not None:
            self.colour_by = colour_by
            for name in self._clouds:
                self._draw_points(name)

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
        for h in self._tree_handles:
            remove_node(h)
        self._tree_handles = []
        if not len(idx):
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
            h.on_click(lambda event: self._tree_clicked(event, z0, on_click))
        if on_pick is not None:  # the click's tree and the browser that clicked
            h.on_click(lambda event: self._tree_clicked(event, z0, lambda k: on_pick(k, event.client)))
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
                continue
            a = np.column_stack([poses[pairs[idx, 0], :2], z[pairs[idx, 0]] + 0.05])
            b = np.column_stack([poses[pairs[idx, 1], :2], z[pairs[idx, 1]] + 0.05])
            self._set(key, self.server.scene.add_line_segments(
                f"/map/loops/{st}", np.stack([a, b], 1).astype(np.float32), rgb, thickness=2.5, thickness_units="screen"))
            self._handles[key].visible = self.visible.get("loops", True)
        if selected is not None and len(pairs) > selected:
            i, j = pairs[selected]
            seg = np.array([[[*poses[i, :2], z[i] + 0.1], [*poses[j, :2], z[j] + 0.1]]], np.float32)
            self._handles["loops/selected"] = self.server.scene.add_line_segments(
                "/map/loops/selected", seg, (255, 220, 0), thickness=8.0, thickness_units="screen")
        else:
            remove_node(self._handles.pop("loops/selected", None))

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


def remove_node(handle: viser.SceneNodeHandle | None) -> None:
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
