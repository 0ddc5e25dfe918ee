"""What a simulated flight produced (:class:`SimResult`: its summary), and its tracking report
like the paper's Fig. 8: reference vs true position in x and y over time and the tracking
error, as a PNG (matplotlib, Agg) and JSON."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapreview.config import SimConfig
from mapreview.errors import ExportError
from mapreview.logs.writer import format_for
from mapreview.sim.reference import Reference
from mapreview.sim.world import World
from mapreview.types import TreeMap


@dataclass(frozen=True)
class SimResult:
    """What :func:`simulate` produced. Arrays are at the truth rate; times in seconds from take-off
    (``stamp_ns`` on the log's clock); positions ENU in the ``map`` frame."""

    path: Path
    config: SimConfig
    world: World
    reference: Reference
    t_s: np.ndarray
    stamp_ns: np.ndarray
    position_m: np.ndarray
    yaw_rad: np.ndarray
    ref_position_m: np.ndarray
    tracking_error_m: np.ndarray  # (N, 2): true − reference, x and y
    tracking: dict[str, float]
    topics: dict[str, int]
    size_bytes: int
    feedback_note: str = ""
    report_files: list[Path] = field(default_factory=list)

    @property
    def trees(self) -> TreeMap:
        return TreeMap(self.world.trees_xy.copy(), self.world.tree_radius_m.copy())

    @property
    def poses2d(self) -> np.ndarray:
        """``(N, 3)`` true ``(x, y, yaw)`` of base_link in map."""
        return np.column_stack([self.position_m[:, :2], self.yaw_rad])

    def summary(self) -> str:
        c = self.config
        w = self.world.counts()
        lines = [
            f"{self.path} ({self.size_bytes / 1e6:.2f} MB, {format_for(self.path, c.format)}, {c.compression}): "
            f"{c.scenario}, seed {c.seed}, {c.duration_s:.0f} s",
            f"controller fed by {self.feedback_note or c.controller_feedback}",
            "world: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in w.items() if v),
            f"path: {self.reference.path_length_m:.1f} m at {self.reference.cruise_speed_mps:.2f} m/s "
            f"(figure-eight through the take-off point)",
            "topics: " + ", ".join(f"{k} x{v}" for k, v in self.topics.items()),
            (
                f"tracking error after take-off: x rms {self.tracking['rms_x_m']:.3f} m, max "
                f"{self.tracking['max_x_m']:.3f} m; y rms {self.tracking['rms_y_m']:.3f} m, max "
                f"{self.tracking['max_y_m']:.3f} m (paper Fig. 8, real flight: 0.2 m and 0.5 m)"
            ),
        ]
        for p in self.report_files:
            lines.append(f"report: {p}")
        return "\n".join(lines)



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
