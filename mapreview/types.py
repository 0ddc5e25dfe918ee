"""The values that flow between the stages (see DESIGN.md).

Frozen dataclasses of numpy arrays. Conventions, everywhere:

* time is ``int64`` nanoseconds of the log's clock (``stamp_ns``);
* frames follow REP-103: world ENU, body FLU; a 2D pose is ``(x, y, yaw)`` in metres and
  radians, an array of poses is ``(N, 3)``; quaternions are ``(x, y, z, w)``;
* accelerometers give specific force (+9.81 m/s^2 on z at rest);
* laser ranges follow REP-117: ``+inf`` no return within range, ``-inf`` too close, ``NaN``
  erroneous.

Stages return new values and never change their inputs, so the app can keep the initial and
the optimized results side by side.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapreview.geometry import yaw_from_quat

# --------------------------------------------------------------------------------------------
# Flight: what a log holds (mapreview.logs)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LaserGeometry:
    """Geometry of a planar laser scanner as in ``sensor_msgs/LaserScan``."""

    angle_min_rad: float
    angle_increment_rad: float
    n_beams: int
    range_min_m: float
    range_max_m: float
    frame_id: str = ""
    scan_time_s: float = 0.0

    @property
    def angles_rad(self) -> np.ndarray:
        """``(n_beams,)`` beam angles in the laser frame, counter-clockwise from +x."""
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.n_beams)

    @property
    def fov_rad(self) -> float:
        return self.angle_increment_rad * max(self.n_beams - 1, 0)


@dataclass(frozen=True)
class ScanStream:
    """All scans of one laser topic.

    ``ranges_m`` is ``(N, n_beams)`` float32; ``intensities`` the same shape or ``None``.
    When the beam count changes inside a log, scans are resampled to the first geometry's
    count and the change is reported by the validator.
    """

    topic: str
    msg_type: str
    stamp_ns: np.ndarray
    ranges_m: np.ndarray
    geometry: LaserGeometry
    intensities: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class ImuStream:
    """``sensor_msgs/Imu`` samples in the IMU frame (FLU).

    ``orientation_xyzw`` ``(N, 4)`` (rows of NaN when the IMU gives none, i.e. covariance[0]
    == -1), ``angular_velocity_radps`` ``(N, 3)``, ``specific_force_mps2`` ``(N, 3)``.
    """

    topic: str
    stamp_ns: np.ndarray
    orientation_xyzw: np.ndarray
    angular_velocity_radps: np.ndarray
    specific_force_mps2: np.ndarray
    frame_id: str = ""

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def has_orientation(self) -> bool:
        return bool(len(self)) and bool(np.isfinite(self.orientation_xyzw).all(axis=1).any())


class HeightSource(str, enum.Enum):
    RANGE = "range"  # downward sensor_msgs/Range
    PRESSURE = "pressure"  # sensor_msgs/FluidPressure converted to altitude
    POSE = "pose"  # the z of a pose topic


@dataclass(frozen=True)
class HeightStream:
    """Height above the take-off point (or ground for a range finder), metres, ``(N,)``."""

    topic: str
    msg_type: str
    source: HeightSource
    stamp_ns: np.ndarray
    height_m: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class PoseStream:
    """A stream of 3D poses ``T_world_body``: ``position_m`` ``(N, 3)``, ``orientation_xyzw``
    ``(N, 4)``. Used for ground truth and for the simulator's reference trajectory."""

    topic: str
    msg_type: str
    stamp_ns: np.ndarray
    position_m: np.ndarray
    orientation_xyzw: np.ndarray
    frame_id: str = ""

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def yaw_rad(self) -> np.ndarray:
        return yaw_from_quat(self.orientation_xyzw)

    @property
    def poses2d(self) -> np.ndarray:
        """``(N, 3)`` planar poses ``(x, y, yaw)``."""
        return np.column_stack([self.position_m[:, 0], self.position_m[:, 1], self.yaw_rad])


@dataclass(frozen=True)
class TreeMap:
    """Trees as circles in the world frame: ``xy_m`` ``(K, 2)``, ``radius_m`` ``(K,)``.

    The ground-truth forest of a simulated log, or an exported inventory."""

    xy_m: np.ndarray
    radius_m: np.ndarray

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])


