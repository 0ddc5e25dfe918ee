"""GTSAM optimization of a :class:`~mapreview.types.PoseGraph` — the only module that imports
gtsam.

* :func:`frontend_solution` — the initial poses as a :class:`Solution`, for uniform handling;
* :func:`solve_window` — replay with a fixed-lag smoother over the last ``window_s`` seconds, as
  the paper runs on board; each pose keeps the estimate it had when it left the window;
* :class:`GlobalSolver` — Levenberg–Marquardt over the whole flight with the loop candidates,
  undecided ones classified robustly (DCS by default, GNC or PCM), reviewer decisions overriding, warm-started
  from its previous solution; marginal covariances on demand.

Factors: a tight prior on the first pose (the gauge), ``BetweenFactorPose2`` for odometry and
loops with their covariances, ``BearingRangeFactor2D`` for tree observations (the body-frame
position and its covariance converted to bearing–range to first order — exact at the measured
point, so the factor's cost equals the relative-position one there), and for each loop in the
solve its landmark ties (``PoseGraph.loop_landmark_ties``): zero-offset ``BetweenFactorPoint2``
of ``loop_tie_sigma_m`` (Huber) between the two landmarks of one stem seen on two passes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import (
    TYPE_CHECKING,
    SupportsFloat,
    SupportsIndex,
    SupportsInt,
    TypeAlias,
    TypeVar,
    cast,
)

import numpy as np

from mapreview.backend import chi2
from mapreview.backend.graph import landmark_groups, stem_labels
from mapreview.backend.landmarks import (
    FALLBACK,
    KEPT,
    REJECTED,
    RESIDUAL,
    RESTORED,
    REVIEWER,
    LandmarkScreen,
    residual_scale,
    screen_landmarks,
)
from mapreview.backend.pcm import pcm_consistent_set
from mapreview.config import BackendConfig
from mapreview.errors import ConfigError, SolverError
from mapreview.lazy import lazy_module
from mapreview.types import Decision, LoopCandidate, LoopStatus, PoseGraph, Solution

if TYPE_CHECKING:
    import gtsam
else:
    gtsam = lazy_module("gtsam")


# GTSAM's symbol keys: the character in the top byte, the index below (``gtsam.symbol``)
_X_KEY = ord("x") << 56
_L_KEY = ord("l") << 56
_M_KEY = ord("m") << 56  # the window's landmark variables (a new one per visit)


def X(k: int) -> int:  # noqa: N802 (GTSAM's shorthand)
    """The key of keyframe ``k``'s pose (``gtsam.symbol_shorthand.X(k)``, without the call)."""
    return _X_KEY | int(k)


def L(k: int) -> int:  # noqa: N802 (GTSAM's shorthand)
    """The key of landmark ``k``'s position (``gtsam.symbol_shorthand.L(k)``)."""
    return _L_KEY | int(k)

log = logging.getLogger(__name__)

# Gauge: the first pose is held at its initial value.
PRIOR_SIGMAS = np.array([1e-4, 1e-4, 1e-5])
# The loops' noise-scale estimate has settled when a round changes it by less than this factor
# down (or by less than 1 / robust_scale_trigger up).
SCALE_SETTLED = 0.8
# An observation closer than this to the sensor has no defined bearing.
MIN_RANGE_M = 1e-3


# --------------------------------------------------------------------------------------------
# factors


