"""mapreview.sim — forest and indoor flight simulator recording real-format logs with ground
truth (paper §III and §V-A). Entry point: :func:`simulate`."""

from mapreview.sim.report import SimResult
from mapreview.sim.simulate import simulate

__all__ = ["SimResult", "simulate"]
