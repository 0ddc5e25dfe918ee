"""mapreview.backend — GraphSLAM back-end (paper §IV-C).

``build_graph(frontend, config) -> PoseGraph`` builds pure data (nodes, odometry, tree
landmarks, verified loop candidates with evidence); :mod:`mapreview.backend.solver` optimizes it
with GTSAM (fixed-lag window, global with robust loops and review decisions);
:mod:`mapreview.backend.g2o` reads and writes g2o files.
"""

from mapreview.backend.graph import build_graph
from mapreview.backend.loops import detect_loops

__all__ = ["build_graph", "detect_loops"]
