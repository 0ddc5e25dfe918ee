"""mapreview — review the maps of GPS-denied forest flights in the browser.

Stages (see DESIGN.md): ``logs.open_flight`` → ``frontend.run_frontend`` →
``backend`` (graph, loops, solver) → ``maps`` → ``review`` / ``web``.
"""

__version__ = "0.1.0"
