"""Synthetic worlds, flights and logs for the tests and benchmarks, in one place.

| module | builds | used by |
| --- | --- | --- |
| ``maps`` | a forest flight as stage values (trees, scans, graph, solution) | maps tests |
| ``logs`` | small logs in every container (bag, db3, ROS 2 MCAP, MCAP, ROS 1 MCAP) | reader tests, ``bench/bench_read.py`` |
| ``carmen`` | small CARMEN text logs | CARMEN reader and front-end tests |
| ``frontend`` | a laser + IMU + height flight with truth (``laser_imu_flight``) | front-end tests |
| ``graphs`` | front-end outputs of a known loop through a known forest (``synthetic_flight``), large pose graphs (``synthetic_pose_graph``), false loops, a corridor of stems (``corridor_graph``) | back-end, review and landmark tests, ``bench/bench_backend.py`` |
| ``scans`` | laser worlds as point sets (``room_walls``) | scan matching, scan loops |

Nothing here ships in the package. The benchmarks import it as ``tests.synthetic`` (they run as
``python -m bench.NAME`` from the repository's root). The full world model and flight simulator
of ``mapreview simulate`` is :mod:`mapreview.sim`.
"""