@dataclass(frozen=True)
class ScanChoice:
    """Which laser topic was used when the log holds several (``Flight.scan_choice``).

    ``rule`` is the step of the rule that decided — "configured" (``--scan-topic`` /
    ``logs.scan_topic``), "name" (a horizontal/front-looking name over a vertical/rear one),
    "mounting" (``/tf_static`` puts the other scan planes far from level), "messages" (the most
    messages), "order" (alphabetical, when nothing else tells them apart); ``reason`` says it in
    a sentence; ``candidates`` are every laser topic of the log, the used one first.
    """

    topic: str
    rule: str
    reason: str
    candidates: tuple[str, ...]


@dataclass(frozen=True)
class StaticTransform:
    """A fixed transform ``T_parent_child`` (from ``/tf_static`` or configuration)."""

    parent: str
    child: str
    translation_m: np.ndarray  # (3,)
    rotation_xyzw: np.ndarray  # (4,)


@dataclass(frozen=True)
class StreamInfo:
    """One topic of the log as ``mapreview info`` lists it."""

    topic: str
    msg_type: str
    count: int
    rate_hz: float
    first_ns: int
    last_ns: int
    role: str = ""  # "scan", "imu", "height", "truth", "odometry", "truth_trees", "reference", "tf" or ""


class Severity(str, enum.Enum):
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


@dataclass(frozen=True)
class ValidationIssue:
    """One finding of the log validator, e.g. ``kind="gap"`` on ``stream="/scan"``."""

    severity: Severity
    stream: str
    kind: str
    message: str
    count: int = 1


@dataclass(frozen=True)
class ValidationReport:
    """What the validator found. ``stats`` holds the figures (``invalid_range_share`` ...)."""

    issues: tuple[ValidationIssue, ...] = ()
    stats: dict[str, Any] = field(default_factory=dict)
    skipped_messages: int = 0

    @property
    def ok(self) -> bool:
        return not any(i.severity is Severity.ERROR for i in self.issues)


@dataclass(frozen=True)
class Flight:
    """Everything the pipeline needs from one flight, on one timeline.

    ``T_body_laser`` / ``T_body_imu`` come from ``/tf_static`` or configuration (identity by
    default). ``truth`` is the ground-truth body pose when the log carries it; ``truth_trees``
    and ``reference`` are written by the simulator. ``odometry`` is the wheel odometry of a
    ground robot (``T_odom_body``, e.g. CARMEN ``ODOM`` lines); ``odometry_is_reference`` marks
    odometry that is the reference itself (a corrected log), which the front-end must not use.
    """

    paths: tuple[Path, ...]
    scan: ScanStream
    imu: ImuStream | None = None
    height: HeightStream | None = None
    truth: PoseStream | None = None
    truth_trees: TreeMap | None = None
    reference: PoseStream | None = None
    T_body_laser: StaticTransform | None = None
    T_body_imu: StaticTransform | None = None
    odometry: PoseStream | None = None
    odometry_is_reference: bool = False
    streams: tuple[StreamInfo, ...] = ()
    report: ValidationReport = field(default_factory=ValidationReport)
    size_bytes: int = 0
    scan_choice: ScanChoice | None = None  # set when the log has several laser topics

    @property
    def start_ns(self) -> int:
        return int(self.scan.stamp_ns[0]) if len(self.scan) else 0

    @property
    def end_ns(self) -> int:
        return int(self.scan.stamp_ns[-1]) if len(self.scan) else 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


# --------------------------------------------------------------------------------------------
# FrontEnd: laser odometry + Kalman filter (mapreview.frontend)
# --------------------------------------------------------------------------------------------


class Matcher(str, enum.Enum):
    FEATURES = "features"  # tree features, closed-form rigid transform
    ICP = "icp"  # dense fallback (Open3D)
    PREDICTION = "prediction"  # nothing matched: IMU / constant-velocity prediction only
    FIRST = "first"  # the first keyframe


@dataclass(frozen=True)
class TreeFeatures:
    """Trees seen in one scan, in the body frame (FLU, metres).

    ``xy_m`` ``(F, 2)`` centres, ``radius_m`` ``(F,)``, ``cov_xy`` ``(F, 2, 2)`` centre
    covariance, ``n_points`` ``(F,)``, ``beam_span`` ``(F, 2)`` first/last beam index.
    """

    xy_m: np.ndarray
    radius_m: np.ndarray
    cov_xy: np.ndarray
    n_points: np.ndarray
    beam_span: np.ndarray

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])

    @staticmethod
    def empty() -> TreeFeatures:
        return TreeFeatures(
            xy_m=np.zeros((0, 2)),
            radius_m=np.zeros(0),
            cov_xy=np.zeros((0, 2, 2)),
            n_points=np.zeros(0, dtype=np.int32),
            beam_span=np.zeros((0, 2), dtype=np.int32),
        )


