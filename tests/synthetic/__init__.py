"""Synthetic worlds, flights and logs for the tests and benchmarks, in one place.

| module | builds | used by |
| --- | --- | --- |
| ``maps`` | a forest flight as stage values (trees, scans, graph, solution) | maps tests |
| ``logs`` | small logs in every container (bag, db3, ROS 2 MCAP, MCAP, ROS 1 MCAP) | reader tests, ``bench/bench_read.py`` |
| ``carmen`` | small CARMEN text logs | CARMEN reader and front-end tests |
| ``frontend`` | a laser + IMU + height flight with truth (``laser_imu_flight``) | front-end tests |
| ``graphs`` | pose graphs along a corridor of stems (``corridor_graph``) | landmark screening |
| ``scans`` | laser worlds as point sets (``room_walls``) | scan matching, scan loops |

The back-end's graph generator ships in the package (:mod:`mapreview.backend.synthetic`, used
by ``bench/``); the full world model and flight simulator is :mod:`mapreview.sim`.
"""
