"""Plotly figures of the review app: trajectory differences, residuals, loop evidence, tree
contours, the validation report. Pure functions of the stage values; no viser here.

Colours are the app's: front-end green, windowed blue, global/reviewed red, truth black.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go

from mapreview.geometry import relative, transform_points, wrap_angle
from mapreview.types import LoopCandidate, TreeFeatures, ValidationReport

TRAJ_COLOURS: dict[str, tuple[int, int, int]] = {
    "frontend": (0, 160, 0),
    "window": (30, 90, 230),
    "global": (220, 30, 30),
    "reviewed": (220, 30, 30),
    "truth": (0, 0, 0),
}
STATUS_COLOURS: dict[str, tuple[int, int, int]] = {
    "accepted": (0, 190, 190),
    "rejected": (200, 0, 200),
    "undecided-kept": (255, 150, 0),
    "undecided-dropped": (140, 140, 140),
}


def css(rgb: Sequence[int]) -> str:
    return f"rgb({rgb[0]},{rgb[1]},{rgb[2]})"


def _layout(fig: go.Figure, title: str, *, height: int = 260, equal: bool = False) -> go.Figure:
    fig.update_layout(
        title={"text": title, "font": {"size": 12}},
        height=height,
        margin={"l": 40, "r": 10, "t": 30, "b": 30},
        legend={"orientation": "h", "y": -0.2, "font": {"size": 9}},
        template="plotly_white",
    )
    if equal:
        fig.update_yaxes(scaleanchor="x", scaleratio=1)
    return fig


def trajectory_differences(
    t_s: np.ndarray,
    trajectories: Mapping[str, np.ndarray],
    reference: np.ndarray,
    reference_name: str,
) -> go.Figure:
    """x, y and heading of each trajectory ``(K, 3)`` minus ``reference`` ``(K, 3)`` against
    time ``t_s`` ``(K,)`` (paper Fig. 6(b)–(d)); three stacked panels."""
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.05)
    # SVG traces (no WebGL context per plot); a few hundred samples show the shape.
    step = max(1, len(t_s) // 600)
    t_s, reference = np.asarray(t_s)[::step], np.asarray(reference)[::step]
    for name, poses in trajectories.items():
        d = np.asarray(poses, float)[::step] - reference
        d[:, 2] = np.degrees(wrap_angle(d[:, 2]))
        for row in range(3):
            fig.add_trace(
                go.Scatter(x=t_s, y=d[:, row], mode="lines", name=name, legendgroup=name, showlegend=row == 0,
                             line={"color": css(TRAJ_COLOURS.get(name, (90, 90, 90))), "width": 1.5}),
                row=row + 1, col=1,
            )
    for row, label in enumerate(("Δx (m)", "Δy (m)", "Δheading (°)")):
        fig.update_yaxes(title_text=label, title_font={"size": 9}, row=row + 1, col=1)
    fig.update_xaxes(title_text="time (s)", row=3, col=1)
    return _layout(fig, f"difference to {reference_name}", height=420)


def loop_residuals(loop_ids: np.ndarray, residual: np.ndarray, weight: np.ndarray, status: Sequence[str]) -> go.Figure:
    """Whitened residual (bars, coloured by status) and robust weight (dots) per loop closure."""
    fig = go.Figure()
    colours = [css(STATUS_COLOURS.get(s, (90, 90, 90))) for s in status]
    fig.add_trace(go.Bar(x=[f"#{i}" for i in loop_ids], y=np.nan_to_num(residual), marker_color=colours, name="residual"))
    fig.add_trace(go.Scatter(x=[f"#{i}" for i in loop_ids], y=weight, mode="markers", name="robust weight", yaxis="y2",
                             marker={"color": "black", "size": 6}))
    fig.update_layout(yaxis={"title": "whitened residual"}, yaxis2={"title": "weight", "overlaying": "y", "side": "right", "range": [0, 1.05]})
    return _layout(fig, "loop closures: residual and weight")


def odometry_residuals(t_s: np.ndarray, residual: np.ndarray) -> go.Figure:
    step = max(1, len(t_s) // 600)
    t_s, residual = np.asarray(t_s)[::step], np.asarray(residual)[::step]
    fig = go.Figure(go.Scatter(x=t_s, y=residual, mode="lines", line={"color": css(TRAJ_COLOURS["global"]), "width": 1}))
    fig.update_layout(xaxis={"title": "time (s)"}, yaxis={"title": "whitened residual"})
    return _layout(fig, "odometry edges: residual")


def loop_evidence(
    loop: LoopCandidate,
    scan_i: np.ndarray,
    scan_j: np.ndarray,
    odom_rel: np.ndarray,
    features_i: TreeFeatures,
    features_j: TreeFeatures,
    *,
    before: str = "before: odometry",
    after: str = "after: loop alignment",
) -> go.Figure:
    """The two scans of a loop closure in the frame of keyframe i: scan j placed by the
    front-end's relative pose ``odom_rel`` (before) and by the closure's ``rel_pose`` (after),
    with the matched tree pairs. Scans are ``(B, 2)`` body-frame points (NaN allowed). Both
    panels are zoomed on the scans' overlap (:func:`scan_window`), not on the laser's range."""
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=2, subplot_titles=(before, after), horizontal_spacing=0.06)
    si = scan_i[np.isfinite(scan_i).all(1)][::2]
    sj = scan_j[np.isfinite(scan_j).all(1)][::2]
    matches = np.asarray(loop.matches, int).reshape(-1, 2)
    for col, pose in ((1, np.asarray(odom_rel, float)), (2, np.asarray(loop.rel_pose, float))):
        pj = transform_points(pose, sj)
        fig.add_trace(go.Scatter(x=si[:, 0], y=si[:, 1], mode="markers", marker={"size": 2, "color": "rgb(30,90,230)"},
                                   name=f"scan i (kf {loop.i})", showlegend=col == 1), row=1, col=col)
        fig.add_trace(go.Scatter(x=pj[:, 0], y=pj[:, 1], mode="markers", marker={"size": 2, "color": "rgb(220,30,30)"},
                                   name=f"scan j (kf {loop.j})", showlegend=col == 1), row=1, col=col)
        if matches.size and len(features_i) and len(features_j):
            ok = (matches[:, 0] < len(features_i)) & (matches[:, 1] < len(features_j))
            a = features_i.xy_m[matches[ok, 0]]
            b = transform_points(pose, features_j.xy_m[matches[ok, 1]])
            xs = np.column_stack([a[:, 0], b[:, 0], np.full(len(a), np.nan)]).ravel()
            ys = np.column_stack([a[:, 1], b[:, 1], np.full(len(a), np.nan)]).ravel()
            fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines+markers", line={"color": "black", "width": 1},
                                     marker={"size": 5, "symbol": "circle-open"}, name="matched trees", showlegend=col == 1), row=1, col=col)
    (x0, x1), (y0, y1) = scan_window(si, transform_points(np.asarray(loop.rel_pose, float), sj))
    for col in (1, 2):
        fig.update_xaxes(range=[x0, x1], row=1, col=col)
        fig.update_yaxes(range=[y0, y1], row=1, col=col)
    fig.update_yaxes(scaleanchor="x", scaleratio=1, row=1, col=1)
    fig.update_yaxes(scaleanchor="x2", scaleratio=1, row=1, col=2)
    fig.update_xaxes(constrain="domain")  # equal scale by shrinking the panel, not by widening the window
    fig.update_yaxes(constrain="domain")
    fig.update_annotations(font_size=10, yshift=4)
    title = f"loop #{loop.id}: keyframes {loop.i} ↔ {loop.j}" if loop.id >= 0 else f"keyframes {loop.i} ↔ {loop.j}"
    fig = _layout(fig, title, height=320)
    fig.update_layout(margin={"l": 40, "r": 10, "t": 56, "b": 30}, title={"y": 0.98, "yanchor": "top"})
    return fig


def scan_window(*clouds: np.ndarray, quantile: float = 0.05, pad_m: float = 1.0, max_half_m: float = 20.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((x0, x1), (y0, y1))`` square axis ranges around the bulk of the points of
    ``clouds`` (the ``quantile``…``1 - quantile`` span of their union, padded), at most
    ``2 max_half_m`` wide — a 30 m laser's stray far returns do not shrink the scans to a dot."""
    pts = np.concatenate([np.asarray(c, float).reshape(-1, 2) for c in clouds]) if clouds else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < 2:
        return (-10.0, 10.0), (-10.0, 10.0)
    lo, hi = np.quantile(pts, quantile, axis=0), np.quantile(pts, 1 - quantile, axis=0)
    centre = (lo + hi) / 2
    half = float(min(max(np.max(hi - lo) / 2 + pad_m, 2.0), max_half_m))
    return (float(centre[0] - half), float(centre[0] + half)), (float(centre[1] - half), float(centre[1] + half))


