"""Re-optimization after one review decision vs a cold solve, on the sample forest log.

Runs the pipeline (cached), then for single decisions on the most suspicious closure (accept or
reject it, then the opposite, then reset) measures

* warm: ``ReviewSession.decide`` → solution ready (SQLite commit + warm-started GTSAM solve),
* cold: a fresh ``GlobalSolver`` solving the same decisions from the initial estimate,

and prints the ratio. Target: warm well under a second. Writes bench/results/bench_review.json.

    .venv/bin/python -m bench.bench_review [LOG]
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mapreview.backend.solver import GlobalSolver
from mapreview.config import Config
from mapreview.pipeline import run
from mapreview.review.session import ReviewSession
from mapreview.review.store import ReviewStore
from mapreview.types import Decision, LoopStatus

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    log = Path(argv[1]) if len(argv) > 1 else ROOT / "sample_logs" / "forest_loop.mcap"
    if not log.exists():
        print(f"{log}: no such log; make it with `mapreview simulate --out {log}`", file=sys.stderr)
        return 1
    config = Config()
    result = run([log], config, cache_dir=ROOT / "bench" / "results" / ".cache")
    graph = result.graph
    print(
        f"{log.name}: {graph.n_poses} poses, {graph.landmark_xy.shape[0]} landmarks, {len(graph.loops)} loop candidates"
    )
    if not graph.loops:
        print("no loop closures to review", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        store = ReviewStore(Path(tmp) / "review.sqlite")
        solver = GlobalSolver(graph, config.backend)
        session = ReviewSession(graph, solver, store, background=True)
        assert session.wait_idle(600)
        order = session.suspicion()
        status = {lp.id: session.solution.loop_status[k] for k, lp in enumerate(session.loops)}
        # The most suspicious closure: decide it one way, the other way, then reset it.
        first = order[0].loop_id
        if status[first] == LoopStatus.DROPPED:
            steps = [("accept most suspicious (dropped)", first, Decision.ACCEPTED), ("then reject it", first, Decision.REJECTED)]
        else:
            steps = [("reject most suspicious (kept)", first, Decision.REJECTED), ("then accept it", first, Decision.ACCEPTED)]
        steps.append(("then reset it", first, Decision.UNDECIDED))
        rows = []
        for label, loop_id, decision in steps:
            t0 = time.perf_counter()
            session.decide(loop_id, decision)
            t_ack = time.perf_counter() - t0
            assert session.wait_idle(600)
            t_warm = time.perf_counter() - t0
            decisions = session.decisions
            t1 = time.perf_counter()
            cold = GlobalSolver(graph, config.backend).solve(decisions)
            t_cold = time.perf_counter() - t1
            diff = float(np.max(np.hypot(*(cold.poses[:, :2] - session.solution.poses[:, :2]).T)))
            rows.append(
                {
                    "step": label,
                    "loop": loop_id,
                    "ack_s": t_ack,
                    "warm_s": t_warm,
                    "cold_s": t_cold,
                    "speedup": t_cold / t_warm,
                    "warm_vs_cold_max_m": diff,
                }
            )
            print(
                f"{label:32s} loop #{loop_id:<4d} saved {t_ack * 1e3:6.1f} ms  warm {t_warm:6.3f} s  cold {t_cold:6.3f} s  "
                f"cold/warm {t_cold / t_warm:5.1f}x  |warm-cold| {diff:.3f} m"
            )
        session.close()
        store.close()
    out = ROOT / "bench" / "results" / "bench_review.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"log": str(log), "poses": graph.n_poses, "loops": len(graph.loops), "steps": rows},
            indent=2,
        )
    )
    worst = max(r["warm_s"] for r in rows)
    print(
        f"worst warm re-optimization {worst:.3f} s (target < 1 s): {'OK' if worst < 1.0 else 'ABOVE TARGET'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
