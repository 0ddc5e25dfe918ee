"""What ``mapreview info`` prints: a Flight's streams, laser geometry and validation report."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mapreview.jsonable import jsonable
from mapreview.types import Flight, PoseStream

ROLE_ORDER = {"scan": 0, "imu": 1, "height": 2, "odometry": 3, "truth": 4, "truth_trees": 5, "reference": 6, "tf": 7,
              "": 8}


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def _pose_summary(p: PoseStream | None) -> dict[str, Any] | None:
    if p is None:
        return None
    xy = p.position_m[:, :2]
    length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
    return {"topic": p.topic, "type": p.msg_type, "count": len(p), "frame_id": p.frame_id, "path_length_m": length}


def _transform(t: object) -> dict[str, Any] | None:
    if t is None:
        return None
    return {
        "parent": t.parent,  # type: ignore[attr-defined]
        "child": t.child,  # type: ignore[attr-defined]
        "translation_m": [float(x) for x in t.translation_m],  # type: ignore[attr-defined]
        "rotation_xyzw": [float(x) for x in t.rotation_xyzw],  # type: ignore[attr-defined]
    }


def info_dict(flight: Flight) -> dict[str, Any]:
    """The content of :func:`format_info` as a JSON-serialisable dict."""
    g = flight.scan.geometry
    streams = sorted(flight.streams, key=lambda s: (ROLE_ORDER.get(s.role, 9), s.topic))
    per_stream = flight.report.stats.get("streams", {})
    choice = flight.scan_choice
    unused_lasers = set(choice.candidates[1:]) if choice is not None else set()
    out = {
        "paths": [str(p) for p in flight.paths],
        "size_bytes": flight.size_bytes,
        "duration_s": flight.duration_s,
        "start_ns": flight.start_ns,
        "end_ns": flight.end_ns,
        "streams": [
            {"topic": s.topic, "type": s.msg_type, "count": s.count, "rate_hz": s.rate_hz,
             "median_rate_hz": per_stream.get(s.topic, {}).get("rate_hz"),
             "first_ns": s.first_ns, "last_ns": s.last_ns, "role": s.role,
             "unused_laser": s.topic in unused_lasers}
            for s in streams
        ],
        "scan_choice": None if choice is None else {
            "topic": choice.topic, "rule": choice.rule, "reason": choice.reason,
            "candidates": list(choice.candidates),
            "options": [f"--scan-topic {t}" for t in choice.candidates[1:]],
        },
        "laser": {
            "topic": flight.scan.topic,
            "type": flight.scan.msg_type,
            "scans": len(flight.scan),
            "beams": g.n_beams,
            "fov_deg": math.degrees(g.fov_rad),
            "resolution_deg": math.degrees(g.angle_increment_rad),
            "angle_min_rad": g.angle_min_rad,
            "angle_max_rad": g.angle_min_rad + g.fov_rad,
            "range_min_m": g.range_min_m,
            "range_max_m": g.range_max_m,
            "frame_id": g.frame_id,
            "has_intensities": flight.scan.intensities is not None,
        },
        "imu": None if flight.imu is None else {
            "topic": flight.imu.topic, "count": len(flight.imu), "frame_id": flight.imu.frame_id,
            "has_orientation": flight.imu.has_orientation,
        },
        "height": None if flight.height is None else {
            "topic": flight.height.topic, "type": flight.height.msg_type, "source": flight.height.source.value,
            "count": len(flight.height),
        },
        "odometry": None if flight.odometry is None else {
            **(_pose_summary(flight.odometry) or {}), "is_reference": flight.odometry_is_reference},
        "truth": _pose_summary(flight.truth),
        "reference": _pose_summary(flight.reference),
        "truth_trees": None if flight.truth_trees is None else {"count": len(flight.truth_trees)},
        "T_body_laser": _transform(flight.T_body_laser),
        "T_body_imu": _transform(flight.T_body_imu),
        "validation": {
            "ok": flight.report.ok,
            "skipped_messages": flight.report.skipped_messages,
            "issues": [
                {"severity": i.severity.value, "stream": i.stream, "kind": i.kind, "message": i.message, "count": i.count}
                for i in flight.report.issues
            ],
            "stats": flight.report.stats,
        },
    }
    return jsonable(out)


def format_info(flight: Flight) -> str:
    """Human text, like ``ros2 bag info`` but about what the review needs."""
    d = info_dict(flight)
    lines = []
    files = ", ".join(d["paths"])
    lines.append(f"Files:      {files}")
    lines.append(f"Size:       {_mb(flight.size_bytes)}")
    lines.append(f"Duration:   {flight.duration_s:.3f} s (laser timeline)")
    lines.append(f"Scans:      {len(flight.scan)}")
    lines.append("")
    lines.append("Streams:")
    # rate: count over the stream's span; median: 1 / median period of the header stamps
    rows = [("topic", "type", "count", "rate", "median", "role")]
    for s in d["streams"]:
        med = s["median_rate_hz"]
        role = s["role"] or ("laser, not used" if s["unused_laser"] else "-")
        if s["role"] == "scan" and d["scan_choice"]:
            role = "scan (used)"
        rows.append((s["topic"], s["type"], str(s["count"]), f"{s['rate_hz']:.2f} Hz",
                     f"{med:.2f} Hz" if med else "-", role))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        cells = (c.rjust(w) if i in (2, 3, 4) else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
        lines.append("  " + "  ".join(cells).rstrip())
    g = d["laser"]
    lines.append("")
    if d["scan_choice"]:
        c = d["scan_choice"]
        lines.append(f"Lasers:     {c['reason']}")
        lines.append(f"            (rule: --scan-topic, then names, then /tf_static mounting, then most messages; "
                     f"decided by: {c['rule']})")
    lines.append(f"Laser ({g['topic']}, frame {g['frame_id'] or '?'}):")
    lines.append(f"  beams {g['beams']}, field of view {g['fov_deg']:.1f} deg, resolution {g['resolution_deg']:.3f} deg, "
                 f"range {g['range_min_m']:g}-{g['range_max_m']:g} m"
                 f"{', intensities' if g['has_intensities'] else ''}")
    for key, label in (("T_body_laser", "laser in body"), ("T_body_imu", "imu in body")):
        t = d[key]
        if t:
            x, y, z = t["translation_m"]
            lines.append(f"  {label}: {t['parent']} -> {t['child']}: [{x:.4f}, {y:.4f}, {z:.4f}] m")
    if d["imu"]:
        lines.append(f"IMU:        {d['imu']['topic']} ({d['imu']['count']} samples, orientation "
                     f"{'yes' if d['imu']['has_orientation'] else 'no'})")
    if d["height"]:
        lines.append(f"Height:     {d['height']['topic']} ({d['height']['source']}, {d['height']['count']} samples)")
    for key, label in (("odometry", "Odometry:"), ("truth", "Truth:"), ("reference", "Reference:")):
        p = d[key]
        if p:
            length = p["path_length_m"]  # None when not finite
            note = " — the reference itself (corrected log), not used" if p.get("is_reference") else ""
            lines.append(f"{label:<11} {p['topic']} ({p['type'].split('/')[-1]}, {p['count']} poses, "
                         f"frame {p['frame_id'] or '?'}, path {'?' if length is None else f'{length:.1f}'} m){note}")
    if d["truth_trees"]:
        lines.append(f"Trees:      {d['truth_trees']['count']} ground-truth trees")
    v = d["validation"]
    lines.append("")
    stats = v["stats"]
    share = stats.get("invalid_range_share")
    lines.append(f"Validation: {'ok' if v['ok'] else 'ERRORS'}, {len(v['issues'])} finding(s), "
                 f"{v['skipped_messages']} damaged message(s) skipped"
                 + (f", invalid ranges {100 * share:.1f}%" if share is not None else ""))
    for i in v["issues"]:
        lines.append(f"  [{i['severity']}] {i['stream']}: {i['kind']}: {i['message']}")
    return "\n".join(lines)
