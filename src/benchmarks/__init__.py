"""The benchmark's suites (``src/bench.py`` is their command line): each prints ratios against a
reference measured in the same run."""
