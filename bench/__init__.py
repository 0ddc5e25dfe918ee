"""The benchmarks: run each from the repository's root as ``python -m bench.NAME`` (``make bench``
runs them all); they import the test generators as ``tests.synthetic``."""
