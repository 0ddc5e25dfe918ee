"""The review app on the sample log, without a browser: a repeated decision is a no-op, Next ▶
goes to undecided loops only, and five clients stepping and deciding at once break nothing.
Real WebSocket clients are connected, so every scene and GUI update is sent to them."""

from __future__ import annotations

import logging
import threading

from webtools import Browsers, until

from mapreview.types import Decision


def _clear(app) -> None:
    s = app.session
    for lp in s.loops:
        s.decide(lp.id, Decision.UNDECIDED)
    assert s.wait_idle(300)


def test_repeated_decision_is_a_noop(app):
    s = app.session
    _clear(app)
    loop_id = s.loops[0].id
    app.decide(loop_id, Decision.REJECTED)
    assert s.wait_idle(300)
    n_events, version, solution = len(s.history()), s.decision_version, s.solution
    assert "Saved: loop #" in app.ui.saved.content
    app.decide(loop_id, Decision.REJECTED)  # the same again
    assert len(s.history()) == n_events and s.decision_version == version
    assert s.up_to_date and s.solution is solution  # no re-optimization
    assert "already **rejected**" in app.ui.saved.content
    # a repeated decision with a comment is a note worth keeping; a different one is saved
    app.decide(loop_id, Decision.REJECTED, comment="trees do not line up")
    assert len(s.history()) == n_events + 1
    app.decide(loop_id, Decision.ACCEPTED)
    assert len(s.history()) == n_events + 2 and s.decision(loop_id) is Decision.ACCEPTED
    assert s.wait_idle(300)
    until(lambda: "Re-optimized in" in app.ui.saved.content)  # the listener draws after the solve
    saved = app.ui.saved.content
    assert f"Saved: loop #{loop_id} → **accepted**" in saved and f"(event {s.history()[-1].seq})" in saved


def test_next_skips_decided_loops_and_deciding_moves_on(app):
    s = app.session
    _clear(app)
    order = list(app._suspicion_order)
    decided = set(order[1:4])
    for lid in decided:
        s.decide(lid, Decision.REJECTED)
    assert s.wait_idle(300)
    app.select_loop(None)
    seen = []
    for _ in range(2 * len(order)):
        app.step_selection(1)
        seen.append(app.selected)
    assert not decided & set(seen)
    assert set(seen) == set(order) - decided  # and every undecided one comes round
    for _ in range(len(order)):
        app.step_selection(-1)
        assert app.selected not in decided
    # Accept moves the selection to the next undecided loop
    app.select_loop(order[0])
    assert app.decide_selected(Decision.ACCEPTED) == order[0]
    assert app.selected != order[0] and s.decision(app.selected) is Decision.UNDECIDED
    # Reset keeps it (the reviewer wants to look again)
    here = app.selected
    app.decide_selected(Decision.UNDECIDED)
    assert app.selected == here
    assert s.wait_idle(300)
    _clear(app)


def test_five_clients_next_and_decide_at_once(app, caplog):
    s = app.session
    _clear(app)
    errors: list[BaseException] = []
    caplog.set_level(logging.ERROR)
    with Browsers(app, 5) as browsers:
        clients = list(app.server.get_clients().values())
        start = threading.Barrier(len(clients))

        def reviewer(k: int, client) -> None:
            try:
                start.wait(60)
                for r in range(12):
                    app.step_selection(1 if (r + k) % 3 else -1, client=client)
                    if r % 4 == k % 4:
                        app.decide_selected([Decision.ACCEPTED, Decision.REJECTED][(r + k) % 2], client=client)
                    app.show_time(r * 37 + k)
            except BaseException as exc:  # surfaced below
                errors.append(exc)

        threads = [threading.Thread(target=reviewer, args=(k, c)) for k, c in enumerate(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=600)
        assert s.wait_idle(300)
        got = list(browsers.received)
    assert not errors, errors
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]
    assert all(n > 0 for n in got)
    assert s.store.check() == []
    # the panel is consistent with the session after the storm
    assert app.selected is None or app.selected in app._suspicion_order
    _clear(app)
