"""kkl-casadi: contracting, locally optimal KKL observers from CasADi models.

The package follows the pipeline (docs/design.md draws it):

1. :mod:`kkl_casadi.systems` — :class:`SymbolicSystem` and the catalogue;
2. :mod:`kkl_casadi.export` — :func:`to_torch` (CasADi → torch);
3. :mod:`kkl_casadi.riccati` — stage 1, :func:`train_info` / :func:`load_info_inv` (``P̂⁻¹``);
4. :mod:`kkl_casadi.kkl` — stage 2, :func:`train_observer` / :func:`load_observer`;
5. :mod:`kkl_casadi.evaluation` — plant, baselines, metrics, figures, report;
6. :mod:`kkl_casadi.job` — :func:`run` and the ``kkl-casadi`` command.

Shared pieces: :mod:`.errors` (every error a user can cause is a :class:`KKLError`),
:mod:`.integrate` (the one RK4), :mod:`.weights` (Q, R), :mod:`.storage` (atomic files,
checkpoints), :mod:`.observer` (the :class:`Observer` interface), :mod:`.least_squares`.
"""

from __future__ import annotations

__version__ = "0.1.0"

from . import errors, systems  # noqa: E402
from .deploy import to_casadi  # noqa: E402
from .errors import KKLError  # noqa: E402
from .evaluation import EKF, OpenLoop, PGain, evaluate_observers, simulate_plant  # noqa: E402
from .export import to_torch  # noqa: E402
from .job import evaluate, run  # noqa: E402
from .kkl import KKLObserver, NodeREN, load_observer, train_observer  # noqa: E402
from .observer import Observer  # noqa: E402
from .riccati import ConstantInfoInv, InfoInvNet, load_info_inv, train_info  # noqa: E402
from .systems import SymbolicSystem  # noqa: E402

__all__ = ["ConstantInfoInv", "EKF", "InfoInvNet", "KKLError", "KKLObserver", "NodeREN",
           "Observer", "OpenLoop", "PGain", "SymbolicSystem", "errors", "evaluate",
           "evaluate_observers", "load_info_inv", "load_observer", "run", "simulate_plant",
           "systems", "to_casadi", "to_torch", "train_info", "train_observer", "__version__"]
