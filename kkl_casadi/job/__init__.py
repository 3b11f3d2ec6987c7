"""The main job and the command line: :func:`run` (train → evaluate → report),
:func:`evaluate`, :func:`export_run` (a run's observer for use without torch),
:func:`estimate` (a run's observers on recorded measurements) and ``kkl-casadi``
(:mod:`.cli`).

The names are imported on first use, so that ``kkl-casadi --help`` loads no torch."""

import importlib

_LAZY = {"evaluate": "pipeline", "run": "pipeline", "export_run": "export",
         "estimate": "estimate"}

__all__ = ["estimate", "evaluate", "export_run", "run"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
