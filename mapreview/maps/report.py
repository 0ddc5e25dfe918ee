"""Top-view images of maps (OpenCV) and the self-contained HTML review report.

The report's template and style sheet live in the top-level ``static/`` and are read with
:func:`mapreview.assets.read_asset`, so they load from the source tree and from an installed package;
images are embedded as base64 PNG, so the one file can be mailed or archived.
"""

from __future__ import annotations

import base64
import html
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from string import Template
from typing import TYPE_CHECKING, Any, SupportsFloat, SupportsIndex

import numpy as np

from mapreview.assets import read_asset
from mapreview.lazy import lazy_module
from mapreview.types import Flight, MapCloud, TreeInventory

if TYPE_CHECKING:
    import cv2
else:
    cv2 = lazy_module("cv2")

# BGR colours per trajectory kind (the app uses the same hues)
COLOURS = {
    "truth": (40, 40, 40),
    "frontend": (60, 160, 60),
    "window": (200, 130, 40),
    "global": (50, 50, 210),
    "reviewed": (160, 60, 160),
}


@dataclass(frozen=True)
class View:
    """A top-view raster of the world: ``lo`` ``(2,)`` lower-left world corner (m) and scale."""

    lo: np.ndarray
    px_per_m: float
    width: int
    height: int

    @staticmethod
    def fit(points_xy: np.ndarray, *, max_px: int = 900, margin_m: float = 2.0) -> View:
        pts = np.asarray(points_xy, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(1)]
        if pts.size == 0:
            pts = np.zeros((1, 2))
        lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
        span = np.maximum(hi - lo, 1.0)
        s = max_px / float(span.max())
        w, h = (np.ceil(span * s).astype(int) + 1).tolist()
        return View(lo=lo, px_per_m=s, width=w, height=h)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` int pixel ``(col, row)`` of world points (row 0 at the top)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        col = (xy[:, 0] - self.lo[0]) * self.px_per_m
        row = self.height - 1 - (xy[:, 1] - self.lo[1]) * self.px_per_m
        return np.column_stack([col, row]).round().astype(np.int32)


def render_top_view(
    view: View,
    *,
    cloud: MapCloud | None = None,
    poses: np.ndarray | None = None,
    inventory: TreeInventory | None = None,
    colour: tuple[int, int, int] = (50, 50, 210),
    label: str = "",
    grid_m: float = 5.0,
) -> np.ndarray:
    """A ``(H, W, 3)`` BGR uint8 top view: grid, points, tree circles, trajectory, scale bar."""
    img = np.full((view.height, view.width, 3), 255, np.uint8)
    # grid lines on multiples of grid_m
    for x in np.arange(math.ceil(view.lo[0] / grid_m) * grid_m, view.lo[0] + view.width / view.px_per_m, grid_m):
        c = int(round((x - view.lo[0]) * view.px_per_m))
        cv2.line(img, (c, 0), (c, view.height - 1), (235, 235, 235), 1)
    for y in np.arange(math.ceil(view.lo[1] / grid_m) * grid_m, view.lo[1] + view.height / view.px_per_m, grid_m):
        r = int(round(view.height - 1 - (y - view.lo[1]) * view.px_per_m))
        cv2.line(img, (0, r), (view.width - 1, r), (235, 235, 235), 1)
    if cloud is not None and len(cloud):
        # Density, not dots: a surface that many scans see (a stem) is drawn dark, a return seen
        # once (a ground strike, a moving object) faint, so consistency shows at a glance.
        px = view.to_px(cloud.xyz_m[:, :2])
        ok = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < view.width) & (px[:, 1] < view.height)
        count = np.bincount(px[ok, 1] * view.width + px[ok, 0], minlength=view.width * view.height)
        count = count.reshape(view.height, view.width).astype(float)
        top = max(float(np.percentile(count[count > 0], 99)), 2.0) if (count > 0).any() else 2.0
        alpha = np.where(count > 0, 0.3 + 0.7 * np.clip(np.log1p(count) / np.log1p(top), 0, 1), 0.0)[..., None]
        dark = np.array([0.55 * c for c in colour])
        img[:] = (img * (1 - alpha) + dark * alpha).astype(np.uint8)
    if inventory is not None and len(inventory):
        centres = view.to_px(inventory.xy_m)
        for (c, r), rad in zip(centres, inventory.radius_m, strict=True):
            cv2.circle(img, (int(c), int(r)), max(2, int(round(rad * view.px_per_m))), (30, 90, 150), 1, cv2.LINE_AA)
    if poses is not None and len(poses):
        line = view.to_px(np.asarray(poses)[:, :2]).reshape(-1, 1, 2)
        cv2.polylines(img, [line], False, colour, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in line[0, 0]), 5, colour, -1, cv2.LINE_AA)
    # scale bar: grid_m metres
    bar = int(round(grid_m * view.px_per_m))
    y0 = view.height - 14
    cv2.line(img, (12, y0), (12 + bar, y0), (0, 0, 0), 3)
    cv2.putText(img, f"{grid_m:g} m", (12, y0 - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (12, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2, cv2.LINE_AA)
    return img


def png_data_uri(img: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


# ------------------------------------------------------------------------------------------
def _fmt(v: object) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return "–"
        if v == 0:
            return "0"
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3f}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]], *, classes: Sequence[Sequence[str]] | None = None) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = []
    for i, row in enumerate(rows):
        cells = []
        for j, v in enumerate(row):
            cls = classes[i][j] if classes else ""
            attr = f' class="{cls}"' if cls else ""
            cells.append(f"<td{attr}>{html.escape(_fmt(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _empty(text: str) -> str:
    return f'<p class="empty">{html.escape(text)}</p>'


QUALITY_ROWS = [
    ("contour_spread_m", "contour spread (m)"),
    ("contour_spread_p90_m", "contour spread, 90th percentile (m)"),
    ("duplicate_stems", "duplicate stems"),
    ("revisit_nn_m", "revisit nearest neighbour (m)"),
    ("point_entropy_bits", "point entropy (bits)"),
    ("hit_cells", "grid cells hit"),
]


def _figure(v: object) -> float:
    """A quality figure as a float, NaN for None (figures are numbers)."""
    if v is None:
        return float("nan")
    if not isinstance(v, (SupportsFloat, SupportsIndex, str, bytes, bytearray, memoryview)):
        raise TypeError(f"a quality figure must be a number, not {v!r}")
    return float(v)


def quality_table(quality: Mapping[str, Mapping[str, object]]) -> str:
    """Figures (rows) by trajectory (columns), best of each row marked."""
    kinds = list(quality)
    if not kinds:
        return _empty("no map to assess")
    rows, classes = [], []
    for key, name in QUALITY_ROWS:
        vals = [quality[k].get(key, float("nan")) for k in kinds]
        if all(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals):
            continue
        num = np.array([_figure(v) for v in vals])
        best = np.nanmin(num) if np.isfinite(num).any() else np.nan
        rows.append([name, *vals])
        classes.append([""] + ["best" if len(kinds) > 1 and v == best else "" for v in num])
    rows.append(["trees measured / trees", *[f"{quality[k].get('trees_measured', 0)} / {quality[k].get('trees', 0)}" for k in kinds]])
    classes.append([""] * (len(kinds) + 1))
    return _table(["figure", *kinds], rows, classes=classes)


def truth_table(truth: Mapping[str, Mapping[str, Any]]) -> str:
    kinds = [k for k, v in truth.items() if v]
    if not kinds:
        return _empty("the log carries no ground truth")
    traj_keys = [("ate_rmse_m", "ATE RMSE (m)"), ("yaw_rmse_deg", "yaw RMSE (deg)"), ("rpe_per_10m", "drift per 10 m"), ("final_drift_m", "final position error (m)")]
    tree_keys = [
        ("position_rmse_m", "tree position RMSE (m)"), ("position_median_m", "tree position median error (m)"),
        ("diameter_mae_m", "diameter MAE (m)"), ("diameter_bias_m", "diameter bias (m)"),
        ("detected", "true trees detected"), ("true", "true trees"), ("not_trees", "landmarks inside no true stem"),
    ]
    rows = [[name, *[truth[k].get("trajectory", {}).get(key, float("nan")) for k in kinds]] for key, name in traj_keys]
    if any("trees" in truth[k] for k in kinds):
        rows += [[name, *[truth[k].get("trees", {}).get(key, float("nan")) for k in kinds]] for key, name in tree_keys]
    return _table(["error", *kinds], rows)


def trees_table(inventory: TreeInventory | None, *, limit: int = 200) -> str:
    if inventory is None or len(inventory) == 0:
        return _empty("no tree landmarks")
    rows = []
    for i in range(min(len(inventory), limit)):
        rows.append([
            i, inventory.xy_m[i, 0], inventory.xy_m[i, 1], 200 * inventory.radius_m[i],
            200 * inventory.radius_std_m[i], int(inventory.n_obs[i]), 100 * inventory.contour_spread_m[i],
        ])
    d = 200 * inventory.radius_m
    lead = (
        f'<p class="note">{len(inventory)} trees; diameter at flight height median {np.median(d):.1f} cm '
        f"(range {d.min():.1f}–{d.max():.1f} cm).{' First ' + str(limit) + ' shown.' if len(inventory) > limit else ''}</p>"
    )
    table = _table(["id", "x (m)", "y (m)", "diameter (cm)", "± (cm)", "observations", "contour spread (cm)"], rows)
    return lead + f'<div class="scroll">{table}</div>'


def loops_table(loop_rows: Sequence[Mapping[str, object]] | None) -> str:
    if not loop_rows:
        return _empty("no loop-closure candidates")
    cols: list[str] = []
    for row in loop_rows:
        for k in row:
            if k not in cols:
                cols.append(k)
    status_col = next((c for c in cols if c in ("status", "decision")), None)
    classes = [[f"status-{row.get(status_col, '')}" if c == status_col else "" for c in cols] for row in loop_rows]
    return f'<div class="scroll">{_table(cols, [[row.get(c, "") for c in cols] for row in loop_rows], classes=classes)}</div>'


def validation_section(flight: Flight) -> str:
    rep = flight.report
    parts = []
    verdict = "usable" if rep.ok else "has errors"
    parts.append(f'<p class="note">The log {verdict}: {len(rep.issues)} finding(s), {rep.skipped_messages} message(s) skipped.</p>')
    if rep.issues:
        rows = [[i.severity.value, i.stream, i.kind, i.message, i.count] for i in rep.issues]
        classes = [[f"sev-{i.severity.value}", "", "", "text", ""] for i in rep.issues]
        parts.append(_table(["severity", "stream", "kind", "message", "count"], rows, classes=classes))
    flat = {k: v for k, v in rep.stats.items() if not isinstance(v, (dict, list, tuple))}
    if flat:  # nested statistics (per-stream figures) are in the streams table below
        parts.append(_table(["statistic", "value"], [[k, v] for k, v in flat.items()]))
    streams = [[s.topic, s.msg_type, s.count, s.rate_hz, s.role] for s in flight.streams]
    if streams:
        parts.append(_table(["topic", "type", "messages", "rate (Hz)", "role"], streams))
    return "\n".join(parts)


def _static(name: str) -> str:
    return read_asset(name)


def render_report(
    *,
    flight: Flight,
    maps: Mapping[str, tuple[MapCloud, np.ndarray, TreeInventory | None]],
    quality: Mapping[str, Mapping[str, object]],
    truth: Mapping[str, Mapping[str, Any]] | None = None,
    inventory: TreeInventory | None = None,
    tree_trajectory: str = "global",
    loop_rows: Sequence[Mapping[str, object]] | None = None,
    title: str | None = None,
    grid_m: float = 5.0,
) -> str:
    """The report's HTML text. ``maps`` maps a trajectory kind to ``(cloud, poses (K, 3),
    inventory)``; ``quality``/``truth`` map a kind to :func:`map_quality`/:func:`truth_errors`
    dicts; ``loop_rows`` are the loop-closure table rows (any keys, e.g. loop_closures.csv's)."""
    name = flight.paths[0].name if flight.paths else "flight"
    title = title or f"mapreview — {name}"
    everything = np.vstack([m[1][:, :2] for m in maps.values()] + [m[0].xyz_m[:, :2] for m in maps.values() if len(m[0])]) if maps else np.zeros((1, 2))
    # the same frame for every map so they compare by eye; robust to a few far returns
    lo, hi = np.percentile(everything, [0.5, 99.5], axis=0)
    view = View.fit(np.vstack([lo, hi]))
    figures = []
    for kind, (cloud, poses, inv) in maps.items():
        img = render_top_view(view, cloud=cloud, poses=poses, inventory=inv, colour=COLOURS.get(kind, (50, 50, 210)), label=kind, grid_m=grid_m)
        caption = f"{html.escape(kind)}: {len(cloud)} points, {len(poses)} keyframes"
        figures.append(f'<figure><img alt="{html.escape(kind)} map" src="{png_data_uri(img)}"><figcaption>{caption}</figcaption></figure>')
    subtitle = (
        f"{html.escape(name)} · {flight.duration_s:.1f} s · {len(flight.scan)} scans · "
        f"trajectories: {html.escape(', '.join(maps)) or 'none'}"
    )
    return Template(_static("report.html")).substitute(
        title=html.escape(title),
        subtitle=subtitle,
        css=_static("report.css"),
        version=html.escape(_version()),
        generated=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        grid_m=f"{grid_m:g}",
        maps="\n".join(figures) or _empty("no map"),
        quality=quality_table(quality),
        truth=truth_table(truth or {}),
        tree_trajectory=html.escape(tree_trajectory),
        trees=trees_table(inventory),
        loops=loops_table(loop_rows),
        validation=validation_section(flight),
    )


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("mapreview")
    except Exception:  # not installed: running from the source tree
        return "dev"
