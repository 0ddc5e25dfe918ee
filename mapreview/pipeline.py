"""Chain the stages — read → front-end → graph → window → global → maps — with caching.

Every stage's result is cached on disk under a key made of the log's digest and the digests of
the config sections that stage (and the stages before it) read, so that a second run of the same
log is near-instant and a re-run with other back-end settings reuses the front-end.
Progress goes to a callback ``(stage, fraction)``; the CLI shows it as a bar, the web app in
the page.

This module is the orchestration: :func:`process` (``mapreview process``), :func:`export_review`
(``mapreview export``: the reviewer's decisions replayed, then the maps), and what the web app's
re-solve and export call (:func:`solutions_with`, :func:`write_outputs`, :func:`trust_report`).
It imports the stages; no stage imports it.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import logging
import os
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mapreview import atomicio
from mapreview.backend import build_graph
from mapreview.backend.graph import with_loops
from mapreview.backend.landmarks import FALLBACK, REJECTED
from mapreview.backend.scanloops import research_scan_loops, scan_loops_wanted
from mapreview.backend.solver import GlobalSolver, frontend_solution, solve_window
from mapreview.config import BackendConfig, Config
from mapreview.errors import ExportError
from mapreview.frontend import run_frontend
from mapreview.jsonable import jsonable
from mapreview.lazy import lazy_module
from mapreview.logs import open_flight
from mapreview.maps import MapLayers, build_layers, export_maps
from mapreview.maps.export import loop_rows_from_graph, writable_dir
from mapreview.maps.project import scan_points_body
from mapreview.maps.trust import TrustVerdict, assess, pull_candidates, warning_record
from mapreview.memory import return_large_frees, trim
from mapreview.review.session import ReviewSession, suspicion
from mapreview.review.store import ReviewStore
from mapreview.types import Flight, FrontEnd, PoseGraph, Solution

if TYPE_CHECKING:
    import tqdm
else:
    tqdm = lazy_module("tqdm")

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]

#: stage name → the config sections whose values change its result (cumulative)
STAGES: dict[str, tuple[str, ...]] = {
    "read": ("logs",),
    "frontend": ("logs", "frontend"),
    "graph": ("logs", "frontend", "backend"),
    "window": ("logs", "frontend", "backend"),
    "global": ("logs", "frontend", "backend", "maps"),  # the never-worse rule reads the maps
    "maps": ("logs", "frontend", "backend", "maps"),
}
CACHE_VERSION = "1"


@functools.cache
def code_digest() -> str:
    """Digest of the package's own source, so that a cache never outlives the code that made
    it (an upgrade, or a fix during development, recomputes)."""
    h = hashlib.blake2b(digest_size=6)
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@dataclass
class PipelineResult:
    """Everything the pipeline produced for one flight.

    ``solutions`` maps "frontend", "window" and "global" to their :class:`Solution`;
    ``solver`` is the :class:`~mapreview.backend.solver.GlobalSolver` that re-optimizes after
    review decisions: a fresh one, whether or not the global stage came from the cache, so that
    a review re-solves to the same bits either way (it warm-starts from its own solves).
    """

    paths: tuple[Path, ...]
    config: Config
    flight: Flight
    frontend: FrontEnd
    graph: PoseGraph
    solutions: dict[str, Solution]
    solver: GlobalSolver
    timings_s: dict[str, float] = field(default_factory=dict)
    cached: dict[str, bool] = field(default_factory=dict)
    log_digest: str = ""

    #: the never-worse rule on the pipeline's global solution (:func:`trusted_global`)
    trust: dict[str, Any] = field(default_factory=dict)

    cache: StageCache | None = field(default=None, repr=False)
    _layers: dict[str, tuple[Solution, Any]] = field(default_factory=dict, repr=False)
    _saved: dict[str, frozenset[str]] = field(default_factory=dict, repr=False)
    _report: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def report(self) -> dict[str, Any]:
        """The ``report.json`` content of the pipeline's own solutions (computed once)."""
        if self._report is None:
            self._report = build_report(self)
        return self._report

    def layers(self, solutions: dict[str, Solution] | None = None) -> dict[str, Any]:
        """:class:`~mapreview.maps.MapLayers` per trajectory, computed once per solution."""
        out = {}
        for kind, sol in (solutions or self.solutions).items():
            # one entry per kind: a new reviewed solution replaces the previous one's maps
            held = self._layers.get(kind)
            mine = self.solutions.get(kind)
            if (held is None or held[0] is not sol) and mine is not None and mine is not sol and same_map(mine, sol):
                # e.g. a review with no decision yet: the pipeline's own maps are those
                self._layers[kind] = (sol, self.layers({kind: mine})[kind])
                held = self._layers[kind]
            if held is None or held[0] is not sol:
                # the maps of the pipeline's own solutions are cached like a stage
                cache = self.cache if mine is sol else None
                own = cache is not None
                layers = cache.load(f"maps-{kind}") if cache is not None else None
                if layers is None:
                    layers = build_layers(self.flight, self.frontend, self.graph, sol, self.config.maps, trajectory=kind)
                    if cache is not None:
                        cache.save(f"maps-{kind}", layers)
                else:
                    layers.attach(self.flight, self.frontend, sol.poses)
                if own:
                    self._saved[kind] = layers.computed
                self._layers[kind] = (sol, layers)
            out[kind] = self._layers[kind][1]
        return out

    def save_layers(self) -> None:
        """Cache again the maps of the pipeline's own solutions that gained a product (the
        cleaned cloud, the grid) since they were cached, so a warm run does not redo it."""
        if self.cache is None:
            return
        for kind, (sol, layers) in self._layers.items():
            if self.solutions.get(kind) is sol and self._saved.get(kind) != layers.computed:
                self.cache.save(f"maps-{kind}", layers)
                self._saved[kind] = layers.computed


