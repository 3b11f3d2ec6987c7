"""Two plants of ours that no default of kkl-casadi was chosen on (issue 41).

Committed, with the seeds they are reported on, before any of them was run; every default of
the project was chosen on the catalogue's validation trajectories only.  Each is written as a
user would write a plant: the model, the domain, the initial box, an output, nothing else
(no training options, no protocol)::

    kkl-casadi run benchmarks.plants.unseen:predator_prey --preset quick --seed 0
    kkl-casadi run benchmarks.plants.unseen:brusselator --preset quick --seed 0

The results are in docs/results.md, "Plants the project has never seen".
"""

from __future__ import annotations

import casadi as ca

from kkl_casadi import SymbolicSystem

#: the seeds each plant is run and reported on (fixed before the first run)
SEEDS = (0, 1)


def predator_prey() -> SymbolicSystem:
    """Rosenzweig–MacArthur predator–prey model (logistic prey, Holling type II predation),
    the prey counted: ẋ₁ = x₁(1 − x₁/3) − x₁x₂/(1 + x₁), ẋ₂ = x₁x₂/(1 + x₁) − 0.4 x₂,
    y = x₁.  The coexistence equilibrium (2/3, 7/9) is unstable (the paradox of enrichment:
    K = 3 > 1 + 2·2/3); the orbits from the initial box approach a limit cycle."""
    x = ca.SX.sym("x", 2)
    pred = x[0] * x[1] / (1 + x[0])
    f = ca.vertcat(x[0] * (1 - x[0] / 3.0) - pred, pred - 0.4 * x[1])
    return SymbolicSystem(x, f, x[0], domain=dict(lower=[0.0, 0.0], upper=[4.0, 3.0]),
                          init_box=dict(lower=[0.3, 0.3], upper=[2.5, 1.5]),
                          name="predator_prey")


def brusselator() -> SymbolicSystem:
    """The Brusselator, a model of an autocatalytic chemical reaction with the concentration
    of one species measured: ẋ₁ = 1 − 4x₁ + x₁²x₂, ẋ₂ = 3x₁ − x₁²x₂, y = x₁ (a = 1, b = 3 >
    1 + a²: the equilibrium (1, 3) is unstable and the orbits approach a limit cycle)."""
    x = ca.SX.sym("x", 2)
    r = x[0] ** 2 * x[1]
    f = ca.vertcat(1 - 4 * x[0] + r, 3 * x[0] - r)
    # x₁ ≥ 0.2: at x₁ = 0 the output's derivative no longer sees x₂ (∂ẏ/∂x₂ = x₁²)
    return SymbolicSystem(x, f, x[0], domain=dict(lower=[0.2, 0.0], upper=[5.0, 6.0]),
                          init_box=dict(lower=[0.5, 1.0], upper=[2.5, 4.0]),
                          name="brusselator")
