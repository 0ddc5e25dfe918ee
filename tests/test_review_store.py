"""The review database: decisions, undo/redo, durability, concurrency, stamp matching."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from mapreview.errors import ReviewError
from mapreview.review.store import ReviewStore, match_decisions
from mapreview.types import Decision, LoopCandidate

ROOT = Path(__file__).resolve().parents[1]


def _loop(idx: int, si: int, sj: int) -> LoopCandidate:
    return LoopCandidate(
        id=idx, i=idx, j=idx + 10, stamp_i_ns=si, stamp_j_ns=sj, rel_pose=np.zeros(3), cov=np.eye(3),
        matches=np.zeros((0, 2), int), inliers=5, rmse_m=0.05, odom_disagreement=np.zeros(3),
    )


def test_decide_undo_redo_persist_across_reopen(tmp_path):
    path = tmp_path / "review.sqlite"
    a, b = (1_000, 9_000), (2_000, 8_000)
    with ReviewStore(path, log_names=["forest.mcap"]) as store:
        store.decide(a, "rejected", comment="trees do not line up")
        store.decide(b, Decision.ACCEPTED)
        store.decide(a, Decision.ACCEPTED)
        assert {k: v.decision for k, v in store.decisions().items()} == {a: Decision.ACCEPTED, b: Decision.ACCEPTED}
        undone = store.undo()
        assert undone.kind == "undo" and undone.key == a and undone.decision is Decision.REJECTED
        assert store.decisions()[a].decision is Decision.REJECTED
        assert store.decisions()[a].comment == ""
        assert store.undo().key == b
        assert b not in store.replay() or store.replay()[b] is Decision.UNDECIDED
        assert store.redo().key == b  # oldest undone first
        assert store.can_redo()
    # Reopen: history, decisions and the redo stack survive.
    with ReviewStore(path, log_names=["forest.mcap"]) as store:
        redone = store.redo()
        assert redone.key == a and redone.decision is Decision.ACCEPTED
        assert not store.can_redo()
        assert store.decisions()[a].decision is Decision.ACCEPTED
        assert store.decisions()[b].decision is Decision.ACCEPTED
        kinds = [e.kind for e in store.history()]
        assert kinds == ["decide", "decide", "decide", "undo", "undo", "redo", "redo"]
        assert store.history()[0].comment == "trees do not line up"
        assert store.meta()["logs"] == "forest.mcap"
        assert store.check() == []


def test_new_decision_clears_redo_stack(tmp_path):
    with ReviewStore(tmp_path / "r.sqlite") as store:
        store.decide((1, 2), "rejected")
        store.undo()
        assert store.can_redo()
        store.decide((3, 4), "accepted")
        assert not store.can_redo() and store.redo() is None
        assert store.undo().key == (3, 4)
        assert store.undo() is None  # (1, 2) was already undone; its redo was discarded
        assert store.check() == []


def test_not_a_database_is_a_clear_error(tmp_path):
    bad = tmp_path / "review.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ReviewError, match="review.sqlite"):
        ReviewStore(bad)


def test_match_decisions_by_stamps_within_tolerance():
    loops = [_loop(0, 1_000_000_000, 50_000_000_000), _loop(1, 2_000_000_000, 60_000_000_000), _loop(2, 2_030_000_000, 60_020_000_000)]
    stored = {
        (1_010_000_000, 49_990_000_000): Decision.REJECTED,  # a re-run: stamps moved by 10 ms
        (2_031_000_000, 60_021_000_000): Decision.ACCEPTED,  # nearest is loop 2, not loop 1
        (7_000_000_000, 70_000_000_000): Decision.ACCEPTED,  # no such closure in this run
        (2_000_000_000, 60_000_000_000): Decision.UNDECIDED,  # reset: no decision
    }
    matched, unmatched = match_decisions(stored, loops, tolerance_ns=50_000_000)
    assert matched == {0: Decision.REJECTED, 2: Decision.ACCEPTED}
    assert unmatched == [(7_000_000_000, 70_000_000_000)]
    matched, _ = match_decisions(stored, loops, tolerance_ns=500_000)
    assert matched == {}


_WRITER = textwrap.dedent(
    """
    import sys
    from mapreview.review.store import ReviewStore
    store = ReviewStore(sys.argv[1])
    writer, n = int(sys.argv[2]), int(sys.argv[3])
    for k in range(n):
        ev = store.decide((writer, k % 7), "rejected" if (writer + k) % 2 else "accepted", client=f"p{writer}")
        if k % 10 == 9:
            store.undo(client=f"p{writer}")
        print("ACK", ev.seq, flush=True)
    """
)


def test_sigkill_after_ack_loses_nothing(tmp_path):
    path = tmp_path / "review.sqlite"
    ReviewStore(path).close()
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), "1", "100000"], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    acked = []
    try:
        for line in proc.stdout:
            acked.append(int(line.split()[1]))
            if len(acked) == 40:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    with ReviewStore(path) as store:
        seqs = {e.seq for e in store.history()}
        assert set(acked) <= seqs
        assert store.check() == []


def test_ten_processes_and_ten_threads_leave_a_consistent_database(tmp_path):
    path = tmp_path / "review.sqlite"
    store = ReviewStore(path)
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(w), "100"], stdout=subprocess.DEVNULL, cwd=ROOT) for w in range(10)]
    errors: list[BaseException] = []

    def thread_writer(w: int) -> None:
        try:
            for k in range(100):
                store.decide((100 + w, k % 5), "accepted" if k % 3 else "rejected", client=f"t{w}")
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=thread_writer, args=(w,)) for w in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for p in procs:
        assert p.wait(timeout=120) == 0
    assert not errors
    history = store.history()
    decides = [e for e in history if e.kind == "decide"]
    undos = [e for e in history if e.kind == "undo"]
    assert len(decides) == 10 * 100 + 10 * 100
    assert len(undos) == 10 * 10
    assert len({e.seq for e in history}) == len(history)
    assert store.check() == []
    # Each thread's last word on each of its keys is what the table holds, unless a later
    # undo (the processes undo every tenth step, whoever made the newest decision) reverted it.
    table = store.decisions()
    for w in range(10):
        for key in range(5):
            last_event = [e for e in history if e.key == (100 + w, key)][-1]
            if last_event.kind == "decide":
                last = max(k for k in range(100) if k % 5 == key)
                assert table[(100 + w, key)].decision is (Decision.ACCEPTED if last % 3 else Decision.REJECTED)
            assert table[(100 + w, key)].decision is last_event.decision
    store.close()
