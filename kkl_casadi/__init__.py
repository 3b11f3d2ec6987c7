"""kkl-casadi: contracting, locally optimal KKL observers from CasADi models.

The package follows the pipeline, one layer on the next (``docs/design.md`` §2 draws it):

1. :mod:`kkl_casadi.options` — the option tables of both stages and the variant table;
2. :mod:`kkl_casadi.casadi_to_torch` — :func:`to_torch` (CasADi → torch);
3. :mod:`kkl_casadi.systems` — :class:`SymbolicSystem` and the catalogue;
4. :mod:`kkl_casadi.evaluation` — the plant, the baselines, metrics, figures, report;
5. :mod:`kkl_casadi.riccati` — stage 1, :func:`train_info_inv` / :func:`load_info_inv` (``P̂⁻¹``);
6. :mod:`kkl_casadi.kkl` — stage 2, :func:`train_observer` / :func:`load_observer`;
7. :mod:`kkl_casadi.torch_to_casadi` — :func:`to_casadi` (torch → CasADi → C);
8. :mod:`kkl_casadi.job` — :func:`run`, :func:`evaluate`, :func:`export_run`,
   :func:`estimate` and the ``kkl-casadi`` command.

Shared pieces below them: :mod:`.errors` (every error a user can cause is a :class:`KKLError`),
:mod:`.integrate` (the one RK4), :mod:`.weights` (Q, R), :mod:`.storage` (atomic files,
checkpoints), :mod:`.observer` (the :class:`Observer` interface), :mod:`.least_squares`.

The names below are imported on first use (PEP 562), so ``import kkl_casadi`` and
``kkl-casadi --help`` load neither torch nor CasADi.
"""

from __future__ import annotations

import importlib

from ._version import __version__  # noqa: F401  (in __all__)

# public name -> the module that defines it
_LAZY = {
    "ConstantInfoInv": "riccati", "InfoInvNet": "riccati", "load_info_inv": "riccati",
    "train_info_inv": "riccati", "train_info": "riccati",
    "EKF": "evaluation", "EKFContinuous": "evaluation", "OpenLoop": "evaluation",
    "PGain": "evaluation",
    "evaluate_observers": "evaluation", "simulate_plant": "evaluation",
    "KKLError": "errors",
    "KKLObserver": "kkl", "NodeREN": "kkl", "load_observer": "kkl", "train_observer": "kkl",
    "Observer": "observer",
    "SymbolicSystem": "systems",
    "evaluate": "job", "run": "job", "export_run": "job", "estimate": "job",
    "to_casadi": "torch_to_casadi",
    "to_torch": "casadi_to_torch",
}
_SUBMODULES = ("errors", "systems", "options")

__all__ = sorted([*_LAZY, *_SUBMODULES, "__version__"])


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value   # later lookups skip __getattr__
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
