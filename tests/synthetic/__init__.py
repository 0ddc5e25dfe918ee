"""Synthetic worlds, flights and logs for the tests and benchmarks, in one place.

``maps``: a forest flight as stage values (maps tests); ``logs``: small logs in every container
(reader tests, ``bench/bench_read.py``); ``frontend``: a laser + IMU flight (front-end tests).
The back-end's graph generator ships in the package (:mod:`mapreview.backend.synthetic`, used by
``bench/``), the full simulator is :mod:`mapreview.sim`.
"""
