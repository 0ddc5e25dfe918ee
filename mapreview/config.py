"""One nested configuration with defaults.

Loaded from YAML or TOML (``Config.load``), overridden by command-line options, dumped next to
every output (``Config.dump``) and digested for the pipeline's cache (``Config.digest``).
Each stage owns one section; factories unpack the section so algorithms take plain arguments.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mapreview.errors import ConfigError


@dataclass
class LogsConfig:
    """Reading logs (mapreview.logs). Topic names are chosen by type unless set here."""

    scan_topic: str | None = None
    imu_topic: str | None = None
    height_topic: str | None = None
    truth_topic: str | None = None
    # MultiEchoLaserScan: which echo becomes the range ("first", "strongest" or "last")
    echo: str = "first"
    # static offsets used when the log has no /tf_static: [x, y, z, yaw] of the sensor in body
    laser_in_body: list[float] | None = None
    imu_in_body: list[float] | None = None
    body_frame: str = "base_link"
    # barometer: altitude from pressure, reference pressure taken from the first samples
    sea_level_pressure_pa: float | None = None
    # validation thresholds
    gap_factor: float = 3.0  # a gap is a step longer than gap_factor x the median period
    clock_mismatch_s: float = 0.5  # header stamp vs log time
    accel_saturation_mps2: float = 156.0  # 16 g
    gyro_saturation_radps: float = 34.9  # 2000 deg/s
    # use header stamps (True) or the log's receive time (False) as the timeline
    use_header_stamps: bool = True


@dataclass
class SimConfig:
    """The forest flight simulator (mapreview.sim)."""

    scenario: str = "forest"  # "forest" or "indoor"
    seed: int = 0
    duration_s: float = 120.0
    area_m: list[float] = field(default_factory=lambda: [60.0, 40.0])
    tree_density_per_ha: float = 400.0
    tree_radius_m: list[float] = field(default_factory=lambda: [0.05, 0.5])
    tree_min_spacing_m: float = 2.5
    clutter: float = 0.3  # 0..1: branch clusters, bushes, ground strikes
    moving_objects: int = 0
    flight_height_m: float = 1.5
    speed_mps: float = 1.0
    laser_rate_hz: float = 10.0
    laser_beams: int = 1081
    laser_fov_deg: float = 270.0
    laser_range_m: float = 30.0
    laser_noise_m: float = 0.01
    imu_rate_hz: float = 50.0
    truth_rate_hz: float = 50.0
    height_sensor: str = "range"  # "range" or "pressure"
    controller_feedback: str = "truth"  # "truth", "frontend" (the front-end's errors) or "model"
    format: str = "mcap"  # "mcap" (ROS2 CDR), "bag" (ROS1)
    compression: str = "zstd"  # "zstd", "lz4" or "none" (bag: "lz4", "bz2" or "none")
    # indoor scenario (paper Fig. 9): room size, cylindrical poles, square pillars
    room_m: list[float] = field(default_factory=lambda: [18.0, 12.0])
    indoor_poles: int = 14
    pole_radius_m: float = 0.08
    pillar_size_m: float = 0.6
    # terrain (forest): a constant slope plus smooth undulations; flight follows the terrain
    ground_slope_deg: float = 3.0
    ground_amplitude_m: float = 0.4
    ground_wavelength_m: float = 20.0
    # path: a figure-eight through the take-off point, flown `laps` times (0: as fits)
    laps: int = 0
    yaw_mode: str = "tangent"  # "tangent" (heading along the path) or "fixed"
    # laser effects (REP-117 dropouts as +inf, mixed pixels at stem edges)
    laser_dropout_prob: float = 0.002
    laser_mixed_pixel_prob: float = 0.3
    laser_offset_m: list[float] = field(default_factory=lambda: [0.10, 0.0, 0.05])  # in base_link
    height_rate_hz: float = 20.0
    # vehicle: linear drag, gusts (Ornstein-Uhlenbeck acceleration), integration step
    drag_per_s: float = 0.35
    gear_height_m: float = 0.2  # base_link above the ground when landed (take-off height)
    gust_mps2: float = 0.2
    gust_time_s: float = 3.0
    physics_rate_hz: float = 200.0
    control_rate_hz: float = 50.0
    start_time_ns: int = 1_700_000_000_000_000_000  # log clock at take-off


@dataclass
class FrontendConfig:
    """The laser-odometry front-end (mapreview.frontend)."""

    use_imu_heading: bool = True
    keyframe_every: int = 1  # one keyframe per scan by default
    min_trees_for_features: int = 4
    dense_fallback: bool = True
    # --- preprocessing (features.py) ---
    min_range_m: float = 0.1  # closer returns are the airframe or noise
    max_range_m: float = 30.0  # the paper's usable range; the sensor's own limit also applies
    ground_margin_m: float = 0.3  # beams within this of their predicted ground hit are masked
    # --- segmentation: break where consecutive points are farther apart than
    # jump_base_m + jump_beam_factor * range * angle_increment (grows with range) ---
    jump_base_m: float = 0.10
    jump_beam_factor: float = 4.0
    max_gap_beams: int = 2  # invalid beams bridged inside one cluster
    # --- validation as tree stems ---
    min_points: int = 4
    max_points: int = 400
    min_radius_m: float = 0.03
    max_radius_m: float = 0.6
    max_circle_rms_m: float = 0.03  # circularity: RMS distance of the points to the fitted circle
    range_sigma_m: float = 0.01  # laser range noise, floor of each feature's covariance
    # --- scan matching (matching.py) ---
    gate_m: float = 0.6  # association gate around the predicted position of a tree
    consistency_m: float = 0.2  # pairwise-distance tolerance for rejecting wrong pairs
    max_match_rmse_m: float = 0.04  # a feature match fitting worse than this is not trusted
    local_map_scans: int = 30  # a tree of the local map is dropped after this many scans unseen
    imu_yaw_sigma_rad: float = 0.003  # IMU heading-change noise per scan (0 disables the prior)
    # --- dense fallback (icp.py) ---
    icp_max_distance_m: float = 0.3
    icp_voxel_m: float = 0.05
    icp_iterations: int = 30
    icp_gate_chi2: float = 100.0  # with an IMU, ICP steps this far (Mahalanobis²) from the prediction are rejected
    icp_gate_max_scans: int = 20  # ... for at most this many scans in a row
    icp_effective_points: int = 20  # ICP covariance as if the scan held this many independent points
    # ICP registers against a reference scan until the motion since it exceeds these
    # (0 = always the previous scan, plain scan-to-scan odometry)
    icp_keyframe_m: float = 1.0
    icp_keyframe_deg: float = 30.0
    # --- Kalman filter (kalman.py) ---
    accel_sigma_mps2: float = 0.3  # white specific-force noise (process noise with an IMU)
    cv_accel_sigma_mps2: float = 1.0  # acceleration noise of the constant-velocity model (no IMU)
    accel_bias_walk_mps2: float = 0.002  # accelerometer bias random walk per sqrt(s); 0 disables
    height_sigma_m: float = 0.05
    min_velocity_sigma_mps: float = 0.02  # floor of the scan-matching velocity noise
    velocity_gate_chi2: float = 30.0  # innovation gate of the velocity update (0 = off)


@dataclass
class BackendConfig:
    """GraphSLAM back-end (mapreview.backend)."""

    window_s: float = 10.0
    loop_search_radius_m: float = 8.0
    loop_min_separation_s: float = 20.0
    # classifier of undecided loops: "dcs" (nothing-to-reject check, then dynamic covariance
    # scaling with a noise-scale estimate; see GlobalSolver._classify_dcs), "gnc" (PCM seed,
    # then GTSAM's GNC), "pcm" or "none"
    robust: str = "dcs"
    use_landmarks: bool = True
    # fixed-lag smoother of the replay: "incremental" (iSAM2-based) or "batch" (LM)
    window_smoother: str = "incremental"
    # keyframes per smoother update (1: every keyframe); a pose's window estimate is taken
    # when the next update would marginalize it, so it has seen at least window_s minus
    # (window_batch - 1) keyframe intervals of the future
    window_batch: int = 5
    # landmark association across keyframes (tracking on the front-end's poses)
    landmark_gate_m: float = 0.5  # a feature joins a track whose last position is this close
    landmark_track_s: float = 3.0  # a track not seen for longer cannot be continued
    landmark_min_obs: int = 3  # shorter tracks are dropped (they constrain nothing)
    landmark_sigma_floor_m: float = 0.01  # lower bound of an observation's std
    # loop closure verification (RANSAC over pairs of trees, then closed-form refit)
    loop_every_s: float = 1.0  # at most one query keyframe per this interval of a revisit
    loop_max_tries: int = 3  # nearest earlier keyframes verified per query keyframe
    loop_min_inliers: int = 5
    loop_min_inlier_ratio: float = 0.4  # of the smaller feature set within the overlap
    loop_inlier_gate_m: float = 0.3
    loop_max_rmse_m: float = 0.15
    loop_yaw_gate_deg: float = 45.0  # hypotheses this far from the front-end's yaw are ignored
    loop_ransac_iters: int = 300
    loop_seed: int = 0
    # a loop's matched trees tie the landmarks of the two passes together (zero-offset
    # Point2 between factors, Huber at landmark_huber_k), in the solve exactly when the loop is
    loop_landmark_ties: bool = True
    loop_tie_sigma_m: float = 0.005
    # robust classification of undecided loops
    gnc_inlier_probability: float = 0.99  # chi-square quantile of the GNC inlier threshold
    # GNC loss: "gm" (Geman-McClure) or "tls" (truncated least squares); TLS needs a start
    # near the answer, GM separates from a drifted front-end start as well
    gnc_loss: str = "gm"
    gnc_inner_iterations: int = 10  # LM iterations per GNC step
    # start GNC from PCM's consistent set; candidates whose squared residual exceeds
    # gnc_seed_margin x the threshold there are left out of GNC (dropped)
    gnc_seed_pcm: bool = True
    gnc_seed_margin: float = 100.0
    # Huber threshold (in sigmas) on the odometry edges of the solves; 0: Gaussian. A
    # front-end whose odometry has rare large errors (scan-matching failures) needs it, or the
    # true loops that disagree with such a step are dropped as outliers.
    odom_huber_k: float = 3.0
    landmark_huber_k: float = 3.0  # the same for tree observations (wrong associations)
    # DCS classifier: phi = dcs_phi_factor x the chi-square threshold; the nothing-to-reject
    # check (an LM of at most robust_fit_iterations with every loop, passed when all residuals
    # are within the family-wise bound at robust_family_probability); the noise scale of the
    # loops estimated from robust_scale_min_loops candidates on, in up to robust_scale_rounds
    dcs_phi_factor: float = 1.0
    robust_fast_path: bool = True
    robust_fit_iterations: int = 10
    robust_family_probability: float = 0.99
    robust_scale_min_loops: int = 50
    robust_scale_rounds: int = 3
    robust_scale_trigger: float = 0.5  # the scale is applied when it is below this
    pcm_probability: float = 0.99  # chi-square quantile of PCM's pairwise test
    max_iterations: int = 100
    relative_error_tol: float = 1e-7
    # start of the first global solve: "frontend" (the initial poses) or "sequential" (poses
    # added in time order, sequential_chunk at a time, each from the optimized previous one by
    # its odometry, with sequential_iterations of LM after each chunk — for graphs whose dead
    # reckoning is poor, e.g. imported ones)
    global_init: str = "frontend"
    sequential_chunk: int = 500
    sequential_iterations: int = 3


@dataclass
class MapsConfig:
    """Maps, metrics and exports (mapreview.maps)."""

    voxel_m: float = 0.05
    grid_resolution_m: float = 0.1
    # outlier removal after downsampling: "statistical", "radius" or "none"
    outlier_method: str = "statistical"
    outlier_neighbors: int = 16
    outlier_std: float = 2.0
    outlier_radius_m: float = 0.3  # "radius": a point needs outlier_neighbors within this radius
    # occupancy grid: log-odds increments per hit / per pass-through, clamp, margin around the map
    grid_log_odds_hit: float = 0.85
    grid_log_odds_free: float = -0.4
    grid_log_odds_clamp: float = 5.0
    grid_margin_m: float = 2.0
    # beams with no return (+inf) clear free space up to this range (None: the scanner's max)
    grid_free_range_m: float | None = None
    # tree inventory: cloud points within this distance of a landmark's circle support its refit
    tree_gate_m: float = 0.3
    tree_min_points: int = 8
    # map quality: two stems closer than the sum of their radii plus this gap are duplicates
    duplicate_gap_m: float = 0.2
    # geo-reference of the map frame for GeoJSON/CSV: [lat, lon] of the map origin (WGS84
    # degrees) and the compass heading of the map's +x axis (degrees clockwise from true north)
    geo_origin_lat_lon: list[float] | None = None
    geo_heading_deg: float = 90.0


@dataclass
class ReviewConfig:
    """The review session (mapreview.review)."""

    db_path: str | None = None  # default: review.sqlite beside the outputs


@dataclass
class WebConfig:
    """The browser app (mapreview.web)."""

    host: str = "127.0.0.1"
    port: int = 8080


@dataclass
class Config:
    logs: LogsConfig = field(default_factory=LogsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    maps: MapsConfig = field(default_factory=MapsConfig)
    review: ReviewConfig = field(default_factory=ReviewConfig)
    web: WebConfig = field(default_factory=WebConfig)

    # ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, *, source: str = "config") -> Config:
        """Build a config from nested mappings; unknown keys are errors that name the key."""
        return _build(cls, data or {}, source)

    @classmethod
    def load(cls, path: str | Path) -> Config:
        """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read configuration ({exc.strerror})") from exc
        try:
            if path.suffix == ".toml":
                import tomllib

                data = tomllib.loads(text)
            else:
                data = yaml.safe_load(text)
        except Exception as exc:  # yaml and tomllib raise their own hierarchies
            raise ConfigError(f"{path}: not valid {path.suffix[1:] or 'YAML'}: {exc}") from exc
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of sections")
        return cls.from_dict(data, source=str(path))

    def dump(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    def digest(self, *sections: str) -> str:
        """A short hash of the chosen sections (all when none), for caching results."""
        data = self.to_dict()
        if sections:
            data = {k: data[k] for k in sections}
        blob = json.dumps(data, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def with_overrides(self, section: str, **values: Any) -> Config:
        """A copy with some fields of one section replaced; ``None`` values are ignored."""
        values = {k: v for k, v in values.items() if v is not None}
        current = getattr(self, section)
        for key in values:
            if not hasattr(current, key):
                raise ConfigError(f"unknown option {section}.{key}")
        return dataclasses.replace(self, **{section: dataclasses.replace(current, **values)})


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown option(s) {', '.join(unknown)}; known: {', '.join(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        default = fields[name].default_factory() if fields[name].default_factory is not dataclasses.MISSING else fields[name].default  # type: ignore[misc]
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        else:
            kwargs[name] = value
    return cls(**kwargs)