def tree_contour(
    tree_id: int,
    centre_xy: np.ndarray,
    radius_m: float,
    clouds: Mapping[str, np.ndarray],
    truth: tuple[np.ndarray, np.ndarray] | None = None,
) -> go.Figure:
    """One tree's contour (paper Fig. 6(a), Fig. 11): the scan points near it projected on each
    trajectory (``clouds`` name → ``(N, 2)`` world points), the fitted circle, and the true
    trees ``(xy (T, 2), radius (T,))`` nearby when the log has them."""
    fig = go.Figure()
    symbols = {"frontend": "triangle-up", "window": "square", "reviewed": "circle", "global": "circle"}
    for name, xy in clouds.items():
        fig.add_trace(go.Scatter(x=xy[:, 0], y=xy[:, 1], mode="markers", name=f"on {name}",
                                   marker={"size": 4, "color": css(TRAJ_COLOURS.get(name, (90, 90, 90))), "symbol": symbols.get(name, "circle")}))
    a = np.linspace(0, 2 * np.pi, 73)
    fig.add_trace(go.Scatter(x=centre_xy[0] + radius_m * np.cos(a), y=centre_xy[1] + radius_m * np.sin(a), mode="lines",
                             name=f"fitted r={radius_m:.2f} m", line={"color": css(TRAJ_COLOURS["global"]), "width": 2, "dash": "dot"}))
    if truth is not None:
        for k, (c, r) in enumerate(zip(truth[0], truth[1], strict=False)):
            fig.add_trace(go.Scatter(x=c[0] + r * np.cos(a), y=c[1] + r * np.sin(a), mode="lines", name="true contour",
                                     showlegend=k == 0, line={"color": "black", "width": 1.5}))
    return _layout(fig, f"tree #{tree_id}", height=320, equal=True)


def validation_table(report: ValidationReport) -> str:
    """The log validator's findings as markdown."""
    lines = [f"**Log validation: {'OK' if report.ok else 'errors'}**, {report.skipped_messages} messages skipped", ""]
    if report.issues:
        lines += ["| severity | stream | kind | message |", "| --- | --- | --- | --- |"]
        for i in report.issues:
            msg = i.message.replace("|", "\\|")
            lines.append(f"| {i.severity.value} | {i.stream} | {i.kind} | {msg} (×{i.count}) |")
    else:
        lines.append("No issues found.")
    stats = {k: v for k, v in report.stats.items() if isinstance(v, (int, float))}
    if stats:
        lines += ["", "| figure | value |", "| --- | --- |"] + [f"| {k} | {v:.4g} |" for k, v in stats.items()]
    return "\n".join(lines)


def relative_odometry(frontend_poses: np.ndarray, i: int, j: int) -> np.ndarray:
    """Pose of keyframe j in the frame of keyframe i by the front-end's trajectory."""
    return relative(frontend_poses[i], frontend_poses[j])
