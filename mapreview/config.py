"""One nested configuration with defaults, typed and range-checked when it is loaded.

Loaded from YAML or TOML (``Config.load``), overridden by command-line options, dumped next to
every output (``Config.dump``) and digested for the pipeline's cache (``Config.digest``).
Each stage owns one section; factories unpack the section so algorithms take plain arguments.

Every field's annotation says what it accepts (the aliases below: ``Pos`` is a finite number
> 0, ``Count`` an integer >= 1, a ``Literal`` lists the choices); pydantic checks them, strictly
(``"four"`` is not an integer, ``"no"`` not a boolean, NaN and infinity are not numbers), in
``from_dict``/``load``/``with_overrides``/``checked``. Errors are one ``ConfigError`` line that
names the key (``backend.window_s``), the problem and the accepted values. The sections stay
plain dataclasses, so building one in code (``MapsConfig(voxel_m=0.1)``) checks nothing until
``Config.checked`` (which ``process`` calls) or the stage's own checks see it.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import reprlib
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    TypeAdapter,
    ValidationError,
    with_config,
)

from mapreview.atomicio import write_text
from mapreview.errors import ConfigError

# ---- what a field accepts ------------------------------------------------------------------
# Numbers are finite (allow_inf_nan=False below); integers are never floats or booleans; an
# upper bound keeps values inside what the stages can represent (times in ns as int64, counts
# as C ints).
_BIG = 1e9
Num = Annotated[StrictFloat, Field(ge=-_BIG, le=_BIG)]  # any finite number
Pos = Annotated[StrictFloat, Field(gt=0, le=_BIG)]  # > 0
NonNeg = Annotated[StrictFloat, Field(ge=0, le=_BIG)]  # >= 0
Prob = Annotated[StrictFloat, Field(ge=0, le=1)]  # 0..1
OpenProb = Annotated[StrictFloat, Field(gt=0, lt=1)]  # strictly between 0 and 1
Seconds = Annotated[StrictFloat, Field(gt=0, le=1e6)]  # a positive duration
NonNegSeconds = Annotated[StrictFloat, Field(ge=0, le=1e6)]
Hz = Annotated[StrictFloat, Field(gt=0, le=1e5)]
Deg = Annotated[StrictFloat, Field(ge=-360, le=360)]
Count = Annotated[StrictInt, Field(ge=1, le=1_000_000_000)]  # >= 1
NonNegInt = Annotated[StrictInt, Field(ge=0, le=1_000_000_000)]  # >= 0
Seed = Annotated[StrictInt, Field(ge=0, le=2**63 - 1)]
Flag = StrictBool
Name = Annotated[StrictStr, Field(min_length=1)]  # a non-empty string
Pair = Annotated[list[Num], Field(min_length=2, max_length=2)]  # [a, b]
PosPair = Annotated[list[Pos], Field(min_length=2, max_length=2)]
XYZ = Annotated[list[Num], Field(min_length=3, max_length=3)]  # [x, y, z]
XYZYaw = Annotated[list[Num], Field(min_length=4, max_length=4)]  # [x, y, z, yaw]

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)


@with_config(_STRICT)
@dataclass
class LogsConfig:
    """Reading logs (mapreview.logs). Topic names are chosen by type unless set here."""

    scan_topic: Name | None = None
    imu_topic: Name | None = None
    height_topic: Name | None = None
    truth_topic: Name | None = None
    # MultiEchoLaserScan: which echo becomes the range ("first", "strongest" or "last")
    echo: Literal["first", "strongest", "last"] = "first"
    # static offsets used when the log has no /tf_static: [x, y, z, yaw] of the sensor in body
    laser_in_body: XYZYaw | None = None
    imu_in_body: XYZYaw | None = None
    body_frame: Name = "base_link"
    # barometer: altitude from pressure, reference pressure taken from the first samples
    sea_level_pressure_pa: Pos | None = None
    # validation thresholds
    gap_factor: Annotated[StrictFloat, Field(gt=1, le=_BIG)] = 3.0  # a gap is a step longer than gap_factor x the median period
    clock_mismatch_s: Seconds = 0.5  # header stamp vs log time
    accel_saturation_mps2: Pos = 156.0  # 16 g
    gyro_saturation_radps: Pos = 34.9  # 2000 deg/s
    # use header stamps (True) or the log's receive time (False) as the timeline
    use_header_stamps: Flag = True
    # CARMEN logs: the robot pose of the laser lines is the reference ("reference"), wheel
    # odometry ("odometry"), or decided from the log ("auto", see mapreview/logs/carmen.py)
    carmen_poses: Literal["auto", "reference", "odometry"] = "auto"


@with_config(_STRICT)
@dataclass
class SimConfig:
    """The forest flight simulator (mapreview.sim)."""

    scenario: Literal["forest", "indoor"] = "forest"
    seed: Seed = 0
    duration_s: Seconds = 120.0
    area_m: PosPair = field(default_factory=lambda: [60.0, 40.0])  # each side 16..5000 m
    tree_density_per_ha: Annotated[StrictFloat, Field(ge=0, le=100_000)] = 400.0  # at most 10 per m²
    tree_radius_m: PosPair = field(default_factory=lambda: [0.05, 0.5])  # [min, max]
    tree_min_spacing_m: NonNeg = 2.5
    clutter: Prob = 0.3  # 0..1: branch clusters, bushes, ground strikes
    moving_objects: Annotated[StrictInt, Field(ge=0, le=1000)] = 0
    flight_height_m: Pos = 1.5
    speed_mps: Pos = 1.0
    laser_rate_hz: Hz = 10.0
    laser_beams: Annotated[StrictInt, Field(ge=2, le=100_000)] = 1081
    laser_fov_deg: Annotated[StrictFloat, Field(gt=0, le=360)] = 270.0
    laser_range_m: Pos = 30.0
    laser_noise_m: NonNeg = 0.01
    imu_rate_hz: Hz = 50.0
    truth_rate_hz: Hz = 50.0
    height_sensor: Literal["range", "pressure"] = "range"
    controller_feedback: Literal["truth", "frontend", "model"] = "truth"  # "frontend": the front-end's errors
    format: Literal["mcap", "bag"] = "mcap"  # "mcap" (ROS2 CDR), "bag" (ROS1)
    compression: Literal["zstd", "lz4", "bz2", "none"] = "zstd"  # mcap: zstd/lz4/none, bag: lz4/bz2/none
    # indoor scenario (paper Fig. 9): room size, cylindrical poles, square pillars
    room_m: PosPair = field(default_factory=lambda: [18.0, 12.0])  # each side 5..1000 m
    indoor_poles: Annotated[StrictInt, Field(ge=0, le=10_000)] = 14
    pole_radius_m: Pos = 0.08
    pillar_size_m: Pos = 0.6
    # terrain (forest): a constant slope plus smooth undulations; flight follows the terrain
    ground_slope_deg: Annotated[StrictFloat, Field(gt=-45, lt=45)] = 3.0
    ground_amplitude_m: NonNeg = 0.4
    ground_wavelength_m: Pos = 20.0
    # path: a figure-eight through the take-off point, flown `laps` times (0: as fits)
    laps: NonNegInt = 0
    yaw_mode: Literal["tangent", "fixed"] = "tangent"  # heading along the path, or fixed
    # laser effects (REP-117 dropouts as +inf, mixed pixels at stem edges)
    laser_dropout_prob: Prob = 0.002
    laser_mixed_pixel_prob: Prob = 0.3
    laser_offset_m: XYZ = field(default_factory=lambda: [0.10, 0.0, 0.05])  # in base_link
    height_rate_hz: Hz = 20.0
    # vehicle: linear drag, gusts (Ornstein-Uhlenbeck acceleration), integration step
    drag_per_s: NonNeg = 0.35
    gear_height_m: NonNeg = 0.2  # base_link above the ground when landed (take-off height)
    gust_mps2: NonNeg = 0.2
    gust_time_s: Seconds = 3.0
    physics_rate_hz: Hz = 200.0
    control_rate_hz: Hz = 50.0
    start_time_ns: Seed = 1_700_000_000_000_000_000  # log clock at take-off


@with_config(_STRICT)
@dataclass
class FrontendConfig:
    """The laser-odometry front-end (mapreview.frontend)."""

    use_imu_heading: Flag = True
    keyframe_every: Count = 1  # one keyframe per scan by default
    min_trees_for_features: Annotated[StrictInt, Field(ge=2, le=10_000)] = 4  # a 2D rigid fit needs 2
    dense_fallback: Flag = True
    # --- preprocessing (features.py) ---
    min_range_m: NonNeg = 0.1  # closer returns are the airframe or noise
    max_range_m: Pos = 30.0  # the paper's usable range; the sensor's own limit also applies (> min_range_m)
    ground_margin_m: NonNeg = 0.3  # beams within this of their predicted ground hit are masked
    # --- segmentation: break where consecutive points are farther apart than
    # jump_base_m + jump_beam_factor * range * angle_increment (grows with range) ---
    jump_base_m: NonNeg = 0.10
    jump_beam_factor: NonNeg = 4.0
    max_gap_beams: NonNegInt = 2  # invalid beams bridged inside one cluster
    # --- validation as tree stems ---
    min_points: Annotated[StrictInt, Field(ge=3, le=1_000_000)] = 4  # a circle needs 3
    max_points: Annotated[StrictInt, Field(ge=3, le=1_000_000)] = 400  # >= min_points
    min_radius_m: NonNeg = 0.03
    max_radius_m: Pos = 0.6  # > min_radius_m
    max_circle_rms_m: Pos = 0.03  # circularity: RMS distance of the points to the fitted circle
    range_sigma_m: Pos = 0.01  # laser range noise, floor of each feature's covariance
    # --- scan matching (matching.py) ---
    gate_m: Pos = 0.6  # association gate around the predicted position of a tree
    consistency_m: Pos = 0.2  # pairwise-distance tolerance for rejecting wrong pairs
    max_match_rmse_m: Pos = 0.04  # a feature match fitting worse than this is not trusted
    local_map_scans: Count = 30  # a tree of the local map is dropped after this many scans unseen
    imu_yaw_sigma_rad: NonNeg = 0.003  # IMU heading-change noise per scan (0 disables the prior)
    # --- dense fallback (icp.py) ---
    icp_max_distance_m: Pos = 0.3
    icp_voxel_m: NonNeg = 0.05  # 0: no downsampling
    icp_iterations: Annotated[StrictInt, Field(ge=1, le=1000)] = 30
    icp_gate_chi2: NonNeg = 100.0  # with an IMU, ICP steps this far (Mahalanobis²) from the prediction are rejected (0 = off)
    icp_gate_max_scans: NonNegInt = 20  # ... for at most this many scans in a row
    icp_effective_points: Count = 20  # ICP covariance as if the scan held this many independent points
    # ICP registers against a reference scan until the motion since it exceeds these
    # (0 = always the previous scan, plain scan-to-scan odometry)
    icp_keyframe_m: NonNeg = 1.0
    icp_keyframe_deg: Annotated[StrictFloat, Field(ge=0, le=360)] = 30.0
    # sparse logs (a scan every few seconds): a correlative search over yaws within
    # ±icp_search_yaw_deg and translations within ±icp_search_window_m proposes initial guesses
    # that ICP refines through icp_search_distances_m (icp.register_search).
    # "auto": when the median scan period exceeds icp_search_period_s
    icp_search: Literal["auto", "on", "off"] = "auto"
    icp_search_period_s: Seconds = 0.5
    icp_search_yaw_deg: Annotated[StrictFloat, Field(ge=0, le=180)] = 90.0
    icp_search_yaw_step_deg: Annotated[StrictFloat, Field(gt=0, le=90)] = 2.0
    icp_search_window_m: Pos = 1.6
    icp_search_grid_m: Annotated[StrictFloat, Field(gt=0, le=10)] = 0.1
    icp_search_candidates: Annotated[StrictInt, Field(ge=1, le=100)] = 6
    icp_search_distances_m: Annotated[list[Pos], Field(min_length=1, max_length=10)] = field(default_factory=lambda: [0.3, 0.15])
    icp_search_degenerate_ratio: Annotated[StrictFloat, Field(ge=1, le=_BIG)] = 30.0  # a corridor: the prediction gives the translation along it
    icp_search_prior_cost: Annotated[list[NonNeg], Field(min_length=2, max_length=2)] = field(default_factory=lambda: [0.1, 0.1])  # overlap lost per m, per rad off the prediction
    # without IMU or wheel odometry the prediction is the last step, stretched to the median
    # length of the last icp_search_step_history steps when shorter (0: the last step as it is)
    icp_search_step_history: NonNegInt = 5
    # the covariance of a search step as if the scan held this many independent points (its
    # point-to-line information, mapreview.frontend.submap.line_covariance): 5 makes the
    # steps' errors against the CARMEN logs' reference poses about chi-square (20 left them
    # ~2x overconfident in sd: median NEES 5-7 for 2.4)
    icp_search_effective_points: Count = 5
    # ... and against a local map of the last icp_map_scans registered scans
    icp_map_scans: Annotated[StrictInt, Field(ge=1, le=100)] = 3
    # wheel odometry (Flight.odometry) as the motion prior between scans when there is no IMU:
    # "auto" uses it unless it is the log's reference itself (a corrected log), "on", "off"
    wheel_odometry: Literal["auto", "on", "off"] = "auto"
    wheel_odometry_sigma: Annotated[list[Pos], Field(min_length=3, max_length=3)] = field(default_factory=lambda: [0.05, 0.05, 0.02])  # per step: x, y m; yaw rad
    # --- Kalman filter (kalman.py) ---
    accel_sigma_mps2: Pos = 0.3  # white specific-force noise (process noise with an IMU)
    cv_accel_sigma_mps2: Pos = 1.0  # acceleration noise of the constant-velocity model (no IMU)
    accel_bias_walk_mps2: NonNeg = 0.002  # accelerometer bias random walk per sqrt(s); 0 disables
    height_sigma_m: Pos = 0.05
    min_velocity_sigma_mps: Pos = 0.02  # floor of the scan-matching velocity noise
    velocity_gate_chi2: NonNeg = 30.0  # innovation gate of the velocity update (0 = off)


@with_config(_STRICT)
@dataclass
class BackendConfig:
    """GraphSLAM back-end (mapreview.backend)."""

    window_s: Seconds = 10.0
    loop_search_radius_m: Pos = 8.0
    loop_min_separation_s: NonNegSeconds = 20.0
    # classifier of undecided loops: "dcs" (nothing-to-reject check, then dynamic covariance
    # scaling with a noise-scale estimate; see GlobalSolver._classify_dcs), "gnc" (PCM seed,
    # then GTSAM's GNC), "pcm" or "none"
    robust: Literal["dcs", "gnc", "pcm", "none"] = "dcs"
    # ... and when scan-verified loops are searched (scan_loops; the indoor robot logs), this
    # one instead ("same": robust): there DCS from the front-end's estimate rejects nearly every
    # true loop of a drift of a metre (intel: 6 of 146 kept), PCM-seeded GNC keeps them
    scan_loop_robust: Literal["same", "dcs", "gnc", "pcm", "none"] = "gnc"
    use_landmarks: Flag = True
    # fixed-lag smoother of the replay: "incremental" (iSAM2-based) or "batch" (LM)
    window_smoother: Literal["incremental", "batch"] = "incremental"
    # keyframes per smoother update (1: every keyframe); a pose's window estimate is taken
    # when the next update would marginalize it, so it has seen at least window_s minus
    # (window_batch - 1) keyframe intervals of the future
    window_batch: Count = 5
    # landmark association across keyframes (tracking on the front-end's poses)
    landmark_gate_m: Pos = 0.5  # a feature joins a track whose last position is this close
    landmark_track_s: Seconds = 3.0  # a track not seen for longer cannot be continued
    landmark_min_obs: Count = 3  # shorter tracks are dropped (they constrain nothing)
    landmark_sigma_floor_m: Pos = 0.01  # lower bound of an observation's std
    # landmarks earn their place (mapreview.backend.landmarks): tested on the front-end poses
    # against one static point within the odometry's drift and against a moving object, then
    # after the solve by the chi-square of their residuals, with the observation noise
    # calibrated from the data; failures are left out and the graph solved again
    landmark_gating: Flag = True
    landmark_screen_probability: OpenProb = 0.999  # chi-square quantile of the front-end tests
    landmark_screen_margin: Annotated[StrictFloat, Field(ge=1, le=_BIG)] = 5.0  # inconsistent on the front-end: chi2 > margin x quantile
    landmark_moving_speed_mps: Pos = 0.1  # a moving landmark goes at least this fast...
    landmark_moving_min_m: Pos = 0.3  # ...and travels at least this far while tracked
    landmark_calibrate_noise: Flag = True  # scale the observation covariances by the residuals
    landmark_chi2_probability: OpenProb = 0.999  # chi-square quantile of the post-solve test
    landmark_gate_rounds: Annotated[StrictInt, Field(ge=0, le=100)] = 3  # reject-and-re-solve rounds after the first solve
    # never silently worse than the front-end (mapreview.maps.trust): when the global map is
    # worse by the rule, solve without landmarks, then take the front-end poses
    trust_fallback: Flag = True
    # loop closure verification (RANSAC over pairs of trees, then closed-form refit)
    loop_every_s: NonNegSeconds = 1.0  # at most one query keyframe per this interval of a revisit
    loop_max_tries: Annotated[StrictInt, Field(ge=1, le=1000)] = 3  # nearest earlier keyframes verified per query keyframe
    loop_min_inliers: Annotated[StrictInt, Field(ge=2, le=10_000)] = 5  # a 2D rigid fit needs 2
    loop_min_inlier_ratio: Annotated[StrictFloat, Field(gt=0, le=1)] = 0.4  # of the smaller feature set within the overlap
    loop_inlier_gate_m: Pos = 0.3
    loop_max_rmse_m: Pos = 0.15
    loop_yaw_gate_deg: Annotated[StrictFloat, Field(gt=0, le=180)] = 45.0  # hypotheses this far from the front-end's yaw are ignored
    loop_ransac_iters: Annotated[StrictInt, Field(ge=1, le=100_000)] = 300
    loop_seed: Seed = 0
    # a loop's matched trees tie the landmarks of the two passes together (zero-offset
    # Point2 between factors, Huber at landmark_huber_k), in the solve exactly when the loop is
    loop_landmark_ties: Flag = True
    # loops verified by scan matching (mapreview.backend.scanloops), for keyframes without
    # enough trees: "auto" when most keyframes hold fewer than frontend.min_trees_for_features
    scan_loops: Literal["auto", "on", "off"] = "auto"
    scan_loop_every_m: NonNeg = 1.0  # at most one query keyframe per this much path (and per loop_every_s)
    scan_loop_passes: Count = 1  # loops per query keyframe (to the nearest of loop_max_tries passes)
    scan_loop_max_radius_m: Pos = 20.0  # the drift-grown search radius (3 sigma) stops here
    scan_loop_submap_scans: NonNegInt = 2  # the candidate's neighbours on each side in its submap
    scan_loop_voxel_m: NonNeg = 0.05
    scan_loop_min_points: Annotated[StrictInt, Field(ge=3, le=1_000_000)] = 30
    scan_loop_window_m: Pos = 1.0  # correlative search: translations within ±max(this, 3 sigma)...
    scan_loop_yaw_window_deg: Annotated[StrictFloat, Field(gt=0, le=180)] = 20.0  # ... yaws within ±max(this, 3 sigma)
    scan_loop_yaw_step_deg: Annotated[StrictFloat, Field(gt=0, le=90)] = 2.0
    scan_loop_grid_m: Annotated[StrictFloat, Field(gt=0, le=10)] = 0.15
    scan_loop_candidates: Annotated[StrictInt, Field(ge=1, le=100)] = 6
    scan_loop_distances_m: Annotated[list[Pos], Field(min_length=1, max_length=10)] = field(default_factory=lambda: [0.3, 0.15])
    scan_loop_icp_iterations: Annotated[StrictInt, Field(ge=1, le=1000)] = 30
    scan_loop_sigma_m: Pos = 0.02  # floor of the ICP residual std in the covariance
    scan_loop_effective_points: Count = 5  # covariance as if the scan held this many independent points (as frontend.icp_search_effective_points)
    # acceptance: overlap both ways, inlier RMSE, and no corridor (translation variance ratio)
    scan_loop_min_overlap: Annotated[StrictFloat, Field(gt=0, le=1)] = 0.7
    scan_loop_min_map_overlap: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.4
    scan_loop_max_rmse_m: Pos = 0.08
    scan_loop_max_degeneracy: Annotated[StrictFloat, Field(ge=1, le=_BIG)] = 30.0
    # search rounds: after each, the graph is solved and the search runs again on the solution's
    # poses (mapreview.backend.scanloops.research_scan_loops); 1 = the front-end's poses only
    scan_loop_rounds: Annotated[StrictInt, Field(ge=1, le=10)] = 1
    loop_tie_sigma_m: Pos = 0.005
    # robust classification of undecided loops
    gnc_inlier_probability: OpenProb = 0.99  # chi-square quantile of the GNC inlier threshold
    # GNC loss: "gm" (Geman-McClure) or "tls" (truncated least squares); TLS needs a start
    # near the answer, GM separates from a drifted front-end start as well
    gnc_loss: Literal["gm", "tls"] = "gm"
    gnc_inner_iterations: Annotated[StrictInt, Field(ge=1, le=1000)] = 10  # LM iterations per GNC step
    # start GNC from PCM's consistent set; candidates whose squared residual exceeds
    # gnc_seed_margin x the threshold there are left out of GNC (dropped)
    gnc_seed_pcm: Flag = True
    gnc_seed_margin: Annotated[StrictFloat, Field(ge=1, le=_BIG)] = 100.0
    # Huber threshold (in sigmas) on the odometry edges of the solves; 0: Gaussian. A
    # front-end whose odometry has rare large errors (scan-matching failures) needs it, or the
    # true loops that disagree with such a step are dropped as outliers.
    odom_huber_k: NonNeg = 3.0
    landmark_huber_k: NonNeg = 3.0  # the same for tree observations (wrong associations)
    # DCS classifier: phi = dcs_phi_factor x the chi-square threshold; the nothing-to-reject
    # check (an LM of at most robust_fit_iterations with every loop, passed when all residuals
    # are within the family-wise bound at robust_family_probability); the noise scale of the
    # loops estimated from robust_scale_min_loops candidates on (and the dropped loops that fit
    # at the kept set's optimum taken back), in up to robust_scale_rounds
    dcs_phi_factor: Annotated[StrictFloat, Field(gt=0, le=1e6)] = 1.0
    robust_fast_path: Flag = True
    robust_fit_iterations: Annotated[StrictInt, Field(ge=1, le=100_000)] = 10
    robust_family_probability: OpenProb = 0.99
    robust_scale_min_loops: Annotated[StrictInt, Field(ge=2, le=1_000_000_000)] = 50
    robust_scale_rounds: Annotated[StrictInt, Field(ge=0, le=100)] = 6
    robust_scale_trigger: Annotated[StrictFloat, Field(gt=0, le=1)] = 0.5  # the scale is applied when it is below this
    # DCS in time order (GlobalSolver._classify_sequential) from this many undecided loops on
    # (pose graphs without tree observations): chunks of robust_sequential_chunk poses, at most
    # robust_sequential_iterations of LM per chunk; when the loops dropped in the chunks with
    # the first robust_sequential_probe of the candidates are all within the family-wise bound,
    # the nothing-to-reject check is tried on the whole graph
    robust_sequential_min_loops: Annotated[StrictInt, Field(ge=1, le=1_000_000_000)] = 5_000
    robust_sequential_chunk: Annotated[StrictInt, Field(ge=1, le=1_000_000_000)] = 250
    robust_sequential_iterations: Annotated[StrictInt, Field(ge=1, le=100_000)] = 10
    robust_sequential_probe: Annotated[StrictFloat, Field(ge=0, le=1)] = 0.1
    pcm_probability: OpenProb = 0.99  # chi-square quantile of PCM's pairwise test
    max_iterations: Annotated[StrictInt, Field(ge=1, le=100_000)] = 100
    relative_error_tol: OpenProb = 1e-7
    # start of the first global solve: "frontend" (the initial poses) or "sequential" (poses
    # added in time order, sequential_chunk at a time, each from the optimized previous one by
    # its odometry, with sequential_iterations of LM after each chunk — for graphs whose dead
    # reckoning is poor, e.g. imported ones)
    global_init: Literal["frontend", "sequential"] = "frontend"
    sequential_chunk: Count = 500
    sequential_iterations: Annotated[StrictInt, Field(ge=1, le=1000)] = 3


@with_config(_STRICT)
@dataclass
class MapsConfig:
    """Maps, metrics and exports (mapreview.maps)."""

    voxel_m: Annotated[StrictFloat, Field(ge=0.001, le=1e3)] = 0.05  # Open3D refuses finer voxels of large clouds
    grid_resolution_m: Annotated[StrictFloat, Field(gt=0, le=1e3)] = 0.1
    # outlier removal after downsampling: "statistical", "radius" or "none"
    outlier_method: Literal["statistical", "radius", "none"] = "statistical"
    outlier_neighbors: Annotated[StrictInt, Field(ge=1, le=10_000)] = 16
    outlier_std: Pos = 2.0
    outlier_radius_m: Pos = 0.3  # "radius": a point needs outlier_neighbors within this radius
    # occupancy grid: log-odds increments per hit / per pass-through, clamp, margin around the map
    grid_log_odds_hit: Pos = 0.85
    grid_log_odds_free: Annotated[StrictFloat, Field(lt=0, ge=-_BIG)] = -0.4
    grid_log_odds_clamp: Pos = 5.0
    grid_margin_m: NonNeg = 2.0
    # beams with no return (+inf) clear free space up to this range (None: the scanner's max)
    grid_free_range_m: Pos | None = None
    # tree inventory: cloud points within this distance of a landmark's circle support its refit
    tree_gate_m: Annotated[StrictFloat, Field(gt=0, le=5)] = 0.3
    tree_min_points: Annotated[StrictInt, Field(ge=3, le=1_000_000)] = 8  # a circle needs 3
    # map quality: two stems closer than the sum of their radii plus this gap are duplicates
    duplicate_gap_m: Annotated[StrictFloat, Field(ge=0, le=10)] = 0.2
    # geo-reference of the map frame for GeoJSON/CSV: [lat, lon] of the map origin (WGS84
    # degrees, |lat| <= 90, |lon| <= 180) and the compass heading of the map's +x axis
    # (degrees clockwise from true north)
    geo_origin_lat_lon: Pair | None = None
    geo_heading_deg: Deg = 90.0


@with_config(_STRICT)
@dataclass
class ReviewConfig:
    """The review session (mapreview.review)."""

    db_path: Name | None = None  # default: review.sqlite beside the outputs


@with_config(_STRICT)
@dataclass
class WebConfig:
    """The browser app (mapreview.web)."""

    host: Name = "127.0.0.1"
    port: Annotated[StrictInt, Field(ge=0, le=65535)] = 8080  # 0: any free port
    #: access token every request must carry; None = none on loopback, a new one printed at start off loopback
    token: Name | None = None
    #: origins besides the page's own that may open the WebSocket (e.g. "https://review.example.org"; "*" = any)
    allowed_origins: list[Name] = field(default_factory=list)
    #: the Log tab opens logs only below this folder (default: the folder of the served log)
    logs_root: Name | None = None


@with_config(_STRICT)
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
        """Build a checked config from nested mappings; the first problems name their keys."""
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: the top level must be a mapping of sections, got {_kind(data)}")
        try:
            config = _ADAPTER.validate_python(data)
        except ValidationError as exc:
            raise ConfigError(f"{source}: {_describe(exc, cls)}") from None
        _check_relations(config, source)
        return config

    @classmethod
    def load(cls, path: str | Path) -> Config:
        """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file."""
        path = Path(path)
        if path.exists() and not path.is_file():
            raise ConfigError(f"{path}: not a regular file — give a YAML or TOML configuration file")
        try:
            with path.open("rb") as fh:
                raw = fh.read(_MAX_FILE_BYTES + 1)
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read configuration ({exc.strerror})") from exc
        if len(raw) > _MAX_FILE_BYTES:
            raise ConfigError(f"{path}: larger than {_MAX_FILE_BYTES // 1024} KiB — not a configuration file")
        try:
            text = raw.decode("utf-8")
            if path.suffix == ".toml":
                if sys.version_info >= (3, 11):
                    import tomllib
                else:  # Python 3.10 has no tomllib; tomli is its original
                    import tomli as tomllib  # type: ignore[import-not-found,unused-ignore]  # only where tomli is installed

                data = tomllib.loads(text)
            else:
                data = yaml.safe_load(text)
        except Exception as exc:  # yaml, tomllib and the decoder raise their own hierarchies
            detail = " ".join(str(exc).split())
            raise ConfigError(f"{path}: not valid {path.suffix[1:] or 'YAML'}: {detail}") from exc
        return cls.from_dict(data, source=str(path))

    def dumps(self) -> str:
        """The configuration as YAML text (what :meth:`dump` writes). The review server's
        access token is left out: the file goes into output folders and exports."""
        data = self.to_dict()
        if data["web"].get("token"):
            data["web"]["token"] = None
        return yaml.safe_dump(data, sort_keys=False)

    def dump(self, path: str | Path) -> None:
        write_text(path, self.dumps())

    def digest(self, *sections: str) -> str:
        """A short hash of the chosen sections (all when none), for caching results."""
        data = self.to_dict()
        if sections:
            data = {k: data[k] for k in sections}
        blob = json.dumps(data, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def with_overrides(self, section: str, **values: Any) -> Config:
        """A checked copy with some fields of one section replaced; ``None`` values are ignored."""
        values = {k: v for k, v in values.items() if v is not None}
        data = self.to_dict()
        if section not in data:
            raise ConfigError(f"unknown section {section!r}{_nearest(section, list(data))}; known: {', '.join(data)}")
        data[section].update(values)
        return Config.from_dict(data, source="options")

    def checked(self, source: str = "config") -> Config:
        """This config after the checks of ``from_dict`` (for configs built or edited in code)."""
        return Config.from_dict(self.to_dict(), source=source)


_ADAPTER: TypeAdapter[Config] = TypeAdapter(Config)
_MAX_FILE_BYTES = 1 << 20

# (section, smaller, larger): pairs of fields whose order matters
_ORDERED = (
    ("frontend", "min_range_m", "max_range_m"),
    ("frontend", "min_points", "max_points"),
    ("frontend", "min_radius_m", "max_radius_m"),
)


def _check_relations(config: Config, source: str) -> None:
    problems = []
    for section, lo, hi in _ORDERED:
        a, b = getattr(getattr(config, section), lo), getattr(getattr(config, section), hi)
        if not a < b and not (lo == "min_points" and a == b):
            problems.append(f"{section}.{lo} ({a}) must be below {section}.{hi} ({b})")
    r_min, r_max = config.sim.tree_radius_m
    if r_min > r_max:
        problems.append(f"sim.tree_radius_m must be [min, max], got {config.sim.tree_radius_m}")
    if not (16.0 < min(config.sim.area_m) and max(config.sim.area_m) <= 5000.0):
        problems.append(f"sim.area_m sides must be over 16 m (the path keeps 8 m from the edges) and at most 5000 m, "
                        f"got {config.sim.area_m}")
    if not (5.0 < min(config.sim.room_m) and max(config.sim.room_m) <= 1000.0):
        problems.append(f"sim.room_m sides must be over 5 m (the path keeps 2.5 m from the walls) and at most 1000 m, "
                        f"got {config.sim.room_m}")
    if config.sim.format == "mcap" and config.sim.compression == "bz2":  # bags write zstd as lz4
        problems.append("sim.compression 'bz2' is not available for sim.format 'mcap'; use 'zstd', 'lz4' or 'none'")
    geo = config.maps.geo_origin_lat_lon
    if geo is not None and not (abs(geo[0]) <= 90.0 and abs(geo[1]) <= 180.0):
        problems.append(f"maps.geo_origin_lat_lon must be [lat, lon] with |lat| <= 90 and |lon| <= 180, got {geo}")
    if problems:
        raise ConfigError(f"{source}: {'; '.join(problems)}")


def _describe(exc: ValidationError, root: type) -> str:
    """pydantic's errors as one line: ``backend.window_s: should be a valid number, got 'ten'``."""
    parts = []
    for err in exc.errors(include_url=False)[:5]:
        loc = [x for x in err["loc"] if x not in ("function-after",)]
        key = ".".join(str(x) for x in loc if isinstance(x, str))
        key += "".join(f"[{x}]" for x in loc if isinstance(x, int))
        kind = err["type"]
        got = err.get("input")
        if kind == "unexpected_keyword_argument":
            known = _field_names(root, [x for x in loc[:-1] if isinstance(x, str)])
            parts.append(f"{key}: unknown option{_nearest(str(loc[-1]), known)}; known: {', '.join(known)}")
            continue
        if kind in ("dataclass_type", "dataclass_args_type"):
            parts.append(f"{key}: should be a mapping of options, got {_kind(got)}")
            continue
        msg = err["msg"].replace("Input should be", "should be")
        if kind == "finite_number":
            msg = "should be a finite number (not NaN or infinity)"
        parts.append(f"{key}: {msg}, got {_show(got)}")
    more = len(exc.errors()) - len(parts)
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def _field_names(root: type, path: list[str]) -> list[str]:
    cls = root
    for name in path:
        types = {f.name: f for f in dataclasses.fields(cls)}
        default = types[name].default_factory()  # type: ignore[operator]  # every section is a default_factory field
        cls = type(default)
    return [f.name for f in dataclasses.fields(cls)]


def _nearest(name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


def _kind(value: Any) -> str:
    return f"{type(value).__name__} {_show(value)}"


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 4, 4, 40, 40


def _show(value: Any) -> str:
    """A short repr, also of a YAML alias bomb (a full repr would expand it)."""
    text = _REPR.repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
