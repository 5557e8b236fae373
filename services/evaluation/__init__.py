"""Evaluation above the planner: the in-process closed loop (``closed_loop.py``) that
``bench/closed_loop.py`` and the tests run, the `pf planner` controller driving the MuJoCo world
with no network in between. Nothing in the services imports it."""
