"""The main job and the command line: :func:`run` (train → evaluate → report) and
``kkl-casadi`` (:mod:`.cli`)."""

from .pipeline import evaluate, run

__all__ = ["evaluate", "run"]