@dataclass(frozen=True)
class FrontEnd:
    """The front-end's result.

    Keyframes (K of them): ``stamp_ns`` ``(K,)``, ``scan_index`` ``(K,)`` into
    ``Flight.scan``, ``poses`` ``(K, 3)`` world ``(x, y, yaw)``, ``z_m`` ``(K,)`` height,
    ``features`` one :class:`TreeFeatures` per keyframe.
    Odometry edges (K-1): ``odom_rel`` ``(K-1, 3)`` pose of keyframe k+1 in the frame of k,
    ``odom_cov`` ``(K-1, 3, 3)`` its covariance (x, y, yaw order, as GTSAM's Pose2).
    Diagnostics per keyframe: ``matcher`` ``(K,)`` of :class:`Matcher` values (str),
    ``inliers`` ``(K,)``, ``residual_m`` ``(K,)``.
    KF state at the IMU rate: ``state_stamp_ns`` ``(M,)``, ``state`` ``(M, 6)`` ENU position
    and velocity.
    """

    stamp_ns: np.ndarray
    scan_index: np.ndarray
    poses: np.ndarray
    z_m: np.ndarray
    features: tuple[TreeFeatures, ...]
    odom_rel: np.ndarray
    odom_cov: np.ndarray
    matcher: np.ndarray
    inliers: np.ndarray
    residual_m: np.ndarray
    state_stamp_ns: np.ndarray
    state: np.ndarray
    timings_s: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


# --------------------------------------------------------------------------------------------
# PoseGraph and Solution (mapreview.backend)
# --------------------------------------------------------------------------------------------


class Decision(str, enum.Enum):
    """A reviewer's decision on a loop closure."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"
    UNDECIDED = "undecided"


class LoopStatus(str, enum.Enum):
    """What the solver did with a loop closure, as the app colours it."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"
    KEPT = "undecided-kept"
    DROPPED = "undecided-dropped"


@dataclass(frozen=True)
class LoopCandidate:
    """A verified loop-closure candidate between keyframes ``i < j`` with its evidence.

    ``rel_pose`` ``(3,)`` pose of j in the frame of i; ``cov`` ``(3, 3)``; ``matches``
    ``(P, 2)`` feature index pairs (into the two keyframes' features), empty ``(0, 2)`` for a
    loop verified by scan matching (:mod:`mapreview.backend.scanloops`: no tree matched;
    ``inliers`` and ``rmse_m`` are then the ICP's point correspondences and their RMSE);
    ``odom_disagreement``
    ``(3,)`` rel_pose minus the front-end's relative pose (yaw wrapped).
    ``injected`` marks candidates planted by tests or benchmarks.
    """

    id: int
    i: int
    j: int
    stamp_i_ns: int
    stamp_j_ns: int
    rel_pose: np.ndarray
    cov: np.ndarray
    matches: np.ndarray
    inliers: int
    rmse_m: float
    odom_disagreement: np.ndarray
    injected: bool = False


@dataclass(frozen=True)
class PoseGraph:
    """Pure data: what the solver optimizes.

    Nodes: ``stamp_ns`` ``(K,)``, ``initial`` ``(K, 3)``, ``z_m`` ``(K,)``.
    Odometry: ``odom_from``/``odom_to`` ``(E,)`` int, ``odom_rel`` ``(E, 3)``, ``odom_cov``
    ``(E, 3, 3)``.
    Landmarks: ``landmark_xy`` ``(L, 2)`` initial world positions, ``landmark_radius_m``
    ``(L,)``; observations ``obs_pose`` ``(O,)``, ``obs_landmark`` ``(O,)``, ``obs_xy`` ``(O, 2)``
    body-frame position, ``obs_cov`` ``(O, 2, 2)``.
    Loop closures: ``loops``, each with evidence. ``loop_landmark_ties`` ``(T, 4)`` int rows
    ``(i, j, landmark a, landmark b)``: the loop between keyframes ``i`` and ``j`` matched a tree
    observed as landmark ``a`` with one observed as ``b`` (the same stem on two passes); the
    solver holds them together exactly when that loop is in.
    ``notes``: remarks on how the graph was obtained that a reader should see (e.g. a g2o file
    without vertices, whose initial estimate was composed from its edges); empty for graphs
    built from a flight.
    """

    stamp_ns: np.ndarray
    initial: np.ndarray
    z_m: np.ndarray
    odom_from: np.ndarray
    odom_to: np.ndarray
    odom_rel: np.ndarray
    odom_cov: np.ndarray
    landmark_xy: np.ndarray
    landmark_radius_m: np.ndarray
    obs_pose: np.ndarray
    obs_landmark: np.ndarray
    obs_xy: np.ndarray
    obs_cov: np.ndarray
    loops: tuple[LoopCandidate, ...] = ()
    loop_landmark_ties: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))
    notes: tuple[str, ...] = ()

    @property
    def n_poses(self) -> int:
        return int(self.stamp_ns.shape[0])