def same_map(a: Solution, b: Solution) -> bool:
    """Whether two solutions give the same maps: the same poses, landmarks and loop weights
    (all that :func:`~mapreview.maps.build_layers` reads of a solution)."""
    return all(
        np.array_equal(np.asarray(getattr(a, f), float), np.asarray(getattr(b, f), float))
        for f in ("poses", "landmark_xy", "loop_weight")
    )


@dataclass
class ProcessResult:
    """What ``mapreview process`` wrote."""

    out_dir: Path
    files: list[Path]
    report: dict[str, Any]

    def summary(self) -> str:
        r = self.report
        lines = [f"wrote {len(self.files)} files to {self.out_dir}"]
        if r.get("scan_choice"):
            lines.append(f"  laser: {r['scan_choice']['reason']}")
        c = r.get("counts", {})
        lines.append(
            f"  keyframes {c.get('keyframes')}, tree landmarks {c.get('landmarks')}, loop candidates "
            f"{c.get('loop_candidates')} (kept {c.get('loops_kept')})"
        )
        for w in r.get("warnings", []):
            lines.append(f"  WARNING: {w['message']}; {w['action']}")
        t = r.get("timings_s", {})
        lines.append("  timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in t.items()))
        for name, truth in r.get("truth", {}).items():
            m = truth.get("trajectory", {})
            if m:
                line = f"  {name:9s} vs truth: ATE {m['ate_rmse_m']:.3f} m"
                if m.get("rpe_per_10m") is not None:  # None on a path shorter than 10 m
                    line += f", drift {100 * m['rpe_per_10m']:.2f}% of distance"
                if truth.get("tree_rmse_m") is not None:
                    line += f", trees RMSE {truth['tree_rmse_m']:.3f} m"
                lines.append(line)
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# digests and the on-disk cache


def log_digest(paths: Sequence[Path]) -> str:
    """Content digest of the log files: size + first and last MiB of each file (whole file when
    small), so that it is cheap for large logs and changes when a file is rewritten."""
    h = hashlib.blake2b(digest_size=12)
    for path in sorted(_expand(paths)):
        size = path.stat().st_size
        h.update(f"{path.name}:{size}".encode())
        with open(path, "rb") as f:
            h.update(f.read(1 << 20))
            if size > 2 << 20:
                f.seek(-(1 << 20), os.SEEK_END)
                h.update(f.read())
    return h.hexdigest()


def _expand(paths: Sequence[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.is_file()))
        elif p.exists():
            out.append(p)
    return out


def default_cache_dir() -> Path:
    base = os.environ.get("MAPREVIEW_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "mapreview"
    )
    return Path(base)


class StageCache:
    """Pickled stage results under ``root/<log digest>/<stage>-<config digest>.pkl``.

    Unpickling can run code: the cache folder (``DIR/.cache`` of ``--out DIR``) must be as
    trusted as the program itself (README, Security).

    A damaged or foreign cache entry is ignored (and recomputed), never an error. With
    ``enabled`` false nothing is read, but fresh results are still saved for the next run."""

    def __init__(self, root: Path, log_key: str, config: Config, enabled: bool = True) -> None:
        self.dir = Path(root) / log_key
        self.config = config
        self.enabled = enabled

    def _path(self, stage: str) -> Path:
        sections = STAGES[stage.split("-")[0]]  # "maps-global" keys like "maps"
        return self.dir / f"{stage}-{CACHE_VERSION}-{code_digest()}-{self.config.digest(*sections)}.pkl"

    def load(self, stage: str) -> Any | None:
        if not self.enabled:
            return None
        path = self._path(stage)
        try:
            with open(path, "rb") as f:
                return pickle.load(f)
        except FileNotFoundError:
            return None
        except Exception as exc:  # a damaged cache must never stop a review
            log.warning("ignoring damaged cache entry %s (%s)", path, exc)
            return None

    def save(self, stage: str, value: Any) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            path = self._path(stage)
            tmp = path.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("cannot write cache %s (%s); continuing without it", self.dir, exc)


# --------------------------------------------------------------------------------------------
# the pipeline


def run(
    paths: str | Path | Sequence[str | Path],
    config: Config | None = None,
    *,
    progress: Progress | None = None,
    use_cache: bool = True,
    cache_dir: Path | None = None,
) -> PipelineResult:
    """Read the log and run every stage; each stage's result comes from the cache when the log
    and the settings it depends on are unchanged."""
    config = config or Config()
    return_large_frees()  # the stages' large arrays back to the system when freed
    path_list = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    report = progress or (lambda stage, fraction: None)

    report("read", 0.0)
    key = log_digest(path_list) if _expand(path_list) else "missing"
    cache = StageCache(cache_dir or default_cache_dir(), key, config, enabled=use_cache)
    timings: dict[str, float] = {}
    cached: dict[str, bool] = {}

    def stage(name: str, compute: Callable[[], Any]) -> Any:
        report(name, 0.0)
        t0 = time.perf_counter()
        value = cache.load(name)
        cached[name] = value is not None
        if value is None:
            value = compute()
            cache.save(name, value)
        trim()  # what the stage freed goes back before the next one's peak
        timings[name] = time.perf_counter() - t0
        report(name, 1.0)
        log.info("%s: %.2f s%s", name, timings[name], " (cached)" if cached[name] else "")
        return value

    flight = stage("read", lambda: open_flight(path_list, config.logs))
    frontend = stage("frontend", lambda: run_frontend(flight, config.frontend))
    graph = stage("graph", lambda: loop_graph(flight, frontend, config))
    window = stage("window", lambda: solve_window(graph, config.backend))
    solver = GlobalSolver(graph, solver_config(frontend, config))
    fe_solution = frontend_solution(graph)
    fresh: dict[str, tuple[Solution, Any]] = {}
    global_, trust = stage(
        "global", lambda: trusted_global(flight, frontend, graph, solver, config, fe_solution, fresh)
    )
    if not cached["global"]:
        # the review's re-solves start from a fresh solver whether or not the global stage came
        # from the cache: one warm from the solves above would end a re-solve ~1e-6 m elsewhere
        solver = GlobalSolver(graph, solver_config(frontend, config))
    if trust.get("fallback"):
        solver.landmarks_off = True  # the review goes on from the fall-back's landmark set
    for kind, (_sol, layers) in fresh.items():
        cache.save(f"maps-{kind}", layers)
    result = PipelineResult(
        paths=tuple(path_list),
        config=config,
        flight=flight,
        frontend=frontend,
        graph=graph,
        solutions={"frontend": fe_solution, "window": window, "global": global_},
        solver=solver,
        timings_s=timings,
        cached=cached,
        log_digest=key,
        trust=trust,
        cache=cache,
    )
    result._layers.update({k: v for k, v in fresh.items() if result.solutions[k] is v[0]})
    result._saved.update({k: v[1].computed for k, v in fresh.items()})
    for w in trust.get("warnings", []):
        log.warning("%s; %s", w["message"], w["action"])
    return result


def loop_scans(flight: Flight, frontend: FrontEnd, config: Config) -> list[np.ndarray] | None:
    """The keyframes' valid scan points ``(N, 2)`` in the body frame, for the scan-verified
    loops (``backend.scan_loops``), or None when they are not searched."""
    if not scan_loops_wanted(frontend, config.backend, config.frontend.min_trees_for_features):
        return None
    pts, valid = scan_points_body(flight, frontend)
    return [p[v] for p, v in zip(pts, valid, strict=True)]


def loop_graph(flight: Flight, frontend: FrontEnd, config: Config) -> PoseGraph:
    """The pose graph with its loop candidates; with scan-verified loops, in
    ``backend.scan_loop_rounds`` rounds: each solves the graph (``solver_config``) and searches
    again on the solution's poses (:func:`mapreview.backend.scanloops.research_scan_loops`)."""
    scans = loop_scans(flight, frontend, config)
    graph = build_graph(frontend, config.backend, scans=scans)
    if scans is None:
        return graph
    for _ in range(1, config.backend.scan_loop_rounds):
        poses = GlobalSolver(graph, solver_config(frontend, config)).solve().poses
        more = research_scan_loops(frontend, scans, config.backend, poses, graph.loops)
        log.info("scan loops: %d more on the global solution's poses", len(more))
        if not more:
            break
        graph = with_loops(graph, graph.loops + more)
    return graph


def solver_config(frontend: FrontEnd, config: Config) -> BackendConfig:
    """The back-end settings of the global solver: ``backend.scan_loop_robust`` replaces
    ``backend.robust`` when scan-verified loops are searched on this front-end."""
    b = config.backend
    if b.scan_loop_robust == "same" or not scan_loops_wanted(frontend, b, config.frontend.min_trees_for_features):
        return b
    return replace(b, robust=b.scan_loop_robust)


def trusted_global(
    flight: Flight, frontend: FrontEnd, graph: PoseGraph, solver: GlobalSolver, config: Config, fe_solution: Solution,
    layers_out: dict[str, tuple[Solution, MapLayers]] | None = None,
) -> tuple[Solution, dict[str, Any]]:
    """The global solution that is never silently worse than the front-end
    (:mod:`mapreview.maps.trust`): solve, compare the maps; when the global map is worse (and
    ``backend.trust_fallback``), solve again without the landmarks (``solver.landmarks_off``),
    and when that is still worse take the front-end poses. Returns ``(solution, trust)``,
    ``trust`` holding the verdicts, the fall-back taken ("landmarks", "frontend" or None) and
    the ``warnings`` with their evidence. The maps built on the way go into ``layers_out``
    (kind → (solution, layers))."""
    layers_out = {} if layers_out is None else layers_out

    def layers_of(kind: str, sol: Solution) -> MapLayers:
        layers = build_layers(flight, frontend, graph, sol, config.maps, trajectory=kind)
        trim()
        return layers

    fe_layers = layers_of("frontend", fe_solution)
    layers_out["frontend"] = (fe_solution, fe_layers)
    sol = solver.solve()
    layers = layers_of("global", sol)
    verdict = assess(fe_layers.quality, layers.quality, trajectory="global")
    trust: dict[str, Any] = {"rule": "maps.trust", "verdicts": [_verdict_dict(verdict, "global")], "fallback": None, "warnings": []}
    if verdict.worse:
        pull = solver.landmark_pull(pull_candidates(sol))
        first = sol  # the evidence is of the solution that was worse
        if not config.backend.trust_fallback:
            action = "kept it (backend.trust_fallback is off): review the landmarks and loops named, or export the front-end trajectory"
        else:
            solver.landmarks_off = True
            sol = solver.solve()
            layers = layers_of("global", sol)
            again = assess(fe_layers.quality, layers.quality, trajectory="global")
            trust["verdicts"].append(_verdict_dict(again, "global without landmarks"))
            if not again.worse:
                trust["fallback"] = "landmarks"
                action = "fell back to the global solution without tree landmarks"
            else:
                n_lm = len(graph.landmark_xy)
                sol = replace(
                    fe_solution,
                    kind="global",
                    landmark_status=np.full(n_lm, REJECTED, dtype=object),
                    landmark_reason=np.full(n_lm, FALLBACK, dtype=object),
                    landmark_cost=np.full(n_lm, np.nan),
                )
                layers = layers_of("global", sol)
                trust["fallback"] = "frontend"
                action = "fell back to the front-end trajectory (also worse without landmarks)"
        trust["warnings"].append(
            warning_record(verdict, graph, first, action=action, pull=pull)
        )
    layers_out["global"] = (sol, layers)
    return sol, trust


def _verdict_dict(verdict: TrustVerdict, label: str) -> dict[str, Any]:
    return {"solution": label, "worse_than_frontend": verdict.worse, "figures": verdict.figures}


# --------------------------------------------------------------------------------------------
# the report and the output contract


def loop_rows(graph: PoseGraph, solution: Solution, decisions: dict[int, Any] | None = None) -> list[dict[str, Any]]:
    """One row per loop candidate: the columns of ``loop_closures.csv`` then the reviewer's
    decision, the solver's residual and the disagreement with odometry."""
    decisions = decisions or {}
    rows = loop_rows_from_graph(graph, solution)
    for c, (row, loop) in enumerate(zip(rows, graph.loops, strict=True)):
        decision = decisions.get(loop.id)
        row["decision"] = str(getattr(decision, "value", decision or "undecided"))
        row["residual"] = float(solution.loop_residual[c]) if c < len(solution.loop_residual) else float("nan")
        row["odom_disagreement_m"] = float(np.hypot(*loop.odom_disagreement[:2]))
    return rows


def build_report(
    result: PipelineResult,
    solution: Solution | None = None,
    layers: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Counts, timings, optimizer figures, map quality of every trajectory side by side, the
    validation report, and errors against ground truth when the log carries it."""
    flight, fe, graph = result.flight, result.frontend, result.graph
    sols = solutions_with(result, solution)
    final = sols["global"]
    layers = layers if layers is not None else result.layers(sols)
    report: dict[str, Any] = {
        "logs": [str(p.resolve()) for p in result.paths],
        "log_digest": result.log_digest,
        "duration_s": flight.duration_s,
        "distance_m": path_length(final),
        "counts": {
            "scans": len(flight.scan),
            "keyframes": len(fe),
            "landmarks": int(graph.landmark_xy.shape[0]),
            "observations": int(graph.obs_pose.shape[0]),
            "loop_candidates": len(graph.loops),
            "loops_kept": int(sum(str(getattr(s, "value", s)) in ("accepted", "undecided-kept") for s in final.loop_status)),
            # loops verified by scan matching (backend.scan_loops): no tree matched
            "scan_loop_candidates": sum(1 for lp in graph.loops if len(lp.matches) == 0 and not lp.injected),
            "scan_loops_kept": int(sum(
                str(getattr(s, "value", s)) in ("accepted", "undecided-kept")
                for lp, s in zip(graph.loops, final.loop_status, strict=True) if len(lp.matches) == 0 and not lp.injected
            )),
            "matchers": {str(k): int(v) for k, v in zip(*np.unique(fe.matcher.astype(str), return_counts=True), strict=True)},
        },
        "scan_choice": None if flight.scan_choice is None else {
            "topic": flight.scan_choice.topic, "rule": flight.scan_choice.rule,
            "reason": flight.scan_choice.reason, "candidates": list(flight.scan_choice.candidates),
        },
        "timings_s": dict(result.timings_s),
        "cached": dict(result.cached),
        "optimizer": {
            name: {"initial_error": sol.initial_error, "final_error": sol.final_error, "iterations": sol.iterations, "time_s": sol.time_s}
            for name, sol in sols.items()
        },
        "quality": {name: layers[name].quality for name in sols},
        "validation": {
            "ok": flight.report.ok,
            "skipped_messages": flight.report.skipped_messages,
            "issues": [
                {"severity": i.severity.value, "stream": i.stream, "kind": i.kind, "message": i.message, "count": i.count}
                for i in flight.report.issues
            ],
        },
    }
    if any(layers[name].truth for name in sols):
        report["truth"] = {name: layers[name].truth for name in sols}
    report["counts"].update(landmark_counts(final))
    report["suspicion"] = loop_suspicion(graph, final)
    report.update(trust_report(result, solution, layers))
    return jsonable(report)


def path_length(solution: Solution) -> float:
    """Planar length (m) of a solution's trajectory."""
    xy = np.asarray(solution.poses, float).reshape(-1, 3)[:, :2]
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def loop_suspicion(graph: PoseGraph, solution: Solution, *, top: int = 20) -> list[dict[str, Any]]:
    """The ``top`` most suspicious loop closures, most suspicious first, as the review app
    orders them (:func:`mapreview.review.session.suspicion`): what a campaign's triage sorts by."""
    return [asdict(s) for s in suspicion(graph.loops, solution)[:top]]


def landmark_counts(solution: Solution) -> dict[str, Any]:
    """How many landmarks the solution keeps, and why the others are out."""
    status = np.asarray(solution.landmark_status, dtype=object)
    reason = np.asarray(solution.landmark_reason, dtype=object)
    if status.size == 0:
        return {}
    out = reason[status != "kept"]
    return {
        "landmarks_kept": int((status == "kept").sum()),
        "landmarks_rejected": {str(r): int((out == r).sum()) for r in sorted(set(out.tolist()))},
        "landmark_noise_scale": float(solution.landmark_noise_scale),
    }


def trust_report(result: PipelineResult, solution: Solution | None, layers: dict[str, Any]) -> dict[str, Any]:
    """``trust`` and ``warnings`` of ``report.json``: the pipeline's own (with its fall-back)
    for its global solution; for a reviewed ``solution`` the rule applied to the reviewed map."""
    if solution is None:
        trust = dict(result.trust)
        warnings = trust.pop("warnings", [])
        return {"trust": trust, "warnings": warnings}
    verdict = assess(layers["frontend"].quality, layers["global"].quality, trajectory="reviewed")
    warnings = []
    if verdict.worse:
        warnings.append(
            warning_record(
                verdict, result.graph, solution,
                action="the reviewer chose this solution; the front-end trajectory is exported beside it",
            )
        )
    trust = {"rule": "maps.trust", "verdicts": [_verdict_dict(verdict, "reviewed")], "fallback": None}
    return {"trust": trust, "warnings": warnings}


def solutions_with(result: PipelineResult, solution: Solution | None) -> dict[str, Solution]:
    """The pipeline's solutions, with ``solution`` (the global optimum under a review's
    decisions) in place of the unreviewed global one when given."""
    sols = dict(result.solutions)
    if solution is not None:
        sols["global"] = solution
    return sols


CONTRACT_FORMATS = ("ply", "pgm", "trees-csv", "tum", "g2o")


def write_outputs(
    result: PipelineResult,
    out_dir: str | Path,
    *,
    solution: Solution | None = None,
    decisions: dict[int, Any] | None = None,
    formats: Sequence[str] = CONTRACT_FORMATS,
) -> list[Path]:
    """Write the output contract of DESIGN.md into ``out_dir``. With ``solution`` (the reviewed
    state) every "global" product — ``trajectory_global.tum``, map, trees, loop list, graph,
    report — is that of the review. ``formats`` may add any of ``mapreview.maps.FORMATS``.

    Each file is written under a temporary name and renamed into place (symlinks at the final
    names are replaced, not written through); ``report.json`` is removed first and written
    last, so a folder holding ``report.json`` is a finished one (see :mod:`mapreview.atomicio`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomicio.unlink(out / "report.json")  # the completion marker goes first and comes back last
    atomicio.remove_leftovers(out)
    sols = solutions_with(result, solution)
    layers = result.layers(sols)
    trim()  # the map building's freed blocks, before the exports' clean-up and grid
    rows = loop_rows(result.graph, sols["global"], decisions)
    files = export_maps(
        out,
        flight=result.flight,
        frontend=result.frontend,
        graph=result.graph,
        solutions=sols,
        formats=formats,
        config=result.config.maps,
        loop_rows=rows,
        trajectory="global",
        layers=layers,
    )
    files.append(_write_loop_csv(out / "loop_closures.csv", rows))
    result.save_layers()
    atomicio.write_text(out / "config.yaml", result.config.dumps())
    files.append(out / "config.yaml")
    report = build_report(result, solution, layers)
    atomicio.write_text(out / "report.json", json.dumps(report, indent=2))
    files.append(out / "report.json")
    return files


LOOP_COLUMNS = ("id", "from_t", "to_t", "dx", "dy", "dyaw", "inliers", "rmse", "gnc_weight", "status")


def _write_loop_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    extra = [k for k in (rows[0] if rows else {}) if k not in LOOP_COLUMNS]
    with atomicio.atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*LOOP_COLUMNS, *extra])
        writer.writeheader()
        writer.writerows(rows)
    return path


def log_estimator(config: Config | None = None) -> Callable[[Path], FrontEnd]:
    """The project's front-end as an estimator of a recorded log (``open_flight`` then
    ``run_frontend``), handed to :func:`mapreview.sim.simulate` for
    ``controller_feedback="frontend"``. ``config``: the logs and front-end settings (defaults)."""
    config = config or Config()

    def estimate(path: Path) -> FrontEnd:
        return run_frontend(open_flight(path, config.logs), config.frontend)

    return estimate


def process(
    paths: str | Path | Sequence[str | Path],
    config: Config | None = None,
    *,
    out_dir: str | Path,
    progress: bool = False,
    use_cache: bool = True,
    formats: Sequence[str] = CONTRACT_FORMATS,
) -> ProcessResult:
    """``mapreview process``: run the pipeline and write the output contract (``formats`` may
    add any of ``mapreview.maps.FORMATS``, e.g. ``"html"`` for ``report.html``)."""
    config = (config or Config()).checked()
    out = writable_dir(out_dir)  # fail now, not after the whole pipeline has run
    bar = _ProgressBar() if progress else None
    result = run(paths, config, progress=bar, use_cache=use_cache, cache_dir=out / ".cache")
    if bar:
        bar("write", 0.0)
    t0 = time.perf_counter()
    files = write_outputs(result, out, formats=formats)
    result.timings_s["write"] = time.perf_counter() - t0
    if bar:
        bar.close()
    report = json.loads((out / "report.json").read_text())
    report["timings_s"] = dict(result.timings_s)
    atomicio.write_text(out / "report.json", json.dumps(report, indent=2))
    return ProcessResult(out_dir=out, files=files, report=report)


def export_review(
    review: str | Path,
    *,
    formats: Sequence[str] | str,
    out_dir: str | Path | None = None,
    trajectory: str = "reviewed",
) -> list[Path]:
    """``mapreview export``: the maps of a processed (and possibly reviewed) flight.

    ``review`` is the output folder of ``mapreview process``/``serve`` (it holds
    ``report.json``, ``config.yaml`` and the pipeline cache) or its ``review.sqlite``. The
    pipeline is re-run from its cache; the reviewer's stored decisions are replayed onto the
    global solve to give the ``"reviewed"`` trajectory (the global one when there is no review
    database). Writes into ``out_dir`` (default: the review's folder).
    """
    review = Path(review)
    folder = review.parent if review.suffix == ".sqlite" else review
    report_path = folder / "report.json"
    if not report_path.is_file():
        raise ExportError(
            f"{folder}: no report.json here — pass the output folder of `mapreview process` "
            "(or of the app's export) or the review.sqlite inside it"
        )
    try:
        logs = json.loads(report_path.read_text())["logs"]
    except (ValueError, KeyError) as exc:
        raise ExportError(f"{report_path}: not a mapreview report (no 'logs' entry) — re-run `mapreview process`") from exc
    config = Config.load(folder / "config.yaml") if (folder / "config.yaml").is_file() else Config()
    out = writable_dir(out_dir if out_dir is not None else folder)  # before the pipeline runs
    result = run([Path(p) for p in logs], config, cache_dir=folder / ".cache")
    solutions = dict(result.solutions)
    decisions: dict[int, Any] = {}
    db = review if review.suffix == ".sqlite" else Path(config.review.db_path or folder / "review.sqlite")
    if db.is_file():
        store = ReviewStore(db, log_names=[Path(p).name for p in logs])
        try:
            session = ReviewSession(result.graph, result.solver, store, solution=result.solutions["global"], background=False)
            decisions = dict(session.decisions)
            solutions["reviewed"] = session.solution or result.solutions["global"]
            session.close()
        finally:
            store.close()
    else:
        log.warning("%s: no review database; the reviewed trajectory is the global one", db)
        solutions["reviewed"] = result.solutions["global"]
    if trajectory not in solutions:
        raise ExportError(f"no {trajectory!r} trajectory; choose one of {', '.join(solutions)}")
    return export_maps(
        out,
        flight=result.flight, frontend=result.frontend, graph=result.graph, solutions=solutions,
        formats=formats, config=config, loop_rows=loop_rows(result.graph, solutions[trajectory], decisions),
        trajectory=trajectory,
    )


class _ProgressBar:
    """A tqdm bar over the stages, on stderr."""

    def __init__(self) -> None:
        self.names = [*STAGES, "write"]
        self.bar = tqdm.tqdm(total=len(self.names), unit="stage", leave=False)

    def __call__(self, stage: str, fraction: float) -> None:
        self.bar.set_description(stage)
        if fraction >= 1.0:
            self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
