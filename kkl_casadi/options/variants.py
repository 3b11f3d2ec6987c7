"""The learned observers of stage 2: one table, one spelling.

==============  ====================================  ==========================================
variant         latent dynamics φ̂                    loss
==============  ====================================  ==========================================
kkl_opt         NodeREN (contracting by construction)  ℓ_pde + ℓ_inv + ℓ_opt (the paper's form)
kkl_opt_latent  NodeREN                                ℓ_pde + ℓ_inv + ℓ_opt in the full latent
                                                       form, with the measurement gain
kkl_contract    NodeREN                                ℓ_pde + ℓ_inv
kkl_heuristic   fixed ż = Dz + Fy (Bessel poles)       ℓ_pde + ℓ_inv
kkl_regress     fixed ż = Fz + Gy (first-order filters  no PDE: T̂, τ̂ regressed on simulated
                at rates chosen by the run)            trajectories (:mod:`kkl_casadi.kkl.regress`)
==============  ====================================  ==========================================

The first four are stage-2 trainings on a stage-1 result (:data:`VARIANTS`,
:func:`kkl_casadi.kkl.train_observer`); ``kkl_regress`` (:data:`REGRESS`) needs no stage 1
and is fitted by :func:`kkl_casadi.kkl.train_regression_kkl`, for systems without known
inputs. :data:`LEARNED` names all five.

The same name is the CLI's ``--variant``, the observer's key in metrics.json and the stem of its
files (``stage2/observer_kkl_opt.pt``, ``stage2/stage2_kkl_opt.json``). The short spellings
of version 0.1 (``opt``, ``opt_latent``, ``contract``, ``heuristic``) are accepted with a
:class:`DeprecationWarning` until version 0.3.0 (CHANGELOG.md).
"""

from __future__ import annotations

from .._deprecation import warn_once
from ..errors import ConfigError

__all__ = ["LEARNED", "LEGACY_VARIANTS", "REGRESS", "VARIANTS", "canonical_variant",
           "legacy_name"]

#: variant -> how it is built: the latent dynamics and the form of ℓ_opt (None: no ℓ_opt)
VARIANTS: dict[str, dict] = {
    "kkl_opt": {"latent": "noderen", "l_opt": "paper"},
    "kkl_opt_latent": {"latent": "noderen", "l_opt": "latent"},
    "kkl_contract": {"latent": "noderen", "l_opt": None},
    "kkl_heuristic": {"latent": "linear", "l_opt": None},
}

#: the regression KKL of a run (no stage 1): its name, files and --variant
REGRESS = "kkl_regress"
#: every learned observer of a run, in the order that breaks a tie
LEARNED = ("kkl_opt_latent", "kkl_opt", "kkl_contract", "kkl_heuristic", REGRESS)

#: version 0.1 spelling -> variant (deprecated; removed in 0.3.0)
LEGACY_VARIANTS = {"opt": "kkl_opt", "opt_latent": "kkl_opt_latent",
                   "contract": "kkl_contract", "heuristic": "kkl_heuristic"}

def canonical_variant(name: str, *, what: str = "variant", learned: bool = False) -> str:
    """The variant named ``name``: one of :data:`VARIANTS` (with ``learned``, of
    :data:`LEARNED`), or an old spelling of one (:data:`LEGACY_VARIANTS`, a
    :class:`DeprecationWarning` the first time each is used).

    Raises
    ------
    ConfigError
        ``name`` names no variant.
    """
    if isinstance(name, str) and name in VARIANTS:
        return name
    if learned and name == REGRESS:
        return name
    if isinstance(name, str) and name in LEGACY_VARIANTS:
        new = LEGACY_VARIANTS[name]
        warn_once(f"variant:{name}", f"the {what} {name!r} is spelled {new!r} since kkl-casadi "
                  "0.2.0", stacklevel=3)
        return new
    if name == REGRESS:
        raise ConfigError(f"{REGRESS} is not a stage-2 training on a stage-1 result; fit it "
                          "with kkl_casadi.kkl.train_regression_kkl (kkl-casadi run fits it)")
    raise ConfigError(f"unknown {what} {name!r}; choose one of "
                      f"{sorted(LEARNED if learned else VARIANTS)}")


def legacy_name(variant: str) -> str:
    """The version 0.1 spelling of ``variant`` (the stem of files that older runs wrote)."""
    return {v: k for k, v in LEGACY_VARIANTS.items()}[variant]