def _pose(p: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _between(
    i: int, j: int, rel: np.ndarray, cov: np.ndarray, huber_k: float = 0.0
) -> gtsam.BetweenFactorPose2:
    return _betweens([i], [j], np.reshape(rel, (1, 3)), np.reshape(cov, (1, 3, 3)), huber_k)[0]


def _betweens(
    i: Sequence[int] | np.ndarray,
    j: Sequence[int] | np.ndarray,
    rel: np.ndarray,
    cov: np.ndarray,
    huber_k: float = 0.0,
) -> list[gtsam.BetweenFactorPose2]:
    """``BetweenFactorPose2`` from ``X(i)`` to ``X(j)`` of ``rel`` ``(n, 3)`` and covariance
    ``cov`` ``(n, 3, 3)`` (under one shared Huber kernel of ``huber_k`` when > 0), for many
    edges at once: the keys, poses and covariances converted in NumPy, one GTSAM call each
    for the noise model, the pose and the factor."""
    covs = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    huber = _huber(huber_k)
    robust = gtsam.noiseModel.Robust.Create
    gaussian = gtsam.noiseModel.Gaussian.Covariance
    pose, factor = gtsam.Pose2, gtsam.BetweenFactorPose2
    out: list[gtsam.BetweenFactorPose2] = []
    for a, b, (x, y, t), c in zip(
        _keys("x", np.asarray(i, dtype=np.int64)),
        _keys("x", np.asarray(j, dtype=np.int64)),
        np.asarray(rel, dtype=float).reshape(-1, 3).tolist(),
        covs,
        strict=True,
    ):
        noise = gaussian(c) if huber is None else robust(huber, gaussian(c))
        out.append(factor(a, b, pose(x, y, t), noise))
    return out


def _keys(char: str, index: np.ndarray) -> list[int]:
    """GTSAM's symbol keys ``char`` + ``index`` (``gtsam.symbol``: the character in the top
    byte), for many indices at once."""
    return (np.asarray(index, dtype=np.uint64) | np.uint64(ord(char) << 56)).tolist()


def _pose_values(poses: np.ndarray) -> gtsam.Values:
    """``poses`` ``(K, 3)`` as ``X(0)``, ..., ``X(K - 1)``."""
    v = gtsam.Values()
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    pose = gtsam.Pose2
    for key, (x, y, t) in zip(_keys("x", np.arange(len(p))), p.tolist(), strict=True):
        v.insert(key, pose(x, y, t))
    return v


def _landmark_points(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """The landmarks ``L(i)`` in ``values``: their indices ``i`` and ``(n, 2)`` positions (the
    only 2-D points of the global solve's values; GTSAM keeps keys sorted, so
    ``extractPoint2`` returns them in index order)."""
    keys = np.asarray(values.keys(), dtype=np.uint64)
    index = (keys[(keys >> np.uint64(56)) == np.uint64(ord("l"))] & np.uint64((1 << 56) - 1)).astype(np.int64)
    if index.size == 0:
        return index, np.zeros((0, 2))
    return index, np.asarray(gtsam.utilities.extractPoint2(values), dtype=float).reshape(-1, 2)


def _huber(k: float) -> gtsam.noiseModel.mEstimator.Huber | None:
    return gtsam.noiseModel.mEstimator.Huber.Create(k) if k > 0 else None


def _bearing_range_noises(
    xy: np.ndarray, cov: np.ndarray, huber_k: float = 0.0
) -> tuple[np.ndarray, np.ndarray, list[gtsam.noiseModel.Base | None]]:
    """Trees observed at ``xy`` ``(O, 2)`` (body frame) with covariances ``cov`` ``(O, 2, 2)``
    as bearing–range measurements: bearings, ranges, and the noise models, the covariance
    propagated with the Jacobian of (bearing, range) (None where the range is below
    ``MIN_RANGE_M``: no defined bearing)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    r = np.hypot(x, y)
    ok = r >= MIN_RANGE_M
    rs = np.where(ok, r, 1.0)
    jac = np.empty((len(xy), 2, 2))
    jac[:, 0, 0], jac[:, 0, 1] = -y / rs**2, x / rs**2
    jac[:, 1, 0], jac[:, 1, 1] = x / rs, y / rs
    c = jac @ np.asarray(cov, dtype=float).reshape(-1, 2, 2) @ jac.transpose(0, 2, 1)
    huber = _huber(huber_k)
    noises: list[gtsam.noiseModel.Base | None] = [None] * len(xy)
    for n in np.flatnonzero(ok).tolist():
        noise = gtsam.noiseModel.Gaussian.Covariance(c[n])
        noises[n] = noise if huber is None else gtsam.noiseModel.Robust.Create(huber, noise)
    return np.arctan2(y, x), r, noises


class _Factors:
    """The graph's factors, built once: base (prior, odometry, landmarks) and one per loop."""

    def __init__(
        self,
        graph: PoseGraph,
        use_landmarks: bool = True,
        odom_huber_k: float = 0.0,
        landmark_huber_k: float = 0.0,
        tie_sigma_m: float = 0.0,
        landmark_mask: np.ndarray | None = None,
        landmark_noise_scale: float = 1.0,
        link_sigma_m: float = 0.005,
    ) -> None:
        self.graph = graph
        self.prior = gtsam.PriorFactorPose2(
            X(0), _pose(graph.initial[0]), gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)
        )
        self.odom = _betweens(graph.odom_from, graph.odom_to, graph.odom_rel, graph.odom_cov, odom_huber_k)
        self.odom_measured = list(self.odom)  # the front-end's edges, for the residuals
        self.n_odom_factors = 1 + len(self.odom)  # prior and odometry come first in base
        self._use_landmarks = bool(use_landmarks)
        self._landmark_huber_k = float(landmark_huber_k)
        # per observation: its factor at noise_scale, or None (built on first use: the window
        # replay makes its own on other keys); the landmark factors in the solve and the base
        # graph, built on first use after a change
        self._every: list[gtsam.BearingRangeFactor2D | None] | None = None
        self._landmarks: list[gtsam.BearingRangeFactor2D] | None = None
        self._base: tuple[list[gtsam.NoiseModelFactor], gtsam.NonlinearFactorGraph] | None = None
        self.noise_scale = float("nan")
        self.landmark_mask = np.zeros(len(graph.landmark_xy), dtype=bool)
        self.set_landmarks(landmark_mask, landmark_noise_scale)
        has_obs = np.zeros(len(graph.landmark_xy), dtype=bool)
        if use_landmarks:
            has_obs[np.asarray(graph.obs_landmark, dtype=np.int64)] = True
        self.loops = _betweens(
            [c.i for c in graph.loops],
            [c.j for c in graph.loops],
            np.array([c.rel_pose for c in graph.loops], dtype=float).reshape(-1, 3),
            np.array([c.cov for c in graph.loops], dtype=float).reshape(-1, 3, 3),
        )
        # landmark ties of each loop: (a, b) pairs with a < b, one factor per pair however many
        # loops matched it (in the solve when any of them is and both landmarks are)
        self.tie_factors: dict[tuple[int, int], gtsam.NonlinearFactor] = {}
        self.loop_ties: list[list[tuple[int, int]]] = [[] for _ in graph.loops]
        ties = np.asarray(graph.loop_landmark_ties, dtype=np.int64).reshape(-1, 4)
        if use_landmarks and tie_sigma_m > 0 and len(ties):
            by_ij: dict[tuple[int, int], list[tuple[int, int]]] = {}
            for i, j, a, b in ties.tolist():
                if a != b and 0 <= min(a, b) and max(a, b) < len(has_obs):
                    if has_obs[a] and has_obs[b]:
                        by_ij.setdefault((i, j), []).append((min(a, b), max(a, b)))
            noise: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(2, float(tie_sigma_m))
            if landmark_huber_k > 0:
                noise = gtsam.noiseModel.Robust.Create(
                    gtsam.noiseModel.mEstimator.Huber.Create(landmark_huber_k), noise
                )
            for c, lp in enumerate(graph.loops):
                pairs = sorted(set(by_ij.get((lp.i, lp.j), [])))
                self.loop_ties[c] = pairs
                for a, b in pairs:
                    if (a, b) not in self.tie_factors:
                        self.tie_factors[(a, b)] = gtsam.BetweenFactorPoint2(
                            L(a), L(b), np.zeros(2), noise
                        )
        # the reviewer's merges and splits of landmarks (GlobalSolver.set_landmark_links): a
        # merge is a zero-offset tie like a loop's, always in the solve; a split takes out the
        # loop ties that would join its two landmarks' stems
        self.links: dict[tuple[int, int], Decision] = {}
        self.link_factors: dict[tuple[int, int], gtsam.NonlinearFactor] = {}
        link_noise: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(2, float(link_sigma_m))
        if landmark_huber_k > 0:
            link_noise = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(landmark_huber_k), link_noise
            )
        self._link_noise = link_noise

    def set_links(self, links: Mapping[tuple[int, int], Decision]) -> bool:
        """The reviewer's links ``{(a, b): accepted (merged) or rejected (split)}``, ``a < b``;
        returns whether they changed (the variables stay the same)."""
        links = {(min(a, b), max(a, b)): Decision(d) for (a, b), d in links.items() if Decision(d) is not Decision.UNDECIDED}
        if links == self.links:
            return False
        self.links = links
        for a, b in links:
            if (a, b) not in self.link_factors:
                self.link_factors[(a, b)] = gtsam.BetweenFactorPoint2(L(a), L(b), np.zeros(2), self._link_noise)
        return True

    def merge_ties(self) -> list[tuple[int, int]]:
        """The reviewer's merges whose two landmarks are both in the solve."""
        obs = self.observed
        return [t for t, d in sorted(self.links.items()) if d is Decision.ACCEPTED and obs[t[0]] and obs[t[1]]]

    def set_landmarks(self, mask: np.ndarray | None = None, noise_scale: float = 1.0) -> bool:
        """Put the landmarks of ``mask`` ``(L,)`` (None: all) in the base factors, their
        observation standard deviations times ``noise_scale``. Returns whether anything
        changed (then values of an earlier solve need :meth:`reseed`)."""
        g = self.graph
        n_lm = len(g.landmark_xy)
        mask = np.ones(n_lm, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).copy()
        if not self._use_landmarks:
            mask[:] = False
        scale = float(noise_scale)
        if scale == self.noise_scale and np.array_equal(mask, self.landmark_mask):
            return False
        if scale != self.noise_scale:
            self._build_landmarks(scale)
        self.noise_scale = scale
        self.landmark_mask = mask
        lm_of = np.asarray(g.obs_landmark, dtype=np.int64)
        sel = np.flatnonzero(self._obs_valid & mask[lm_of]) if self._use_landmarks else np.zeros(0, np.int64)
        self.landmark_obs = sel.tolist()  # observation index of each landmark factor
        self._landmarks, self._base = None, None
        observed = np.zeros(n_lm, dtype=bool)
        observed[lm_of[sel]] = True
        self.observed = observed
        return True

    @property
    def landmarks(self) -> list[gtsam.BearingRangeFactor2D]:
        """The bearing–range factors of the observations in the solve (``landmark_obs``)."""
        if self._landmarks is None:
            every = self.all_landmarks()
            self._landmarks = [f for n in self.landmark_obs if (f := every[n]) is not None]
        return self._landmarks

    @property
    def base_factors(self) -> list[gtsam.NoiseModelFactor]:
        """Prior, odometry and the landmark factors in the solve, in this order."""
        return self._built_base()[0]

    @property
    def base(self) -> gtsam.NonlinearFactorGraph:
        """:attr:`base_factors` as a factor graph."""
        return self._built_base()[1]

    def _built_base(self) -> tuple[list[gtsam.NoiseModelFactor], gtsam.NonlinearFactorGraph]:
        if self._base is None:
            factors: list[gtsam.NoiseModelFactor] = [self.prior, *self.odom, *self.landmarks]
            graph = gtsam.NonlinearFactorGraph()
            for f in factors:
                graph.add(f)
            self._base = factors, graph
        return self._base

    def all_landmarks(self) -> list[gtsam.BearingRangeFactor2D | None]:
        """Every observation's bearing–range factor at the current noise scale (None
        without a bearing)."""
        if self._every is None:
            g = self.graph
            pose_keys = _keys("x", np.asarray(g.obs_pose, dtype=np.int64))
            lm_keys = _keys("l", np.asarray(g.obs_landmark, dtype=np.int64))
            factor = gtsam.BearingRangeFactor2D
            self._every = [
                None if noise is None or rot is None else factor(a, b, rot, r, noise)
                for a, b, rot, r, noise in zip(pose_keys, lm_keys, self.obs_rot, self.obs_range_list, self.obs_noise, strict=True)
            ]
        return self._every

    def _build_landmarks(self, scale: float) -> None:
        """Every observation's bearing–range measurement and noise model (None without a
        bearing) with its standard deviations times ``scale``, for the global factors
        (:meth:`all_landmarks`) and the window's (the same on other keys)."""
        g = self.graph
        self._every = None
        if not self._use_landmarks or len(g.obs_pose) == 0:
            self._every = []
            self.obs_rot, self.obs_range, self.obs_noise = [], np.zeros(0), []
            self.obs_range_list: list[float] = []
            self._obs_valid = np.zeros(len(g.obs_pose), dtype=bool)
            return
        bearing, rng, noises = _bearing_range_noises(
            g.obs_xy, np.asarray(g.obs_cov, dtype=float) * scale**2, self._landmark_huber_k
        )
        rot2 = gtsam.Rot2
        self.obs_rot = [None if noise is None else rot2(b) for b, noise in zip(bearing.tolist(), noises, strict=True)]
        self.obs_range, self.obs_noise, self.obs_range_list = rng, noises, rng.tolist()
        self._obs_valid = np.array([noise is not None for noise in noises], dtype=bool)

    def override_odometry(self, overrides: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> bool:
        """Replace odometry edges ``{edge index: (rel, cov)}`` (the others back to the
        front-end's); returns whether anything changed (the variables stay the same)."""
        key = {int(e): (tuple(np.ravel(r)), tuple(np.ravel(c))) for e, (r, c) in overrides.items()}
        if key == getattr(self, "_odom_overrides", {}):
            return False
        g = self.graph
        self.odom = list(self.odom_measured)
        for e, (rel, cov) in overrides.items():
            self.odom[int(e)] = _between(g.odom_from[int(e)], g.odom_to[int(e)], rel, cov)
        self._odom_overrides = key
        self._base = None
        return True

    def reseed(self, values: gtsam.Values) -> gtsam.Values:
        """``values`` restricted to the current variables: poses and the landmarks in the solve
        keep their estimates, a landmark put back starts from its initial position."""
        poses, lm = self.arrays_any(values)
        return self.values(poses, lm)

    def arrays_any(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`arrays`, for values of any earlier landmark set."""
        poses = np.asarray(gtsam.utilities.extractPose2(values), dtype=float).reshape(-1, 3)
        lm = np.array(self.graph.landmark_xy, dtype=float, copy=True)
        index, xy = _landmark_points(values)
        lm[index] = xy
        return poses, lm

    def landmark_chi2(self, values: gtsam.Values) -> np.ndarray:
        """``(O,)`` squared whitened residual of every observation in the solve (with the
        Gaussian part of its noise, also where a Huber loss is applied); NaN for the others.
        Evaluated in NumPy with the factors' own measurement and noise (bearing–range)."""
        poses, lm = self.arrays(values, self.graph.landmark_xy)
        return self.landmark_chi2_at(poses, lm, np.asarray(self.landmark_obs, dtype=np.int64))

    def landmark_chi2_at(self, poses: np.ndarray, landmark_xy: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(O,)`` the chi-square of observations ``obs`` (indices) with ``poses`` and
        ``landmark_xy`` (NaN elsewhere), at the current noise scale."""
        g = self.graph
        out = np.full(len(g.obs_pose), np.nan)
        obs = np.asarray(obs, dtype=np.int64)
        if obs.size == 0:
            return out
        if not hasattr(self, "_br"):
            xy = np.asarray(g.obs_xy, dtype=float)
            r = np.hypot(xy[:, 0], xy[:, 1])
            rs = np.maximum(r, MIN_RANGE_M)
            jac = np.zeros((len(xy), 2, 2))
            jac[:, 0, 0], jac[:, 0, 1] = -xy[:, 1] / rs**2, xy[:, 0] / rs**2
            jac[:, 1, 0], jac[:, 1, 1] = xy[:, 0] / rs, xy[:, 1] / rs
            cov = np.einsum("nij,njk,nlk->nil", jac, np.asarray(g.obs_cov, dtype=float), jac)
            self._br = (np.arctan2(xy[:, 1], xy[:, 0]), r, np.linalg.inv(cov))
        bearing, rng, info = self._br
        p = np.asarray(poses, dtype=float)[np.asarray(g.obs_pose, dtype=np.int64)[obs]]
        d = np.asarray(landmark_xy, dtype=float)[np.asarray(g.obs_landmark, dtype=np.int64)[obs]] - p[:, :2]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        bx, by = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        e = np.column_stack([
            np.arctan2(np.sin(np.arctan2(by, bx) - bearing[obs]), np.cos(np.arctan2(by, bx) - bearing[obs])),
            np.hypot(bx, by) - rng[obs],
        ])
        out[obs] = np.einsum("ni,nij,nj->n", e, info[obs], e) / self.noise_scale**2
        return out

    def ties_of(self, loops: Iterable[int]) -> list[tuple[int, int]]:
        """The landmark pairs tied by any of ``loops`` (sorted, each once), both in the solve,
        without those a reviewer's split keeps apart (:func:`stem_labels`)."""
        obs = self.observed
        ties = sorted({t for c in loops for t in self.loop_ties[c] if obs[t[0]] and obs[t[1]]})
        if not ties or not any(d is Decision.REJECTED for d in self.links.values()):
            return ties
        stem = stem_labels(len(obs), ties, self.links)
        return [t for t in ties if stem[t[0]] == stem[t[1]]]

    def with_loops(
        self, loops: Sequence[int], untied: Sequence[int] = (), base: gtsam.NonlinearFactorGraph | None = None
    ) -> gtsam.NonlinearFactorGraph:
        """Base factors, then the loops with their landmark ties, then ``untied`` loops alone
        (the robust classifier's candidates, whose ties wait for its verdict)."""
        g = gtsam.NonlinearFactorGraph()
        g.push_back(self.base if base is None else base)
        for c in loops:
            g.add(self.loops[c])
        for t in self.ties_of(loops):
            g.add(self.tie_factors[t])
        for t in self.merge_ties():
            g.add(self.link_factors[t])
        for c in untied:
            g.add(self.loops[c])
        return g

    def frozen_base(self, values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
        """The base factors with the tree observations' Huber losses frozen at ``values`` as
        Gaussians of the equivalent weight (one IRLS step). GTSAM's GNC replaces robust noise
        models by their Gaussian part, which hands a wrong association its full quadratic cost
        and makes the true loops look like outliers against it (on the 120 s sample forest log
        every true loop was dropped). The odometry keeps GNC's Gaussian: freezing it at an
        optimum bent by an accepted wrong loop would keep that bend."""
        g = gtsam.NonlinearFactorGraph()
        for n, f in enumerate(self.base_factors):
            model = f.noiseModel()
            if n >= self.n_odom_factors and isinstance(model, gtsam.noiseModel.Robust):
                # the models built here: a Gaussian under a Huber kernel (the stubs type
                # both parts as their base classes, which lack covariance() and weight())
                gauss = cast(gtsam.noiseModel.Gaussian, model.noise())
                r = float(np.linalg.norm(gauss.whiten(f.unwhitenedError(values))))
                huber = cast(gtsam.noiseModel.mEstimator.Huber, model.robust())
                w = max(float(huber.weight(r)), 1e-6)  # Huber: min(1, k / r)
                g.add(f.cloneWithNewNoiseModel(gtsam.noiseModel.Gaussian.Covariance(gauss.covariance() / w)))
            else:
                g.add(f)
        return g

    def values(self, poses: np.ndarray, landmark_xy: np.ndarray) -> gtsam.Values:
        """``poses`` ``(K, 3)`` as ``X(k)`` and the landmarks in the solve of ``landmark_xy``
        as ``L(i)``."""
        v = _pose_values(poses)
        lms = np.flatnonzero(self.observed)
        xy = np.asarray(landmark_xy, dtype=float)[lms].tolist()
        for key, (x, y) in zip(_keys("l", lms), xy, strict=True):
            v.insert(key, np.array([x, y]))
        return v

    def arrays(
        self, values: gtsam.Values, landmark_fallback: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, 3)`` poses and ``(L, 2)`` landmarks out of ``values`` (unobserved landmarks keep
        ``landmark_fallback``)."""
        poses = gtsam.utilities.extractPose2(values)
        # extractPose2 returns poses in key order, which is index order for X(k)
        lm = np.array(landmark_fallback, dtype=float, copy=True)
        index, xy = _landmark_points(values)
        keep = self.observed[index]
        lm[index[keep]] = xy[keep]
        return np.asarray(poses, dtype=float).reshape(-1, 3), lm

    def odom_r2(self, values: gtsam.Values, edges: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Squared whitened residual of every odometry edge, or of ``edges`` (indices): the
        front-end's, with its Gaussian covariance."""
        idx = np.arange(len(self.odom)) if edges is None else np.asarray(edges, dtype=np.int64)
        if idx.size == 0:
            return np.zeros(0)
        e = np.array([self.odom_measured[int(n)].unwhitenedError(values) for n in idx])
        info = np.linalg.inv(np.asarray(self.graph.odom_cov, dtype=float)[idx])
        return np.maximum(np.einsum("ni,nij,nj->n", e, info, e), 0.0)

    def residuals(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual norms ``sqrt(e^T cov^-1 e)`` of every loop and odometry edge (with
        the Gaussian covariance, also where a Huber loss is applied)."""
        loop = np.array([np.sqrt(2.0 * f.error(values)) for f in self.loops])
        return loop, np.sqrt(self.odom_r2(values))


def _lm_params(config: BackendConfig) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(config.max_iterations))
    p.setRelativeErrorTol(float(config.relative_error_tol))
    p.setAbsoluteErrorTol(0.0)
    return p


# GTSAM eliminates recursively along its elimination tree; a long chain of poses with few loops
# makes that tree deep enough to overflow the main thread's stack (a segfault near 100k poses
# of pure odometry). Large problems therefore run in a thread with a big stack.
BIG_STACK_BYTES = 1 << 30
BIG_PROBLEM_KEYS = 20_000


_T = TypeVar("_T")


def _run(fn: Callable[[], _T], n_keys: int) -> _T:
    """``fn()`` — in a thread with a 1 GiB stack when the problem has many variables."""
    if n_keys < BIG_PROBLEM_KEYS:
        return fn()
    box: dict[str, object] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # re-raised in the caller's thread
            box["error"] = exc

    old = threading.stack_size()
    threading.stack_size(BIG_STACK_BYTES)
    try:
        worker = threading.Thread(target=target, name="gtsam-solve")
        worker.start()
    finally:
        threading.stack_size(old)
    worker.join()
    error = box.get("error")
    if isinstance(error, BaseException):
        raise error
    return cast(_T, box["value"])


def _optimize_lm(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    config: BackendConfig,
    params: gtsam.LevenbergMarquardtParams | None = None,
) -> tuple[gtsam.Values, int]:
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params or _lm_params(config))
    try:
        values = _run(opt.optimize, initial.size())
    except RuntimeError as exc:  # gtsam raises IndeterminantLinearSystem etc. as RuntimeError
        raise SolverError(f"Levenberg–Marquardt failed: {exc}") from exc
    return values, int(opt.iterations())


def _optimize_gnc(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    params: gtsam.GncLMParams,
    inlier_probability: float,
) -> gtsam.Values:
    opt = gtsam.GncLMOptimizer(graph, initial, params)
    opt.setInlierCostThresholdsAtProbability(inlier_probability)
    try:
        return _run(opt.optimize, initial.size())
    except RuntimeError as exc:
        raise SolverError(f"GNC failed: {exc}") from exc


def _with_dcs(
    graph: gtsam.NonlinearFactorGraph, loops: list[gtsam.BetweenFactorPose2], phi: float
) -> gtsam.NonlinearFactorGraph:
    """``graph`` and ``loops`` under dynamic covariance scaling of ``phi``."""
    out = gtsam.NonlinearFactorGraph()
    out.push_back(graph)
    kernel = gtsam.noiseModel.mEstimator.DCS.Create(float(phi))
    for f in loops:
        out.add(f.cloneWithNewNoiseModel(gtsam.noiseModel.Robust.Create(kernel, f.noiseModel())))
    return out


def _extend_chain(
    g: PoseGraph,
    f: _Factors,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    initial: gtsam.Values,
    keyframes: range,
    odom_by_to: dict[int, int],
) -> list[int]:
    """Poses ``keyframes`` into ``values``, each from the optimized previous one by its
    odometry (added to ``graph``; the first from ``initial``; without odometry into it, the
    initial relative placement). Returns the odometry edges added."""
    added: list[int] = []
    for k in keyframes:
        e = odom_by_to.get(k)
        if k == 0:
            pose = initial.atPose2(X(0))
        elif e is not None:
            pose = values.atPose2(X(int(g.odom_from[e]))).compose(_pose(g.odom_rel[e]))
            graph.add(f.odom[e])
            added.append(e)
        else:  # no odometry into k: keep the initial relative placement
            rel = initial.atPose2(X(k - 1)).between(initial.atPose2(X(k)))
            pose = values.atPose2(X(k - 1)).compose(rel)
        values.insert(X(k), pose)
    return added


def _statuses(weights: np.ndarray, decided: dict[int, Decision]) -> np.ndarray:
    out = []
    for c, w in enumerate(weights):
        d = decided.get(c)
        if d is Decision.ACCEPTED:
            out.append(LoopStatus.ACCEPTED)
        elif d is Decision.REJECTED:
            out.append(LoopStatus.REJECTED)
        else:
            out.append(LoopStatus.KEPT if w > 0.5 else LoopStatus.DROPPED)
    return np.array(out, dtype=object)


# --------------------------------------------------------------------------------------------
# front-end and window


def frontend_solution(graph: PoseGraph) -> Solution:
    """The initial (front-end) poses as a Solution of kind "frontend": no loop is used, so
    every candidate is "undecided-dropped" with weight 0; residuals are evaluated there."""
    t0 = time.perf_counter()
    factors = _Factors(graph)
    values = factors.values(graph.initial, graph.landmark_xy)
    loop_res, odom_res = factors.residuals(values)
    err = float(factors.base.error(values))
    n = len(graph.loops)
    return Solution(
        kind="frontend",
        poses=np.array(graph.initial, dtype=float, copy=True),
        landmark_xy=np.array(graph.landmark_xy, dtype=float, copy=True),
        loop_weight=np.zeros(n),
        loop_status=np.array([LoopStatus.DROPPED] * n, dtype=object),
        loop_residual=loop_res,
        odom_residual=odom_res,
        initial_error=err,
        final_error=err,
        iterations=0,
        time_s=time.perf_counter() - t0,
    )


def _estimate_or(read: Callable[[int], gtsam.Pose2 | np.ndarray], key: int, fallback: np.ndarray) -> np.ndarray:
    """The smoother's estimate of ``key``, or ``fallback`` when it was marginalized already."""
    try:
        est = read(key)
    except (IndexError, RuntimeError):
        return np.asarray(fallback, dtype=float).copy()
    return _pose_array(est) if isinstance(est, gtsam.Pose2) else np.asarray(est, dtype=float)


# GTSAM's fixed-lag smoothers (their common base class lacks calculateEstimatePose2 in the stubs)
_Smoother: TypeAlias = "gtsam.IncrementalFixedLagSmoother | gtsam.BatchFixedLagSmoother"
# keyframe and landmark keys -> timestamps (s), with the key type the stubs give update()
_Stamps: TypeAlias = dict[SupportsInt | SupportsIndex, SupportsFloat | SupportsIndex]


def _window_smoother(config: BackendConfig) -> _Smoother:
    """GTSAM's fixed-lag smoother of ``config.window_smoother`` over ``config.window_s``."""
    lag = float(config.window_s)
    if config.window_smoother == "incremental":
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        # relinearize as often per keyframe as with one update per keyframe (GTSAM's default
        # is every 10th update)
        params.relinearizeSkip = max(1, 10 // max(int(config.window_batch), 1))
        # reuse the slots of marginalized factors: the smoother's graph stays the window's size
        params.findUnusedFactorSlots = True
        return gtsam.IncrementalFixedLagSmoother(lag, params)
    if config.window_smoother == "batch":
        return gtsam.BatchFixedLagSmoother(lag, _lm_params(config))
    raise ConfigError(
        f"backend.window_smoother: unknown value {config.window_smoother!r}; use 'incremental' or 'batch'"
    )


def solve_window(graph: PoseGraph, config: BackendConfig | None = None) -> Solution:
    """Replay the flight through GTSAM's fixed-lag smoother over the last ``window_s`` seconds.

    Each keyframe adds its odometry edge and tree observations (and any loop whose older end is
    still inside the window — candidates are at least ``loop_min_separation_s`` apart, so with
    the defaults none is). A pose's "window" estimate is the smoother's estimate when the pose
    leaves the window (or at the end of the flight), as the on-board estimator would have had
    it. A landmark that left the window and is seen again re-enters as a new variable, seeded
    from its last estimate. ``config.window_smoother`` picks "incremental" (iSAM2) or "batch".
    The smoother is updated once per ``config.window_batch`` keyframes (iSAM2 relinearizing at
    the same keyframe cadence as with one update per keyframe); a pose's estimate is then taken
    when the next update would marginalize it, i.e. with up to ``window_batch - 1`` keyframes
    less of its future than with single updates (on the sample forest log: ATE 1.137 cm vs
    1.135 cm, 2.8x faster at 5).
    """
    config = config or BackendConfig()
    t_start = time.perf_counter()
    smoother = _window_smoother(config)
    screen = (
        screen_landmarks(graph, config) if config.landmark_gating and config.use_landmarks else None
    )
    factors = _Factors(
        graph,
        use_landmarks=config.use_landmarks,
        odom_huber_k=float(config.odom_huber_k),
        landmark_huber_k=float(config.landmark_huber_k),
        landmark_mask=screen.kept if screen is not None else None,
    )
    replay = _WindowReplay(graph, config, factors, smoother)
    for k in range(graph.n_poses):
        replay.add_keyframe(k)
        if replay.due(k):
            replay.update(k)
    return _window_solution(graph, factors, screen, replay, time.perf_counter() - t_start)


class _WindowReplay:
    """The state of :func:`solve_window`'s replay: the factors and values waiting for the next
    smoother update, the latest estimates, and the estimates taken as variables leave."""

    def __init__(
        self, graph: PoseGraph, config: BackendConfig, factors: _Factors, smoother: _Smoother
    ) -> None:
        self.graph, self.factors, self.smoother = graph, factors, smoother
        self.lag = float(config.window_s)
        self.batch = max(int(config.window_batch), 1)
        self.t_s = (np.asarray(graph.stamp_ns, dtype=np.int64) - int(graph.stamp_ns[0])) * 1e-9
        self.times = self.t_s.tolist()
        # the observations in the solve by keyframe, in observation order (a landmark left
        # out, or an observation with no bearing, is not)
        obs = np.asarray(factors.landmark_obs, dtype=np.int64)
        pose_of = np.asarray(graph.obs_pose, dtype=np.int64)[obs]
        bounds = np.searchsorted(pose_of, np.arange(graph.n_poses + 1)) if np.all(np.diff(pose_of) >= 0) else None
        if bounds is None:  # observations not in keyframe order
            order = np.argsort(pose_of, kind="stable")
            obs, pose_of = obs[order], pose_of[order]
            bounds = np.searchsorted(pose_of, np.arange(graph.n_poses + 1))
        obs_list, b = obs.tolist(), bounds.tolist()
        self.obs_by_pose = [obs_list[b[k] : b[k + 1]] for k in range(graph.n_poses)]
        self.obs_landmark = np.asarray(graph.obs_landmark, dtype=np.int64).tolist()
        self.odom_by_to = {int(j): e for e, j in enumerate(graph.odom_to)}
        self.loops_by_j: dict[int, list[int]] = {}
        for c, lp in enumerate(graph.loops):
            self.loops_by_j.setdefault(lp.j, []).append(c)
        self.out_poses = np.array(graph.initial, dtype=float, copy=True)
        self.out_lm = np.array(graph.landmark_xy, dtype=float, copy=True)
        self.current = np.array(graph.initial, dtype=float, copy=True)  # latest estimates
        # the latest estimates of the poses given to the smoother as GTSAM poses (made of the
        # numbers in current), the odometry steps as GTSAM poses
        self.current_pose: list[gtsam.Pose2 | None] = [None] * graph.n_poses
        self.odom_pose = [gtsam.Pose2(x, y, t) for x, y, t in np.asarray(graph.odom_rel, dtype=float).reshape(-1, 3).tolist()]
        self.odom_from = np.asarray(graph.odom_from, dtype=np.int64).tolist()
        self.lm_key: dict[int, int] = {}  # graph landmark -> current smoother key
        self.lm_last_t: dict[int, float] = {}
        self.lm_generation = 0
        self.next_to_leave = 0
        self.first_pending = 0  # the oldest keyframe not yet given to the smoother
        self.used_loops: set[int] = set()
        self._pending()

    def _pending(self) -> None:
        self.new_f = gtsam.NonlinearFactorGraph()
        self.new_v = gtsam.Values()
        self.stamps: _Stamps = {}

    def add_keyframe(self, k: int) -> None:
        """Keyframe ``k``'s pose (seeded by its odometry from the latest estimates), odometry
        edge, tree observations and loops into the pending update."""
        g, t = self.graph, self.times[k]
        self.stamps[X(k)] = t
        if k == 0:
            self.new_f.add(self.factors.prior)
            pose = _pose(g.initial[0])
        else:
            e = self.odom_by_to.get(k)
            if e is None:
                raise SolverError(
                    f"pose {k} has no odometry edge from pose {k - 1}: the window replay needs a chain"
                )
            self.new_f.add(self.factors.odom[e])
            i = self.odom_from[e]
            moved = (self.current_pose[i] or _pose(self.current[i])).compose(self.odom_pose[e])
            self.current[k] = xyt = (moved.x(), moved.y(), moved.theta())
            pose = gtsam.Pose2(*xyt)
        self.current_pose[k] = pose
        self.new_v.insert(X(k), pose)
        if self.obs_by_pose[k]:
            self._add_observations(k, pose)
        for c in self.loops_by_j.get(k, []):
            if g.loops[c].i >= self.next_to_leave:  # its older end is still inside the window
                self.new_f.add(self.factors.loops[c])
                self.used_loops.add(c)

    def _add_observations(self, k: int, pose: gtsam.Pose2) -> None:
        """Keyframe ``k``'s tree observations. On a landmark's first visit to the window its
        variable is the global one, ``L(i)``, and the observations are the global factors;
        when it left the window and is seen again it is a new variable (``m`` keys) with new
        factors of the same measurement and noise."""
        f, t = self.factors, self.times[k]
        lm_key, lm_last_t, stamps = self.lm_key, self.lm_last_t, self.stamps
        every, add, obs_landmark = f.all_landmarks(), self.new_f.add, self.obs_landmark
        left = t - self.lag  # a landmark last seen before this left the window
        for n in self.obs_by_pose[k]:
            lm = obs_landmark[n]
            key = lm_key.get(lm)
            if key is not None and lm_last_t[lm] < left:
                del lm_key[lm]  # it left the window: start a new variable
                key = None
            if key is None:
                if lm not in lm_last_t:
                    key = lm_key[lm] = _L_KEY | lm
                    xy = self.graph.obs_xy[n]
                    seed = pose.transformFrom(np.array([float(xy[0]), float(xy[1])]))
                else:
                    key = lm_key[lm] = _M_KEY | self.lm_generation
                    self.lm_generation += 1
                    seed = self.out_lm[lm]
                self.new_v.insert(key, np.asarray(seed, dtype=float).copy())
            if key >= _M_KEY:  # an m key (L keys are below): new factors
                add(gtsam.BearingRangeFactor2D(X(k), key, f.obs_rot[n], f.obs_range_list[n], f.obs_noise[n]))
            else:
                add(every[n])
            lm_last_t[lm] = t
            stamps[key] = t

    def due(self, k: int) -> bool:
        """Whether the pending batch goes to the smoother after keyframe ``k``: at its last
        keyframe, or earlier when the next keyframe would push its first pose out of the
        window (a gap in the log, keyframes farther apart than window_s / window_batch): the
        smoother would marginalize that pose in the very update that adds it, before its
        estimate is taken."""
        n = self.graph.n_poses
        if not (k + 1) % self.batch or k + 1 >= n:
            return True
        return bool(self.times[k + 1] - self.lag >= self.times[self.first_pending])

    def update(self, k: int) -> None:
        """The pending batch into the smoother, then the estimates of what the next update
        will marginalize."""
        self.first_pending = k + 1
        try:
            self.smoother.update(self.new_f, self.new_v, self.stamps)
        except RuntimeError as exc:
            raise SolverError(f"fixed-lag smoother failed at keyframe {k}: {exc}") from exc
        self._pending()
        self._take_estimates(k)

    def _take_estimates(self, k: int) -> None:
        """After the update at keyframe ``k``: the estimates of the poses and landmarks that the
        next update (at the end of the next batch) will marginalize, and the latest pose."""
        n, lag, t_s, sm = self.graph.n_poses, self.lag, self.times, self.smoother
        last = k + 1 == n
        t_next = t_s[min(k + self.batch, n - 1)] if not last else np.inf
        while self.next_to_leave <= k and t_s[self.next_to_leave] < t_next - lag:
            # a pose that came in with this batch after a time gap longer than the window
            # already left with this update: its estimate is the odometry's
            i = self.next_to_leave
            self.out_poses[i] = _estimate_or(sm.calculateEstimatePose2, X(i), self.current[i])
            self.next_to_leave += 1
        if not last:
            est = sm.calculateEstimatePose2(X(k))
            self.current[k] = xyt = (est.x(), est.y(), est.theta())
            self.current_pose[k] = gtsam.Pose2(*xyt)
        for lm, key in list(self.lm_key.items()):
            if self.lm_last_t[lm] < t_next - lag or last:
                self.out_lm[lm] = _estimate_or(sm.calculateEstimatePoint2, key, self.out_lm[lm])
                if not last:
                    del self.lm_key[lm]


def _window_solution(
    graph: PoseGraph, factors: _Factors, screen: LandmarkScreen | None, replay: _WindowReplay, time_s: float
) -> Solution:
    """The window's estimates as a Solution, with the residuals and errors of the global
    factors there."""
    out_poses, out_lm = replay.out_poses, replay.out_lm
    values = factors.values(out_poses, out_lm)
    loop_res, odom_res = factors.residuals(values)
    initial_error = float(factors.base.error(factors.values(graph.initial, graph.landmark_xy)))
    final_error = float(factors.base.error(values))
    n = len(graph.loops)
    weights = np.array([1.0 if c in replay.used_loops else 0.0 for c in range(n)])
    return Solution(
        landmark_status=np.where(factors.landmark_mask, KEPT, REJECTED).astype(object),
        landmark_reason=screen.reason.copy() if screen is not None else np.full(len(out_lm), "", dtype=object),
        kind="window",
        poses=out_poses,
        landmark_xy=out_lm,
        loop_weight=weights,
        loop_status=_statuses(weights, {}),
        loop_residual=loop_res,
        odom_residual=odom_res,
        initial_error=initial_error,
        final_error=final_error,
        iterations=graph.n_poses,
        time_s=time_s,
    )


def _observed_world(graph: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """``(O, 2)`` every tree observation in the world with ``poses`` of its keyframe."""
    p = np.asarray(poses, dtype=float)[np.asarray(graph.obs_pose, dtype=np.int64)]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    x, y = np.asarray(graph.obs_xy, dtype=float).T
    return np.column_stack([p[:, 0] + c * x - s * y, p[:, 1] + s * x + c * y])


def _pose_array(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


# --------------------------------------------------------------------------------------------
# global


class GlobalSolver:
    """Global optimization of a pose graph under review decisions.

    ``solve(decisions)`` maps ``LoopCandidate.id`` → :class:`Decision`: accepted loops are
    always in with full weight, rejected ones never, undecided ones are classified by
    ``config.robust``: "gnc" (GTSAM's GncLMOptimizer, Geman–McClure by default, odometry,
    landmarks and accepted loops as known inliers; seeded by PCM's set when
    ``gnc_seed_pcm``: started at its optimum, loops beyond ``gnc_seed_margin`` times the
    threshold there left out), "pcm" (pairwise consistency, maximum
    clique) or "none" (all kept). The kept set is then optimized with Levenberg–Marquardt and
    the verdict checked once there: kept loops whose whitened residual is beyond the
    chi-square threshold (``gnc_inlier_probability``, 3 dof) are dropped and the rest optimized
    again. A loop's landmark ties are in the solve exactly when the loop is (accepted, or
    undecided and kept); GNC classifies the undecided loops on their pose evidence alone, with
    the ties of the accepted loops among the known inliers.

    Warm start: a later ``solve`` starts from the previous solution and keeps the previous
    classification of the undecided loops; only when a kept loop's residual then falls beyond the
    chi-square threshold is the robust classification run again, from the warm values. When a
    decided loop becomes undecided again (undo), the classifier runs too, from the warm values.
    """

    def __init__(self, graph: PoseGraph, config: BackendConfig | None = None) -> None:
        self.graph = graph
        self.config = config or BackendConfig()
        if self.config.robust not in ("dcs", "gnc", "pcm", "none"):
            raise ConfigError(
                f"backend.robust: unknown value {self.config.robust!r}; "
                "use 'dcs', 'gnc', 'pcm' or 'none'"
            )
        if graph.n_poses == 0:
            raise SolverError("the pose graph has no poses")
        self._index = {lp.id: c for c, lp in enumerate(graph.loops)}
        self._values: gtsam.Values | None = None
        self._kept: np.ndarray | None = None  # per loop: kept by the robust classifier
        self._prev_undecided: set[int] = set()
        self._initial_values: gtsam.Values | None = None
        self._last_graph: gtsam.NonlinearFactorGraph | None = None
        self._marginals: gtsam.Marginals | None = None
        self._threshold = float(chi2.ppf(self.config.gnc_inlier_probability, 3))
        # the DCS classifier's bound on a kept loop's squared residual (its last verdict's)
        self._bound: float | None = None
        # the values at which the nothing-to-reject check's LM converged (see _all_fit)
        self._optimum: gtsam.Values | None = None
        self.last_solution: Solution | None = None
        # landmark gating (see _gate_landmarks): the front-end screen once, the post-solve
        # rejections and the calibrated noise scale of the current solve
        n_lm = len(graph.landmark_xy)
        gating = bool(self.config.landmark_gating) and self.config.use_landmarks
        self.screen: LandmarkScreen | None = screen_landmarks(graph, self.config) if gating else None
        self._residual_rejected: set[int] = set()
        self._noise_scale = 1.0
        #: when True every landmark the reviewer did not restore is left out (the pipeline's
        #: fall-back when the landmarks made the map worse than the front-end's)
        self.landmarks_off = False
        self._landmark_reason = np.full(n_lm, "", dtype=object)
        if self.screen is not None:
            self._landmark_reason = self.screen.reason.copy()
        self.factors = _Factors(
            graph,
            use_landmarks=self.config.use_landmarks,
            odom_huber_k=float(self.config.odom_huber_k),
            landmark_huber_k=float(self.config.landmark_huber_k),
            tie_sigma_m=float(self.config.loop_tie_sigma_m) if self.config.loop_landmark_ties else 0.0,
            landmark_mask=self.screen.kept if self.screen is not None else None,
            link_sigma_m=float(self.config.loop_tie_sigma_m),
        )

    # ----------------------------------------------------------------------------------------
    def solve(
        self,
        decisions: Mapping[int, Decision] | None = None,
        landmark_decisions: Mapping[int, Decision] | None = None,
    ) -> Solution:
        """Optimize under ``decisions`` (keys: loop ids; missing ids are undecided) and
        ``landmark_decisions`` (keys: landmark indices; accepted puts a landmark in whatever the
        tests say, rejected leaves it out), then gate the landmarks (:meth:`_gate_landmarks`)."""
        t0 = time.perf_counter()
        lm_decided = self._landmark_decided(landmark_decisions or {})
        # the post-solve tests start from the previous verdict (a warm start) and re-admit what
        # passes at the new optimum: what a wrong accepted loop made fail comes back when that
        # loop goes (see _gate_landmarks)
        self._apply_landmarks(lm_decided)
        sol = self._solve_loops(decisions)
        if self.config.use_landmarks and self.screen is not None:
            sol = self._gate_landmarks(sol, decisions, lm_decided)
        return self._with_landmarks(sol, lm_decided, time.perf_counter() - t0)

    # ----------------------------------------------------------------------------------------
    # landmark gating — kept apart from the loop classification

    def _landmark_decided(self, decisions: Mapping[int, Decision]) -> dict[int, Decision]:
        n_lm = len(self.graph.landmark_xy)
        out: dict[int, Decision] = {}
        for lm, d in decisions.items():
            if not 0 <= int(lm) < n_lm:
                raise SolverError(f"decision for unknown landmark {lm} (the graph has {n_lm})")
            d = Decision(d)
            if d is not Decision.UNDECIDED:
                out[int(lm)] = d
        return out

    def _auto_reason(self) -> np.ndarray:
        """``(L,)`` why each landmark is out by the tests alone ("" when in)."""
        reason = (
            self.screen.reason.copy()
            if self.screen is not None
            else np.full(len(self.graph.landmark_xy), "", dtype=object)
        )
        for lm in self._residual_rejected:
            if reason[lm] == "":
                reason[lm] = RESIDUAL
        if self.landmarks_off:
            reason[reason == ""] = FALLBACK
        return reason

    def _apply_landmarks(self, lm_decided: dict[int, Decision]) -> None:
        """Put the landmark set and noise scale of the tests and decisions into the factors
        (reseeding the warm values when it changed)."""
        reason = self._auto_reason()
        for lm, d in lm_decided.items():
            reason[lm] = RESTORED if d is Decision.ACCEPTED else REVIEWER
        self._landmark_reason = reason
        mask = (reason == "") | (reason == RESTORED)
        if self.factors.set_landmarks(mask, self._noise_scale):
            self._initial_values = None
            if self._values is not None:
                self._values = self.factors.reseed(self._values)

    def _landmark_cost(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per observation its chi-square, per landmark ``(L,)`` the summed chi-square and the
        number of observations in the solve."""
        per_obs = self.factors.landmark_chi2(values)
        n_lm = len(self.graph.landmark_xy)
        ok = np.isfinite(per_obs)
        lm = np.asarray(self.graph.obs_landmark, dtype=np.int64)
        cost = np.bincount(lm[ok], weights=per_obs[ok], minlength=n_lm)
        count = np.bincount(lm[ok], minlength=n_lm)
        return per_obs, cost, count

    def _gate_landmarks(
        self, sol: Solution, decisions: Mapping[int, Decision] | None, lm_decided: dict[int, Decision]
    ) -> Solution:
        """Landmarks earn their place after the solve. First the observation noise is
        calibrated: the robust scale of the whitened residuals
        (:func:`~mapreview.backend.landmarks.residual_scale`) multiplies the observation
        standard deviations when above 1 (``landmark_calibrate_noise``) and the graph is solved
        again. Then each landmark in the solve whose summed chi-square exceeds the
        ``landmark_chi2_probability`` quantile for ``2m - 2`` dof (``m`` observations) is left
        out — the worst first (those within half of the worst ratio), up to
        ``landmark_gate_rounds`` rounds, solving again after each; landmarks the reviewer
        restored are never left out."""
        threshold_p = float(self.config.landmark_chi2_probability)
        back = self._readmit(sol.poses, threshold_p, lm_decided)
        if back:
            log.info("landmarks fitting again at the new optimum put back: %s", sorted(back))
            self._residual_rejected -= back
            self._apply_landmarks(lm_decided)
            sol = self._solve_loops(decisions)
        if self.config.landmark_calibrate_noise and self.factors.landmarks:
            per_obs, _, _ = self._landmark_cost(self._solved()[0])
            scale = max(self._noise_scale * residual_scale(per_obs), 1.0)
            if abs(scale - self._noise_scale) > 0.1 * self._noise_scale:
                log.info("landmark observation noise calibrated: std x %.2f", scale)
                self._noise_scale = scale
                self._apply_landmarks(lm_decided)
                sol = self._solve_loops(decisions)
        for _ in range(max(int(self.config.landmark_gate_rounds), 0)):
            _, cost, count = self._landmark_cost(self._solved()[0])
            dof = np.maximum(2 * count - 2, 1)
            ratio = np.where(count >= 2, cost / chi2.ppf(threshold_p, dof), 0.0)
            for lm, d in lm_decided.items():
                if d is Decision.ACCEPTED:
                    ratio[lm] = 0.0
            worst = float(ratio.max()) if ratio.size else 0.0
            if worst <= 1.0:
                break
            out = np.flatnonzero((ratio > 1.0) & (ratio >= 0.5 * worst))
            log.info("landmarks failing their chi-square test left out: %s", out.tolist())
            self._residual_rejected.update(int(i) for i in out)
            self._apply_landmarks(lm_decided)
            sol = self._solve_loops(decisions)
        return sol

    def landmark_pull(self, landmarks: Iterable[int]) -> dict[int, float]:
        """How much each of ``landmarks`` (indices in the last solve) pulls the trajectory: the
        RMS shift (m) of the poses when it alone is left out, from the last solution, with the
        same loops. The solver's state is unchanged afterwards."""
        base_values, base_graph = self._solved()
        mask0, scale = self.factors.landmark_mask.copy(), self.factors.noise_scale
        poses0 = self.factors.arrays(base_values, self.graph.landmark_xy)[0]
        # the loops in the last solve: the factors of the last graph past the base ones
        extra = [base_graph.at(n) for n in range(self.factors.base.size(), base_graph.size())]
        out: dict[int, float] = {}
        try:
            for lm in landmarks:
                lm = int(lm)
                if not mask0[lm]:
                    continue
                mask = mask0.copy()
                mask[lm] = False
                self.factors.set_landmarks(mask, scale)
                g = gtsam.NonlinearFactorGraph()
                g.push_back(self.factors.base)
                for f in extra:
                    if all(self._has_key(k) for k in f.keys()):
                        g.add(f)
                values, _ = _optimize_lm(g, self.factors.reseed(base_values), self.config)
                poses = self.factors.arrays(values, self.graph.landmark_xy)[0]
                out[lm] = float(np.sqrt(np.mean(np.sum((poses[:, :2] - poses0[:, :2]) ** 2, axis=1))))
        finally:
            self.factors.set_landmarks(mask0, scale)
        return out

    def _has_key(self, key: int) -> bool:
        """Whether ``key`` is a variable of the current factor set (a pose, or a landmark in)."""
        sym = gtsam.Symbol(key)
        if chr(sym.chr()) == "l":
            return bool(self.factors.observed[int(sym.index())])
        return True

    def _readmit(self, poses: np.ndarray, threshold_p: float, lm_decided: Mapping[int, Decision]) -> set[int]:
        """The landmarks left out by an earlier post-solve test that pass it at ``poses``: the
        chi-square of their observations (bearing–range, as in the solve) at the weighted mean
        of their world positions, at the current noise scale — never below the optimum's, so
        what comes back passes in the solve too."""
        out: set[int] = set()
        cand = [lm for lm in self._residual_rejected if lm not in lm_decided]
        if not cand:
            return out
        g = self.graph
        lm_of = np.asarray(g.obs_landmark, dtype=np.int64)
        world = _observed_world(g, poses)
        var = 0.5 * np.trace(np.asarray(g.obs_cov, dtype=float), axis1=1, axis2=2) * self._noise_scale**2
        for lm in cand:
            idx = np.flatnonzero(lm_of == lm)
            if idx.size < 2:
                continue
            w = 1.0 / var[idx]
            xy = np.array(g.landmark_xy, dtype=float, copy=True)
            xy[lm] = (w[:, None] * world[idx]).sum(0) / w.sum()
            chi = float(np.nansum(self.factors.landmark_chi2_at(poses, xy, idx)))
            if chi <= chi2.ppf(threshold_p, 2 * idx.size - 2):
                out.add(int(lm))
        return out

    def _with_landmarks(self, sol: Solution, lm_decided: Mapping[int, Decision], time_s: float) -> Solution:
        from dataclasses import replace

        reason = self._landmark_reason.copy()
        status = np.where(self.factors.landmark_mask, KEPT, REJECTED).astype(object)
        _, cost, count = self._landmark_cost(self._solved()[0])
        cost = np.where(count > 0, cost, np.nan)
        # a landmark left out is drawn where its observations put it on the solved poses
        out = ~self.factors.landmark_mask
        lm_xy = np.array(sol.landmark_xy, dtype=float, copy=True)
        if out.any() and len(self.graph.obs_pose):
            world = _observed_world(self.graph, sol.poses)
            lm = np.asarray(self.graph.obs_landmark, dtype=np.int64)
            n = np.bincount(lm, minlength=len(lm_xy))
            for d in range(2):
                s = np.bincount(lm, weights=world[:, d], minlength=len(lm_xy))
                lm_xy[:, d] = np.where(out & (n > 0), s / np.maximum(n, 1), lm_xy[:, d])
        sol = replace(
            sol,
            landmark_xy=lm_xy,
            landmark_status=status,
            landmark_reason=reason,
            landmark_cost=cost,
            landmark_noise_scale=float(self._noise_scale),
            landmark_stem=landmark_groups(self.graph, sol.loop_weight, self.factors.links),
            time_s=time_s,
        )
        self.last_solution = sol
        return sol

    # ----------------------------------------------------------------------------------------
    def _solve_loops(self, decisions: Mapping[int, Decision] | None = None) -> Solution:
        """One optimization under the loop ``decisions`` with the current landmark set."""
        t0 = time.perf_counter()
        decided = self._decided(decisions or {})
        self._optimum = None
        n = len(self.graph.loops)
        accepted = [c for c in range(n) if decided.get(c) is Decision.ACCEPTED]
        undecided = [c for c in range(n) if c not in decided]
        iterations = 0
        if self._values is not None:
            initial = self._values
        elif self.config.global_init == "sequential":
            initial, iterations = self._sequential_values(accepted)
        elif self.config.global_init == "frontend":
            initial = self._frontend_values()
        else:
            raise ConfigError(
                f"backend.global_init: unknown value {self.config.global_init!r}; "
                "use 'frontend' or 'sequential'"
            )
        weights = np.zeros(n)
        weights[accepted] = 1.0
        kept: list[int]
        values = None
        if self.config.robust == "none" or not undecided:
            kept = list(undecided)
        elif (
            self._kept is not None
            and self._values is not None
            and set(undecided) <= self._prev_undecided
        ):
            # warm path: keep the previous classes, check them afterwards
            kept = [c for c in undecided if self._kept[c]]
            graph = self.factors.with_loops(accepted + kept)
            values, iterations = _optimize_lm(graph, initial, self.config)
            if not self._classes_hold(values, undecided, set(kept)):
                log.info("warm start: a kept loop no longer fits, re-running the robust classifier")
                kept, initial, it = self._classify(accepted, undecided, values)
                iterations += it
                values = None
        else:
            kept, initial, iterations = self._classify(accepted, undecided, initial)
        if values is None:
            graph = self.factors.with_loops(accepted + kept)
            if self._is_optimum(initial) and len(kept) == len(undecided):
                values = initial  # the nothing-to-reject check's LM converged on this graph
            else:
                values, it = _optimize_lm(graph, initial, self.config)
                iterations += it
            if self.config.robust != "none":
                kept, values, graph, it = self._settle(accepted, undecided, kept, values, graph)
                iterations += it
        weights[kept] = 1.0
        kept_mask = np.zeros(n, dtype=bool)
        kept_mask[kept] = True
        self._kept = kept_mask
        self._prev_undecided = set(undecided)
        self._values = values
        self._last_graph = graph
        self._marginals = None
        poses, lm = self.factors.arrays(values, self.graph.landmark_xy)
        loop_res, odom_res = self.factors.residuals(values)
        init_vals = self._frontend_values()
        sol = Solution(
            kind="global",
            poses=poses,
            landmark_xy=lm,
            loop_weight=weights,
            loop_status=_statuses(weights, decided),
            loop_residual=loop_res,
            odom_residual=odom_res,
            initial_error=float(graph.error(init_vals)),
            final_error=float(graph.error(values)),
            iterations=iterations,
            time_s=time.perf_counter() - t0,
        )
        self.last_solution = sol
        return sol

    def _frontend_values(self) -> gtsam.Values:
        """The front-end's poses and landmarks on the current variables, built once until
        they change (the start of a cold solve and the reference of its initial error; GTSAM's
        optimizers copy their initial values, nothing here changes them)."""
        if self._initial_values is None:
            self._initial_values = self.factors.values(self.graph.initial, self.graph.landmark_xy)
        return self._initial_values

    def _is_optimum(self, values: gtsam.Values) -> bool:
        """Whether ``values`` are where this solve's nothing-to-reject check converged."""
        return values is self._optimum

    def add_loop(self, loop: LoopCandidate) -> None:
        """Add a loop candidate (one the reviewer found): a later ``solve`` takes it as any
        other, under its decision. Warm values and the classes of the others are kept."""
        from dataclasses import replace

        if loop.id in self._index:
            raise SolverError(f"loop closure id {loop.id} is already in the graph")
        if not (0 <= loop.i < self.graph.n_poses and 0 <= loop.j < self.graph.n_poses and loop.i != loop.j):
            raise SolverError(f"loop closure {loop.i}-{loop.j}: keyframes out of range 0..{self.graph.n_poses - 1}")
        self.graph = replace(self.graph, loops=tuple(self.graph.loops) + (loop,))
        self.factors.graph = self.graph
        self.factors.loops.append(_between(loop.i, loop.j, loop.rel_pose, loop.cov))
        self.factors.loop_ties.append([])
        self._index[loop.id] = len(self.graph.loops) - 1
        if self._kept is not None:
            self._kept = np.append(self._kept, False)

    def set_landmark_links(self, links: Mapping[tuple[int, int], Decision]) -> None:
        """The reviewer's word on pairs of landmarks, ``{(a, b): decision}``: accepted merges
        them (one stem: a zero-offset ``BetweenFactorPoint2`` of ``loop_tie_sigma_m`` between
        their positions, in every later solve while both are in it), rejected splits them (the
        loop ties that would join their stems are left out, and ``Solution.landmark_stem``
        keeps them apart); pairs not given are the loops' business again."""
        n = len(self.graph.landmark_xy)
        for a, b in links:
            if not (0 <= int(a) < n and 0 <= int(b) < n) or int(a) == int(b):
                raise SolverError(f"landmark link {a}-{b}: needs two different landmarks in 0..{n - 1}")
        self.factors.set_links({(int(a), int(b)): Decision(d) for (a, b), d in links.items()})

    def set_odometry_overrides(self, overrides: Mapping[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Odometry edges the reviewer rejected, ``{edge index: (rel, cov)}``: each replaces
        the front-end's edge in later solves (e.g. a constant-velocity prediction with a wide
        covariance); edges not given are the front-end's again."""
        n = len(self.graph.odom_rel)
        for e in overrides:
            if not 0 <= int(e) < n:
                raise SolverError(f"odometry edge {e} out of range 0..{n - 1}")
        if self.factors.override_odometry(overrides):
            self._initial_values = None
            self._kept = None  # loops dropped against the old edge get their chance again

    def marginal_covariance(self, index: int) -> np.ndarray:
        """``(3, 3)`` marginal covariance of pose ``index`` (x, y, yaw; GTSAM's tangent
        convention: translation in the pose's own frame) at the last solution."""
        values, graph = self._solved()
        if not 0 <= index < self.graph.n_poses:
            raise SolverError(f"pose index {index} out of range 0..{self.graph.n_poses - 1}")
        marginals = self._marginals
        if marginals is None:
            try:
                marginals = self._marginals = _run(lambda: gtsam.Marginals(graph, values), values.size())
            except RuntimeError as exc:
                raise SolverError(f"marginal covariances failed: {exc}") from exc
        cov = _run(lambda: marginals.marginalCovariance(X(int(index))), values.size())
        return np.asarray(cov, dtype=float)

    def _solved(self) -> tuple[gtsam.Values, gtsam.NonlinearFactorGraph]:
        """The last solve's values and graph (solving first when there was none)."""
        if self._values is None or self._last_graph is None:
            self.solve()
        if self._values is None or self._last_graph is None:
            raise SolverError("the global solve left no solution")
        return self._values, self._last_graph

    # ----------------------------------------------------------------------------------------
    def _decided(self, decisions: Mapping[int, Decision]) -> dict[int, Decision]:
        out: dict[int, Decision] = {}
        for loop_id, d in decisions.items():
            if loop_id not in self._index:
                raise SolverError(f"decision for unknown loop closure id {loop_id}")
            d = Decision(d)
            if d is not Decision.UNDECIDED:
                out[self._index[loop_id]] = d
        return out

    def _settle(
        self,
        accepted: list[int],
        undecided: list[int],
        kept: list[int],
        values: gtsam.Values,
        graph: gtsam.NonlinearFactorGraph,
    ) -> tuple[list[int], gtsam.Values, gtsam.NonlinearFactorGraph, int]:
        """Check the classifier's verdict once at the optimum it leads to: kept loops beyond
        the chi-square threshold are dropped and the rest optimized again. (Taking dropped loops
        back when they fit is done only by the DCS verdict on many candidates,
        :meth:`_take_back`: with few loops and optimistic odometry covariances it walks towards
        a worse set.)"""
        thr = self._loop_threshold()
        bad = {c for c in kept if 2.0 * self.factors.loops[c].error(values) > thr}
        if not bad:
            return kept, values, graph, 0
        kept = [c for c in kept if c not in bad]
        graph = self.factors.with_loops(accepted + kept)
        values, it = _optimize_lm(graph, values, self.config)
        return kept, values, graph, it

    def _classes_hold(self, values: gtsam.Values, undecided: list[int], kept: set[int]) -> bool:
        """The previous verdict still holds when every kept loop is within the chi-square
        threshold at the new optimum — the same test the cold path ends with."""
        thr = self._loop_threshold()
        return all(
            2.0 * self.factors.loops[c].error(values) <= thr for c in undecided if c in kept
        )

    def _loop_threshold(self) -> float:
        """The bound of a kept loop's squared whitened residual: the chi-square quantile
        ``gnc_inlier_probability``, or the DCS classifier's (see :meth:`_classify_dcs`)."""
        if self.config.robust == "dcs" and self._bound is not None:
            return self._bound
        return self._threshold

    def _classify(self, accepted: list[int], undecided: list[int], initial: gtsam.Values) -> tuple[list[int], gtsam.Values, int]:
        """Robust classification of the undecided loops: returns (kept, values, iterations)."""
        if self.config.robust == "pcm":
            consistent = pcm_consistent_set(
                self.graph, undecided, self._reference_poses(accepted, initial), self.config
            )
            return sorted(consistent), initial, 0
        if self.config.robust == "dcs":
            if len(undecided) >= int(self.config.robust_sequential_min_loops) and not self.factors.landmarks:
                return self._classify_sequential(accepted, undecided, initial)
            return self._classify_dcs(accepted, undecided, initial)
        iterations = 0
        if self.config.gnc_seed_pcm and len(undecided) > 1:
            # seed GNC with PCM's consistent set: start at its optimum and leave out the loops
            # that are hopeless there, so that GNC's continuation starts at a small scale
            seed = sorted(
                pcm_consistent_set(
                    self.graph, undecided, self._reference_poses(accepted, initial), self.config
                )
            )
            initial, it = _optimize_lm(
                self.factors.with_loops(accepted + seed), initial, self.config
            )
            iterations += it
            if seed and all(
                2.0 * self.factors.loops[c].error(initial) <= self._threshold for c in seed
            ):
                # PCM's set passes the chi-square test jointly at its own optimum: that is the
                # verdict. (GNC from here, with its loose inner LM, can end far from this
                # optimum and then fail every loop's test.)
                return seed, initial, iterations
            limit = self._threshold * float(self.config.gnc_seed_margin)
            undecided = [
                c for c in undecided if 2.0 * self.factors.loops[c].error(initial) <= limit
            ]
        graph = self.factors.with_loops(
            accepted, untied=undecided, base=self.factors.frozen_base(initial)
        )
        n_base = self.factors.base.size()
        known = list(range(n_base + len(accepted) + len(self.factors.ties_of(accepted)) + len(self.factors.merge_ties())))
        # the inner LM runs once per step of GNC's continuation: a loose tolerance suffices
        # there, the LM polish on the kept set converges fully afterwards
        inner = _lm_params(self.config)
        inner.setMaxIterations(int(self.config.gnc_inner_iterations))
        inner.setRelativeErrorTol(1e-4)
        params = gtsam.GncLMParams(inner)
        loss = {"gm": gtsam.GncLossType.GM, "tls": gtsam.GncLossType.TLS}.get(self.config.gnc_loss)
        if loss is None:
            raise ConfigError(
                f"backend.gnc_loss: unknown value {self.config.gnc_loss!r}; use 'gm' or 'tls'"
            )
        params.setLossType(loss)
        params.setKnownInliers(known)
        values = _optimize_gnc(graph, initial, params, float(self.config.gnc_inlier_probability))
        # GM's weights are soft (a loop at the threshold keeps only a quarter of its weight),
        # so the verdict is the chi-square test at the robust estimate, not weight > 0.5
        kept = [
            c for c in undecided if 2.0 * self.factors.loops[c].error(values) <= self._threshold
        ]
        return kept, values, iterations

    def _loop_residuals2(self, loops: list[int], values: gtsam.Values) -> np.ndarray:
        """Squared whitened residuals of ``loops`` at ``values``."""
        return np.array([2.0 * self.factors.loops[c].error(values) for c in loops], dtype=float)

    def _variance_factor(self, loops: list[int], values: gtsam.Values, size: tuple[int, int] | None = None) -> float:
        """The loops' noise scale at the optimum ``values`` of a solve with ``loops``: the
        median squared whitened residual of ``loops`` over chi-square's median (3 dof), divided
        by the mean redundancy of the solve (its measurement dimensions minus its variable
        dimensions, over its measurement dimensions), capped at 1. Residuals at an optimum are
        smaller than the noise by about the redundancy (the optimum absorbs the rest): without
        that factor a graph with correct information is tightened (the generated Manhattan
        world: 0.31 without, 1.16 with; its loops' noise is right) and ~1.7 % of its true loops
        dropped. The median keeps it robust to the wrong loops that a loose first test lets
        in. Near 1 when the covariances are right, below when they are too loose (GTSAM's w100
        and w10000, identities: about 0.002). ``size``: (odometry edges, poses) of a partial
        graph (all of it by default; the tree observations count only then)."""
        f = self.factors
        if not loops:
            return 1.0
        if size is None:
            n_odom, n_poses = len(f.odom), self.graph.n_poses
            obs_dims = 2 * len(f.landmarks)
            lm_dims = 2 * int(f.observed.sum())
        else:
            (n_odom, n_poses), obs_dims, lm_dims = size, 0, 0
        dims = 3 * (len(loops) + int(n_odom) + 1) + obs_dims  # the prior's too
        dof = dims - 3 * int(n_poses) - lm_dims
        if dof <= 0:
            return 1.0
        r2 = self._loop_residuals2(list(loops), values)
        return min(1.0, float(np.median(r2)) / float(chi2.median(3)) * dims / dof)

    def _all_fit(
        self, accepted: list[int], undecided: list[int], initial: gtsam.Values
    ) -> tuple[bool, gtsam.Values | None, int, float, np.ndarray | None]:
        """Nothing to reject? One LM with every undecided loop in (a bounded number of
        iterations: a graph with outliers converges slowly, and its wrong loops are far beyond
        their bound anyway); the answer is yes when every loop's squared residual is within the
        family-wise chi-square bound (``robust_family_probability`` over all undecided loops,
        Šidák) and no odometry edge is beyond the same bound over the edges (a wrong loop that
        breaks one Huber odometry step fits otherwise). Returns (fits, values or None,
        iterations, the loop bound, the loops' squared residuals)."""
        n = len(undecided)
        p = float(self.config.robust_family_probability)
        params = _lm_params(self.config)
        params.setMaxIterations(int(self.config.robust_fit_iterations))
        try:
            values, it = _optimize_lm(
                self.factors.with_loops(accepted + undecided), initial, self.config, params
            )
        except SolverError:
            return False, None, 0, 0.0, None
        # converged within the bounded iterations: the optimum of the graph with every loop,
        # which the solve of a verdict keeping them all need not polish again
        self._optimum = values if it < int(self.config.robust_fit_iterations) else None
        loop_bound = float(chi2.ppf(p ** (1.0 / max(n, 1)), 3))
        r2 = self._loop_residuals2(undecided, values)
        # not yet converged is no reason to reject: the LM on the kept set continues from here
        # and _settle checks the optimum
        fits = float(r2.max()) <= loop_bound
        if fits and self.factors.odom:
            _, odom = self.factors.residuals(values)
            odom_bound = float(chi2.ppf(p ** (1.0 / len(odom)), 3))
            fits = float(np.max(odom) ** 2) <= odom_bound
        return fits, values, it, loop_bound, r2

    def _dcs_solve(
        self, accepted: list[int], undecided: list[int], initial: gtsam.Values, phi: float
    ) -> tuple[gtsam.Values, int]:
        """LM with the undecided loops under dynamic covariance scaling (Agarwal et al. 2013:
        a loop of squared residual ``r2 > phi`` is scaled by ``(2 phi / (phi + r2))^2``); the
        accepted loops and their ties stay Gaussian."""
        graph = _with_dcs(self.factors.with_loops(accepted), [self.factors.loops[c] for c in undecided], phi)
        return _optimize_lm(graph, initial, self.config)

    def _classify_dcs(self, accepted: list[int], undecided: list[int], initial: gtsam.Values) -> tuple[list[int], gtsam.Values, int]:
        """DCS classification (see ``BackendConfig.robust``): returns (kept, values, iterations).

        1. Nothing to reject (:meth:`_all_fit`): every loop is kept, at the cost of one LM.
        2. Otherwise one LM under DCS with ``phi`` = the chi-square threshold from ``initial``
           (odometry and accepted loops: the spanning tree start), and the verdict by the
           chi-square test at its optimum. (Scaled from the start when the residuals of step 1
           already give a scale below ``robust_scale_trigger``.) With at least ``robust_scale_min_loops``
           candidates, the loops' noise scale is estimated from the kept loops
           (:meth:`_variance_factor`: capped at 1, covariances are only ever tightened, for
           graphs with nominal information such as w10000's identities); when it is below
           ``robust_scale_trigger`` the DCS solve and the test are repeated at the scaled
           threshold, up to ``robust_scale_rounds`` times, until it settles (changes by less
           than ``SCALE_SETTLED``).
        3. The kept set is optimized from the DCS estimate and from ``initial``; the lower
           optimum is returned — with at least ``robust_scale_min_loops`` candidates after the
           dropped loops that fit there are taken back (:meth:`_take_back`).

        The bound of the verdict (the family-wise one after step 1 or 3) is kept for the checks
        that follow it (:meth:`_settle`, and the warm start's :meth:`_classes_hold`)."""
        iterations = 0
        scale = 1.0
        enough = len(undecided) >= int(self.config.robust_scale_min_loops)
        trigger = float(self.config.robust_scale_trigger)
        if self.config.robust_fast_path:
            fits, values, iterations, bound, r2 = self._all_fit(accepted, undecided, initial)
            if fits and values is not None:
                self._bound = bound
                return list(undecided), values, iterations
            if enough and r2 is not None:
                # a first scale from the residuals with every loop in (an upper bound: the
                # wrong loops inflate them), so that the first DCS solve is near the right phi
                est = min(1.0, float(np.median(r2)) / float(chi2.median(3)))
                scale = est if est < trigger else 1.0
        phi_factor = float(self.config.dcs_phi_factor)
        thr = self._threshold * scale
        values, it = self._dcs_solve(accepted, undecided, initial, phi_factor * thr)
        iterations += it
        r2 = self._loop_residuals2(undecided, values)
        kept_mask = r2 <= thr
        if enough:
            for _ in range(int(self.config.robust_scale_rounds)):
                if kept_mask.sum() < int(self.config.robust_scale_min_loops):
                    break
                kept_now = [c for c, k in zip(undecided, kept_mask, strict=True) if k]
                new = self._variance_factor(accepted + kept_now, values)
                new = new if new < trigger else 1.0  # consistent with its information
                log.debug("DCS: %d kept at noise scale %.4g, estimate %.4g", len(kept_now), scale, new)
                if SCALE_SETTLED * scale <= new < scale / trigger:
                    break  # settled
                scale = new
                thr = self._threshold * scale
                values, it = self._dcs_solve(accepted, undecided, values, phi_factor * thr)
                iterations += it
                r2 = self._loop_residuals2(undecided, values)
                kept_mask = r2 <= thr
        self._bound = self._threshold * scale
        kept = [c for c, k in zip(undecided, kept_mask, strict=True) if k]
        # the kept set's optimum from the DCS estimate and from the start, the lower one: DCS
        # under many wrong loops can end in a bent local minimum that LM from there keeps
        graph = self.factors.with_loops(accepted + kept)
        best = None
        for start in (values, initial):
            try:
                v, it = _optimize_lm(graph, start, self.config)
            except SolverError:
                continue
            iterations += it
            err = float(graph.error(v))
            if best is None or err < best[0]:
                best = (err, v)
        values = values if best is None else best[1]
        if enough:
            kept, values, it = self._take_back(accepted, undecided, kept, values, scale)
            iterations += it
        return kept, values, iterations

    def _classify_sequential(self, accepted: list[int], undecided: list[int], initial: gtsam.Values) -> tuple[list[int], gtsam.Values, int]:
        """DCS classification in time order, for graphs with many candidates (at least
        ``robust_sequential_min_loops``; pose graphs without tree observations): returns (kept,
        values, iterations).

        Random wrong loops join random pairs of poses; with thousands of them in one linear
        system its elimination fills in to dense blocks of thousands of poses (on w10000 with
        10 % false loops a single LM iteration with every loop in takes more than ten minutes).
        So the poses come in chunks of ``robust_sequential_chunk``, each from the optimized
        previous one by its odometry, with the accepted loops and the candidates that close at
        them (their later end in the chunk). The chunk's candidates go in under DCS (``phi`` =
        ``dcs_phi_factor`` x the threshold at the current noise scale), at most
        ``robust_sequential_iterations`` of LM on the graph so far, and the chi-square test at
        that estimate keeps them (Gaussian from then on) or leaves them out for good: only the
        current chunk's wrong loops are ever in a solve. The noise scale is the variance factor
        of the kept graph (:meth:`_variance_factor`, applied below ``robust_scale_trigger``):
        the first chunk with ``robust_scale_min_loops`` kept loops is classified again at it,
        up to ``robust_scale_rounds`` times until it settles, and it is updated after every
        chunk. Finally the kept set is optimized fully and the dropped loops that fit there
        are taken back (:meth:`_take_back`).

        With ``robust_fast_path``, when the loops dropped in the chunks that hold the first
        ``robust_sequential_probe`` of the candidates are all within the family-wise bound
        (``robust_family_probability`` over all candidates, at the noise scale), the direct path's
        nothing-to-reject check (:meth:`_all_fit`) is tried once on the whole graph: a clean
        graph then costs one LM (wrong loops spread over the flight show in those chunks)."""
        g, f, cfg = self.graph, self.factors, self.config
        chunk = max(int(cfg.robust_sequential_chunk), 1)
        trigger = float(cfg.robust_scale_trigger)
        odom_by_to = {int(j): e for e, j in enumerate(g.odom_to)}
        acc_by: dict[int, list[int]] = {}
        cand_by: dict[int, list[int]] = {}
        for c in accepted:
            acc_by.setdefault(max(g.loops[c].i, g.loops[c].j) // chunk, []).append(c)
        for c in undecided:
            cand_by.setdefault(max(g.loops[c].i, g.loops[c].j) // chunk, []).append(c)
        params = _lm_params(cfg)
        params.setMaxIterations(int(cfg.robust_sequential_iterations))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(f.prior)
        values = gtsam.Values()
        odom_in: list[int] = []
        kept: list[int] = []
        scale, settled = 1.0, False
        iterations = 0
        seen: list[int] = []
        probe = bool(cfg.robust_fast_path)
        probe_share = float(cfg.robust_sequential_probe)
        for b, start in enumerate(range(0, g.n_poses, chunk)):
            n_poses = min(start + chunk, g.n_poses)
            odom_in += _extend_chain(g, f, graph, values, initial, range(start, n_poses), odom_by_to)
            for c in acc_by.get(b, []):
                graph.add(f.loops[c])
            cand = cand_by.get(b, [])
            ok, v, scale, settled, it = self._classify_chunk(
                (accepted, kept), cand, graph, values, params, scale, settled, (len(odom_in), n_poses)
            )
            iterations += it
            values = v
            kept += ok
            for c in ok:
                graph.add(f.loops[c])
            seen.extend(cand)
            if probe and len(seen) >= probe_share * len(undecided):
                probe = False
                v_all, it = self._probe_clean(accepted, undecided, (seen, kept), values, initial, scale)
                iterations += it
                if v_all is not None:
                    return list(undecided), v_all, iterations
            if settled and ok:
                new = self._variance_factor(accepted + kept, values, (len(odom_in), n_poses))
                scale = new if new < trigger else 1.0
        values, it = _optimize_lm(graph, values, cfg)
        iterations += it
        kept, values, it = self._take_back(accepted, undecided, kept, values, scale)
        return kept, values, iterations + it

    def _probe_clean(
        self,
        accepted: list[int],
        undecided: list[int],
        so_far: tuple[list[int], list[int]],
        values: gtsam.Values,
        initial: gtsam.Values,
        scale: float,
    ) -> tuple[gtsam.Values | None, int]:
        """The fast path of :meth:`_classify_sequential`: when no loop dropped so far (of
        ``so_far``: the candidates seen, those kept) is beyond the family-wise bound at
        ``values``, perhaps nothing is to drop — the direct path's one-LM check
        (:meth:`_all_fit`, cheap on a clean graph: no fill-in). Returns its values when every
        loop fits (None otherwise) and its iterations."""
        seen, kept = so_far
        kept_set = set(kept)
        dropped = [c for c in seen if c not in kept_set]
        family = float(chi2.ppf(float(self.config.robust_family_probability) ** (1.0 / len(undecided)), 3))
        if float(self._loop_residuals2(dropped, values).max(initial=0.0)) > family * scale:
            return None, 0
        fits, v_all, it, bound, _ = self._all_fit(accepted, undecided, initial)
        if fits and v_all is not None:
            self._bound = bound
            return v_all, it
        return None, it

    def _classify_chunk(
        self,
        loops: tuple[list[int], list[int]],
        cand: list[int],
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        params: gtsam.LevenbergMarquardtParams,
        scale: float,
        settled: bool,
        size: tuple[int, int],
    ) -> tuple[list[int], gtsam.Values, float, bool, int]:
        """One chunk of :meth:`_classify_sequential`: its candidates ``cand`` under DCS on
        ``graph`` (with ``loops``: the accepted ones and those kept so far) from ``values``,
        kept when within the chi-square threshold at the noise ``scale``; until the scale has
        ``settled``, classified again at the kept graph's variance factor (``size``: its
        odometry edges and poses). Returns (kept candidates, values, scale, settled,
        iterations)."""
        cfg = self.config
        accepted, kept = loops
        trigger, iterations = float(cfg.robust_scale_trigger), 0
        for _ in range(int(cfg.robust_scale_rounds) + 1):
            thr = self._threshold * scale
            trial = _with_dcs(graph, [self.factors.loops[c] for c in cand], float(cfg.dcs_phi_factor) * thr)
            v, it = _optimize_lm(trial, values, cfg, params)
            iterations += it
            ok = [c for c, r in zip(cand, self._loop_residuals2(cand, v), strict=True) if r <= thr]
            if settled or len(kept) + len(ok) < int(cfg.robust_scale_min_loops):
                break
            new = self._variance_factor(accepted + kept + ok, v, size)
            new = new if new < trigger else 1.0
            if SCALE_SETTLED * scale <= new < scale / trigger:
                settled = True
                break
            scale = new
        return ok, v, scale, settled, iterations

    def _take_back(
        self, accepted: list[int], undecided: list[int], kept: list[int], values: gtsam.Values, scale: float
    ) -> tuple[list[int], gtsam.Values, int]:
        """The last step of a DCS verdict on many candidates: the dropped loops whose squared
        residual at the kept set's optimum ``values`` is within the family-wise bound
        (``robust_family_probability`` over all candidates, Šidák, at the noise ``scale``) are
        taken back and the set optimized again — the per-loop test at the 99 % quantile drops
        about 1 % of the true loops by design, a wrong loop is orders of magnitude beyond
        (w10000: the largest true loop's residual 0.056, the smallest wrong one's 2.1). That
        bound is then the verdict's (:meth:`_settle`, :meth:`_classes_hold`). Returns (kept,
        values, iterations)."""
        p = float(self.config.robust_family_probability)
        self._bound = float(chi2.ppf(p ** (1.0 / max(len(undecided), 1)), 3)) * scale
        kept_set = set(kept)
        dropped = [c for c in undecided if c not in kept_set]
        r2 = self._loop_residuals2(dropped, values)
        back = [c for c, r in zip(dropped, r2, strict=True) if r <= self._bound]
        if not back:
            return sorted(kept), values, 0
        log.info("DCS: %d dropped loops fit at the kept set's optimum, taken back", len(back))
        kept = sorted(kept_set | set(back))
        values, it = _optimize_lm(self.factors.with_loops(accepted + kept), values, self.config)
        return kept, values, it

    def _sequential_values(self, accepted: list[int]) -> tuple[gtsam.Values, int]:
        """An initial estimate built in time order (see ``BackendConfig.global_init``): each
        new pose from the optimized previous one and its odometry, each new landmark from its
        first observation, a few LM iterations on the graph so far after each chunk — the
        batch counterpart of an incremental smoother's estimate, at a fraction of its cost."""
        g, f = self.graph, self.factors
        odom_by_to = {int(j): e for e, j in enumerate(g.odom_to)}
        by_pose: dict[int, list[int]] = {}
        for m, n in enumerate(f.landmark_obs):
            by_pose.setdefault(int(g.obs_pose[n]), []).append(m)
        loops_by_j: dict[int, list[int]] = {}
        for c in accepted:
            loops_by_j.setdefault(g.loops[c].j, []).append(c)
        params = _lm_params(self.config)
        params.setMaxIterations(int(self.config.sequential_iterations))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(f.prior)
        values = gtsam.Values()
        iterations = 0
        tied: set[tuple[int, int]] = set()
        chunk = max(int(self.config.sequential_chunk), 1)
        for start in range(0, g.n_poses, chunk):
            for k in range(start, min(start + chunk, g.n_poses)):
                e = odom_by_to.get(k)
                if k == 0:
                    pose = _pose(g.initial[0])
                elif e is not None:
                    pose = values.atPose2(X(int(g.odom_from[e]))).compose(_pose(g.odom_rel[e]))
                    graph.add(f.odom[e])
                else:  # no odometry into k: keep the initial relative placement
                    rel = _pose(g.initial[k - 1]).between(_pose(g.initial[k]))
                    pose = values.atPose2(X(k - 1)).compose(rel)
                values.insert(X(k), pose)
                for m in by_pose.get(k, []):
                    n = f.landmark_obs[m]
                    key = L(int(g.obs_landmark[n]))
                    if not values.exists(key):
                        xy = g.obs_xy[n]
                        values.insert(
                            key, pose.transformFrom(np.array([float(xy[0]), float(xy[1])]))
                        )
                    graph.add(f.landmarks[m])
                for c in loops_by_j.get(k, []):
                    graph.add(f.loops[c])
                    for t in f.loop_ties[c]:
                        if t not in tied and all(values.exists(L(m)) for m in t):
                            graph.add(f.tie_factors[t])
                            tied.add(t)
            try:
                values, it = _optimize_lm(graph, values, self.config, params)
            except SolverError as exc:
                raise SolverError(
                    f"sequential initialisation failed near pose {start}: {exc}"
                ) from exc
            iterations += it
        return values, iterations

    def _reference_poses(self, accepted: list[int], initial: gtsam.Values) -> np.ndarray:
        """Poses from odometry, landmarks and accepted loops only — PCM's reference."""
        values, _ = _optimize_lm(self.factors.with_loops(accepted), initial, self.config)
        return self.factors.arrays(values, self.graph.landmark_xy)[0]