@dataclass(frozen=True)
class Solution:
    """An optimized state of a :class:`PoseGraph`.

    ``poses`` ``(K, 3)``, ``landmark_xy`` ``(L, 2)``; per loop candidate (in ``graph.loops``
    order) ``loop_weight`` ``(C,)`` in [0, 1] and ``loop_status`` ``(C,)`` of
    :class:`LoopStatus` values; ``loop_residual`` ``(C,)`` whitened residual norm;
    ``odom_residual`` ``(E,)``. ``kind`` is "frontend", "window" or "global".
    Per landmark ``(L,)`` (empty when the solver did not say): ``landmark_status`` "kept" or
    "rejected" (in the solve or left out), ``landmark_reason`` why ("" for an automatically
    kept one; "moving", "inconsistent", "residual", "reviewer", "fallback", "restored" — see
    :mod:`mapreview.backend.landmarks`), ``landmark_cost`` the chi-square of its observation
    residuals at the solution (NaN when left out); ``landmark_noise_scale`` the factor applied
    to the observation standard deviations, calibrated from the residuals; ``landmark_stem``
    the stem (tree) of each landmark as the solver tied them — the loop ties in the solve and
    the reviewer's merges and splits (:func:`mapreview.backend.graph.stem_labels`), numbered
    by the stem's smallest landmark index (empty: the solver did not say).
    """

    kind: str
    poses: np.ndarray
    landmark_xy: np.ndarray
    loop_weight: np.ndarray
    loop_status: np.ndarray
    loop_residual: np.ndarray
    odom_residual: np.ndarray
    initial_error: float = float("nan")
    final_error: float = float("nan")
    iterations: int = 0
    time_s: float = 0.0
    landmark_status: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    landmark_reason: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    landmark_cost: np.ndarray = field(default_factory=lambda: np.zeros(0))
    landmark_noise_scale: float = 1.0
    landmark_stem: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# --------------------------------------------------------------------------------------------
# Maps (mapreview.maps)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapCloud:
    """Scan points projected on one trajectory, world frame.

    ``xyz_m`` ``(N, 3)`` float32 (z is the keyframe's height), ``stamp_ns`` ``(N,)`` of the
    source scan, ``keyframe`` ``(N,)`` int32 index of the source keyframe; ``trajectory`` names
    the poses used ("frontend", "window", "global", "reviewed", "truth").
    """

    trajectory: str
    xyz_m: np.ndarray
    stamp_ns: np.ndarray
    keyframe: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])


@dataclass(frozen=True)
class TreeInventory:
    """Per tree landmark, world frame: ``xy_m`` ``(L, 2)``, ``radius_m`` ``(L,)``,
    ``radius_std_m`` ``(L,)``, ``xy_cov`` ``(L, 2, 2)``, ``n_obs`` ``(L,)``,
    ``contour_spread_m`` ``(L,)`` RMS distance of its projected points to the fitted circle.
    The diameter at flight height (DBH proxy) is ``2 * radius_m``.
    ``landmark_ids``: per row, the ``int64`` array of the graph's landmark indices merged into
    that stem (one stem seen on two passes); empty tuple: row ``i`` is landmark ``i``."""

    xy_m: np.ndarray
    radius_m: np.ndarray
    radius_std_m: np.ndarray
    xy_cov: np.ndarray
    n_obs: np.ndarray
    contour_spread_m: np.ndarray
    landmark_ids: tuple[np.ndarray, ...] = ()

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])
