"""An MCAP (ROS 2 CDR) of the maps that Foxglove opens beside the original log.

Topics, all in frame ``map`` (the world frame, ENU):

* ``/mapreview/path/<kind>`` ``nav_msgs/msg/Path`` one per trajectory;
* ``/mapreview/map`` ``sensor_msgs/msg/PointCloud2`` fields ``x y z keyframe`` (float32);
* ``/mapreview/trees`` ``visualization_msgs/msg/MarkerArray`` one cylinder per tree (diameter
  at flight height, 3 m tall around the flight height) plus its id as text.

Messages are built and serialised with rosbags' typestore (ROS 2 Humble definitions) and their
full message definitions are stored as ``ros2msg`` schemas, so any ROS 2 MCAP reader decodes
them. Every message is stamped at the log's first scan so it is visible for the whole playback.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview.geometry import quat_from_yaw
from mapreview.lazy import lazy_module
from mapreview.types import MapCloud, TreeInventory

if TYPE_CHECKING:
    import mcap.writer as mcap_writer
    import rosbags.typesys as typesys
    from rosbags.typesys.store import Typestore
else:
    mcap_writer = lazy_module("mcap.writer")
    typesys = lazy_module("rosbags.typesys")

FRAME = "map"
TREE_HEIGHT_M = 3.0


def _store() -> Typestore:
    return typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)


def _header(ts: Typestore, stamp_ns: int, frame: str = FRAME) -> Any:
    T = ts.types
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
        frame_id=frame,
    )


def _pose(ts: Typestore, x: float, y: float, z: float, yaw: float) -> Any:
    T = ts.types
    q = quat_from_yaw(yaw)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def path_msg(ts: Typestore, stamp_ns: np.ndarray, poses: np.ndarray, z_m: np.ndarray, header_ns: int) -> Any:
    """``nav_msgs/msg/Path`` of ``(K, 3)`` poses at heights ``z_m`` ``(K,)``."""
    T = ts.types
    items = [
        T["geometry_msgs/msg/PoseStamped"](header=_header(ts, int(s)), pose=_pose(ts, p[0], p[1], z, p[2]))
        for s, p, z in zip(stamp_ns, poses, z_m, strict=True)
    ]
    return T["nav_msgs/msg/Path"](header=_header(ts, header_ns), poses=items)


def cloud_msg(ts: Typestore, cloud: MapCloud, header_ns: int) -> Any:
    """``sensor_msgs/msg/PointCloud2``, one row, little-endian float32 ``x y z keyframe``."""
    T = ts.types
    PF: Any = T["sensor_msgs/msg/PointField"]  # the generated class; its constants are not in the stubs
    data = np.column_stack([cloud.xyz_m.astype(np.float32), cloud.keyframe.astype(np.float32)])
    data = np.ascontiguousarray(data, dtype="<f4")
    fields = [PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, n in enumerate(["x", "y", "z", "keyframe"])]
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, header_ns), height=1, width=len(cloud), fields=fields, is_bigendian=False,
        point_step=16, row_step=16 * len(cloud), data=data.view(np.uint8).reshape(-1), is_dense=True,
    )


def trees_msg(ts: Typestore, inventory: TreeInventory, z_m: float, header_ns: int) -> Any:
    """``visualization_msgs/msg/MarkerArray``: a cylinder and a text label per tree."""
    T = ts.types
    M: Any = T["visualization_msgs/msg/Marker"]
    V3 = T["geometry_msgs/msg/Vector3"]
    RGBA = T["std_msgs/msg/ColorRGBA"]
    empty_texture = T["sensor_msgs/msg/CompressedImage"](header=_header(ts, 0, ""), format="", data=np.zeros(0, np.uint8))
    mesh = T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8))
    forever = T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0)

    def marker(ns: str, i: int, kind: int, pose: Any, scale: Any, color: Any, text: str = "") -> Any:
        return M(
            header=_header(ts, header_ns), ns=ns, id=int(i), type=kind, action=M.ADD, pose=pose, scale=scale,
            color=color, lifetime=forever, frame_locked=False, points=[], colors=[], texture_resource="",
            texture=empty_texture, uv_coordinates=[], text=text, mesh_resource="", mesh_file=mesh,
            mesh_use_embedded_materials=False,
        )

    markers = []
    for i, (xy, r) in enumerate(zip(inventory.xy_m, inventory.radius_m, strict=True)):
        d = float(2 * r)
        markers.append(marker("trees", i, M.CYLINDER, _pose(ts, xy[0], xy[1], z_m, 0.0), V3(x=d, y=d, z=TREE_HEIGHT_M), RGBA(r=0.55, g=0.35, b=0.15, a=0.9)))
        markers.append(marker(
            "tree_ids", i, M.TEXT_VIEW_FACING, _pose(ts, xy[0], xy[1], z_m + TREE_HEIGHT_M / 2 + 0.3, 0.0),
            V3(x=0.0, y=0.0, z=0.4), RGBA(r=1.0, g=1.0, b=1.0, a=1.0), text=f"{i} ⌀{d * 100:.0f} cm",
        ))
    return T["visualization_msgs/msg/MarkerArray"](markers=markers)


def write_mcap(
    path: str | Path,
    *,
    trajectories: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    cloud: MapCloud,
    inventory: TreeInventory,
    start_ns: int,
    flight_height_m: float,
) -> Path:
    """Write the MCAP. ``trajectories`` maps a kind to ``(stamp_ns (K,), poses (K, 3), z_m (K,))``."""
    ts = _store()
    path = Path(path)
    messages = [(f"/mapreview/path/{kind}", "nav_msgs/msg/Path", path_msg(ts, *traj, start_ns)) for kind, traj in trajectories.items()]
    messages.append(("/mapreview/map", "sensor_msgs/msg/PointCloud2", cloud_msg(ts, cloud, start_ns)))
    messages.append(("/mapreview/trees", "visualization_msgs/msg/MarkerArray", trees_msg(ts, inventory, flight_height_m, start_ns)))
    with path.open("wb") as f:
        writer = mcap_writer.Writer(f, compression=mcap_writer.CompressionType.ZSTD)
        writer.start(profile="ros2", library="mapreview")
        schemas: dict[str, int] = {}
        for topic, typename, msg in messages:
            if typename not in schemas:
                text, _ = ts.generate_msgdef(typename, ros_version=2)
                schemas[typename] = writer.register_schema(name=typename, encoding="ros2msg", data=text.encode())
            channel = writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schemas[typename])
            data = bytes(ts.serialize_cdr(msg, typename))
            writer.add_message(channel, log_time=int(start_ns), publish_time=int(start_ns), data=data, sequence=0)
        writer.finish()  # type: ignore[no-untyped-call]  # mcap's Writer.finish has no annotations
    return path
