"""The output contract of ``mapreview process LOG --out DIR`` (README, "Output contract"): the
files every run writes, checked by the pipeline and CARMEN tests."""

CONTRACT = [
    "trajectory_frontend.tum",
    "trajectory_window.tum",
    "trajectory_global.tum",
    "trees.csv",
    "loop_closures.csv",
    "map.ply",
    "map.pgm",
    "map.yaml",
    "graph.g2o",
    "report.json",
    "config.yaml",
]
