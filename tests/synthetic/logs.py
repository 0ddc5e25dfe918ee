"""Small logs in every supported container, written by rosbags' and mcap's own writers with
non-default topic names: ``make_messages`` builds a flight's messages, ``write_log`` writes
them as ``bag``, ``db3``, ``ros2mcap``, ``mcap`` or ``mcap_ros1``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_NUMPY = {"float32": np.float32, "float64": np.float64, "int8": np.int8, "uint8": np.uint8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
          "int64": np.int64, "uint64": np.uint64, "bool": np.bool_, "byte": np.uint8, "char": np.uint8}

TOPICS = {
    "scan": "/lidar/front_2d",
    "imu": "/sensors/imu_main",
    "height": "/alt/lidar_down",
    "truth": "/mocap/body_odom",
    "trees": "/world/forest_trees",
    "reference": "/plan/reference_route",
    "tf_static": "/tf_static",
}


def _store(ros1: bool):
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import get_types_from_msg

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.fielddefs:  # the Noetic store lacks it
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return store


def _default(store, nodetype: int, desc):
    if nodetype == 1:  # base
        name = desc[0]
        return "" if name == "string" else _NUMPY[name](0)
    if nodetype == 2:  # nested message
        return _obj(store, desc, {})
    sub, length = desc
    if sub[0] == 1 and sub[1][0] != "string":
        return np.zeros(length if nodetype == 3 else 0, _NUMPY[sub[1][0]])
    return [_default(store, *sub) for _ in range(length if nodetype == 3 else 0)]


def _obj(store, typename: str, values: dict):
    """A rosbags message object from a nested dict; missing fields take their defaults."""
    fields = store.fielddefs[typename][1]
    kwargs = {}
    for fname, (nodetype, desc) in fields:
        if fname not in values:
            kwargs[fname] = _default(store, nodetype, desc)
            continue
        v = values[fname]
        if nodetype == 1:
            kwargs[fname] = v if desc[0] == "string" else _NUMPY[desc[0]](v)
        elif nodetype == 2:
            kwargs[fname] = _obj(store, desc, v)
        else:
            sub = desc[0]
            if sub[0] == 1 and sub[1][0] != "string":
                kwargs[fname] = np.asarray(v, _NUMPY[sub[1][0]])
            elif sub[0] == 2:
                kwargs[fname] = [_obj(store, sub[1], x) for x in v]
            else:
                kwargs[fname] = list(v)
    return store.types[typename](**kwargs)


def _hdr(stamp_ns: int, frame: str) -> dict:
    return {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": frame}


def make_messages(seed: int = 0, n_scans: int = 25, beams: int = 541, t0_ns: int = 1_700_000_000_000_000_000,
                  topics: dict[str, str] | None = None, multiecho: bool = False):
    """A small flight as ``(topic, msgtype, dict, log_ns)`` rows plus the expected arrays."""
    tp = dict(TOPICS, **(topics or {}))
    rng = np.random.default_rng(seed)
    rows = []
    exp: dict = {"scan_stamps": [], "ranges": [], "imu_stamps": [], "gyro": [], "accel": [], "quat": []}
    tf = {"transforms": [
        {"header": _hdr(t0_ns, "base_link"), "child_frame_id": "laser_front",
         "transform": {"translation": {"x": 0.2, "y": 0.0, "z": 0.05},
                       "rotation": {"x": 0.0, "y": 0.0, "z": float(np.sin(0.05)), "w": float(np.cos(0.05))}}},
        {"header": _hdr(t0_ns, "base_link"), "child_frame_id": "imu_link",
         "transform": {"translation": {"x": 0.0, "y": 0.01, "z": 0.0}, "rotation": {"w": 1.0}}},
    ]}
    rows.append((tp["tf_static"], "tf2_msgs/msg/TFMessage", tf, t0_ns))
    inc = np.deg2rad(270.0) / (beams - 1)
    for k in range(n_scans):
        t = t0_ns + k * 100_000_000 + 1_000_000
        r = rng.uniform(0.5, 29.0, beams).astype(np.float32)
        r[rng.integers(0, beams, 20)] = np.inf
        r[rng.integers(0, beams, 3)] = np.nan
        exp["scan_stamps"].append(t)
        exp["ranges"].append(r)
        geo = {"header": _hdr(t, "laser_front"), "angle_min": -np.deg2rad(135.0), "angle_max": np.deg2rad(135.0),
               "angle_increment": inc, "time_increment": 0.0, "scan_time": 0.1, "range_min": 0.1,
               "range_max": 30.0}
        if multiecho:
            # two echoes where the second is the stronger one: "first" and "strongest" differ
            second = (r + 1.0).astype(np.float32)
            geo["ranges"] = [{"echoes": [float(a), float(b)]} for a, b in zip(r, second, strict=True)]
            geo["intensities"] = [{"echoes": [10.0, 50.0]} for _ in range(beams)]
            exp.setdefault("second", []).append(second)
            rows.append((tp["scan"], "sensor_msgs/msg/MultiEchoLaserScan", geo, t + 2_000_000))
        else:
            geo["ranges"] = r
            geo["intensities"] = rng.uniform(0, 100, beams).astype(np.float32)
            rows.append((tp["scan"], "sensor_msgs/msg/LaserScan", geo, t + 2_000_000))
    for k in range(n_scans * 10):
        t = t0_ns + k * 10_000_000
        g = rng.normal(0, 0.1, 3)
        a = rng.normal(0, 0.2, 3) + [0, 0, 9.81]
        yaw = 0.01 * k
        q = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
        exp["imu_stamps"].append(t)
        exp["gyro"].append(g)
        exp["accel"].append(a)
        exp["quat"].append(q)
        rows.append((tp["imu"], "sensor_msgs/msg/Imu", {
            "header": _hdr(t, "imu_link"),
            "orientation": dict(zip("xyzw", q, strict=True)),
            "angular_velocity": dict(zip("xyz", g, strict=True)),
            "linear_acceleration": dict(zip("xyz", a, strict=True)),
        }, t + 500_000))
    for k in range(n_scans * 2):
        t = t0_ns + k * 50_000_000
        rows.append((tp["height"], "sensor_msgs/msg/Range", {
            "header": _hdr(t, "range_down"), "min_range": 0.05, "max_range": 40.0, "range": 1.5 + 0.01 * k,
        }, t))
        rows.append((tp["truth"], "nav_msgs/msg/Odometry", {
            "header": _hdr(t, "map"), "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": 0.1 * k, "y": 0.05 * k, "z": 1.5},
                              "orientation": {"z": float(np.sin(0.005 * k)), "w": float(np.cos(0.005 * k))}}},
        }, t))
    exp["truth_x"] = 0.1 * np.arange(n_scans * 2)
    trees_xy = rng.uniform(-20, 20, (7, 2))
    trees_r = rng.uniform(0.05, 0.4, 7)
    exp["trees_xy"], exp["trees_r"] = trees_xy, trees_r
    rows.append((tp["trees"], "visualization_msgs/msg/MarkerArray", {"markers": [
        {"header": _hdr(t0_ns, "map"), "id": i, "type": 3, "action": 0,
         "pose": {"position": {"x": float(x), "y": float(y), "z": 1.0}, "orientation": {"w": 1.0}},
         "scale": {"x": 2 * float(rr), "y": 2 * float(rr), "z": 2.0}}
        for i, ((x, y), rr) in enumerate(zip(trees_xy, trees_r, strict=True))
    ]}, t0_ns))
    rows.append((tp["reference"], "nav_msgs/msg/Path", {"header": _hdr(t0_ns, "map"), "poses": [
        {"header": _hdr(t0_ns + i * 1_000_000_000, "map"),
         "pose": {"position": {"x": float(i), "y": 0.0, "z": 1.5}, "orientation": {"w": 1.0}}}
        for i in range(5)
    ]}, t0_ns))
    rows.sort(key=lambda r: r[3])
    for key in ("scan_stamps", "imu_stamps"):
        exp[key] = np.asarray(exp[key], np.int64)
    for key in ("ranges", "gyro", "accel", "quat", "second"):
        if key in exp:
            exp[key] = np.asarray(exp[key])
    return rows, exp


def _ros1(typename: str) -> str:
    return typename.replace("/msg/", "/")


def write_log(path: Path, fmt: str, rows) -> Path:
    """Write ``rows`` as ``fmt``: "bag" (ROS1), "db3"/"ros2mcap" (ROS2 bag folder via rosbags),
    "mcap" (bare, ROS2 CDR via mcap-ros2-support) or "mcap_ros1" (bare, ROS1 encoding via mcap).
    Returns the path to open."""
    if fmt == "bag":
        from rosbags.rosbag1 import Writer

        store = _store(True)
        with Writer(path) as w:
            conns = {}
            for topic, ty, d, t in rows:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, ty, typestore=store)
                w.write(conns[topic], t, store.serialize_ros1(_obj(store, ty, d), ty))
        return path
    if fmt in ("db3", "ros2mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        store = _store(False)
        plugin = StoragePlugin.SQLITE3 if fmt == "db3" else StoragePlugin.MCAP
        with Writer(path, version=9, storage_plugin=plugin) as w:
            conns = {}
            for topic, ty, d, t in rows:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, ty, typestore=store)
                w.write(conns[topic], t, store.serialize_cdr(_obj(store, ty, d), ty))
        return path
    if fmt == "mcap":
        from mcap_ros2.writer import Writer

        store = _store(False)
        with path.open("wb") as f:
            w = Writer(f)
            schemas = {}
            for topic, ty, d, t in rows:
                if ty not in schemas:
                    schemas[ty] = w.register_msgdef(ty, store.generate_msgdef(ty, ros_version=2)[0])
                w.write_message(topic, schemas[ty], _plain(d), log_time=t, publish_time=t)
            w.finish()
        return path
    if fmt == "mcap_ros1":
        from mcap.writer import Writer

        store = _store(True)
        with path.open("wb") as f:
            w = Writer(f)
            w.start(profile="ros1", library="tests")
            schemas, chans = {}, {}
            for topic, ty, d, t in rows:
                if ty not in schemas:
                    text = store.generate_msgdef(ty, ros_version=1)[0]
                    schemas[ty] = w.register_schema(_ros1(ty), "ros1msg", text.encode())
                if topic not in chans:
                    chans[topic] = w.register_channel(topic, "ros1", schemas[ty])
                w.add_message(chans[topic], log_time=t, data=store.serialize_ros1(_obj(store, ty, d), ty),
                              publish_time=t)
            w.finish()
        return path
    raise ValueError(fmt)


def _plain(d):
    """Dicts for mcap-ros2's encoder: numpy arrays become lists."""
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, np.generic):
        return d.item()
    return d


def mutate(good: bytes, seed: int) -> bytes:
    """The fuzz tests' damage of a file's bytes: by ``seed % 3``, flip 1..8 random bytes,
    truncate anywhere, or both; the same seed gives the same bytes."""
    rng = np.random.default_rng(seed)
    data = bytearray(good)
    mode = seed % 3
    if mode in (0, 2):  # flip 1..8 random bytes
        for pos in rng.integers(0, len(data), rng.integers(1, 9)):
            data[pos] ^= int(rng.integers(1, 256))
    if mode in (1, 2):  # truncate anywhere
        data = data[: int(rng.integers(0, len(data)))]
    return bytes(data)
