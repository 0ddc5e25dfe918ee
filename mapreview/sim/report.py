"""The tracking report of a simulated flight, like the paper's Fig. 8: reference vs true
position in x and y over time and the tracking error, as a PNG (matplotlib, Agg) and JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from mapreview.errors import ExportError

if TYPE_CHECKING:
    from mapreview.sim.simulate import SimResult


def write_report(result: SimResult, out_dir: Path) -> list[Path]:
    """Write ``<stem>_tracking.png`` and ``<stem>_tracking.json`` into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{out_dir}: cannot create the report folder ({exc.strerror})") from exc
    stem = result.path.stem
    png = out_dir / f"{stem}_tracking.png"
    js = out_dir / f"{stem}_tracking.json"

    t = result.t_s
    fig = plt.figure(figsize=(12, 7), dpi=90)
    grid = fig.add_gridspec(3, 2, width_ratios=[1.6, 1.0])
    for row, (axis, name) in enumerate(((0, "x"), (1, "y"))):
        ax = fig.add_subplot(grid[row, 0])
        ax.plot(t, result.ref_position_m[:, axis], "k--", lw=1.0, label="reference")
        ax.plot(t, result.position_m[:, axis], "C0", lw=1.0, label="true")
        ax.set_ylabel(f"{name} (m)")
        ax.grid(alpha=0.3)
        if row == 0:
            ax.legend(loc="upper right", fontsize=8)
            ax.set_title("Reference vs true position (ENU, map frame)")
    ax = fig.add_subplot(grid[2, 0])
    tr = result.tracking
    ax.plot(t, result.tracking_error_m[:, 0], "C1", lw=1.0, label=f"x error (max {tr['max_x_m']:.2f} m)")
    ax.plot(t, result.tracking_error_m[:, 1], "C2", lw=1.0, label=f"y error (max {tr['max_y_m']:.2f} m)")
    ax.set_xlabel("time since take-off (s)")
    ax.set_ylabel("error (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax = fig.add_subplot(grid[:, 1])
    w = result.world
    for (x, y), r in zip(w.trees_xy, w.tree_radius_m, strict=True):
        ax.add_patch(Circle((x, y), r, color="saddlebrown", alpha=0.8))
    for poly, kind in zip(w.blobs, w.blob_kind, strict=True):
        ax.fill(poly[:, 0], poly[:, 1], color="olivedrab" if kind == "bush" else "peru", alpha=0.5, lw=0)
    for p0, p1 in zip(w.seg_p0, w.seg_p1, strict=True):
        ax.plot([p0[0], p1[0]], [p0[1], p1[1]], color="0.3", lw=1.5)
    ax.plot(result.ref_position_m[:, 0], result.ref_position_m[:, 1], "k--", lw=0.8)
    ax.plot(result.position_m[:, 0], result.position_m[:, 1], "C0", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlim(w.bounds[0] - 0.5, w.bounds[2] + 0.5)
    ax.set_ylim(w.bounds[1] - 0.5, w.bounds[3] + 0.5)
    what = f"{w.n_trees} poles, {len(w.pillars_xy)} pillars" if w.scenario == "indoor" else f"{w.n_trees} trees"
    ax.set_title(f"{w.scenario}: {what}, top view")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)

    data = {
        "log": str(result.path),
        "scenario": result.config.scenario,
        "seed": result.config.seed,
        "duration_s": result.config.duration_s,
        "controller_feedback": result.config.controller_feedback,
        "path_length_m": result.reference.path_length_m,
        "cruise_speed_mps": result.reference.cruise_speed_mps,
        "tracking": tr,
        "paper_fig8_reference_m": {"x": 0.2, "y": 0.5},
        "world": w.counts(),
        "topics": result.topics,
        "size_bytes": result.size_bytes,
    }
    js.write_text(json.dumps(data, indent=2, sort_keys=True))
    return [png, js]
