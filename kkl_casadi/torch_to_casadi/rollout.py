"""Compiled rollouts: an observer's sample step as C code, for the evaluation.

:func:`compiled` turns a trained :class:`~kkl_casadi.kkl.KKLObserver` or one of the
model-based filters ``ekf`` (:class:`~kkl_casadi.evaluation.EKF`), ``ekf_ct``
(:class:`~kkl_casadi.evaluation.baselines.EKFContinuous`) and ``ukf``
(:class:`~kkl_casadi.evaluation.baselines.UKF`) into an observer with the same ``simulate``
whose sample step is its CasADi translation — :func:`.functions.observer_functions`' ``step``,
:func:`.ekf.ekf_step_function`, :func:`.ekf.ekf_ct_step_function`,
:func:`.ekf.ukf_step_function` —
JIT-compiled to C (:func:`~kkl_casadi.evaluation.plant.jit_function`), accumulated over the
samples (``mapaccum``) and mapped over the trajectories (``map``).  The steps are those of the
torch observer (the same RK4 scheme: y linear from y_k to y_{k+1}, u_k held, docs/design.md
"Sample alignment"), without the per-step cost of small torch tensors.

* Numbers: the step in float64.  A float64 model gives the torch observer's estimates to
  float64 rounding.  A float32 model (the quick and paper presets) has its latent state
  integrated in float64 with its own weights (exact in float64), while ``T̂`` and ``τ̂`` are
  evaluated by the model itself, in its dtype, batched over all samples, as the torch
  observer does: the estimates differ from the torch rollout's by float32 rounding.
* Where it does not apply the torch observer runs: tensors on another device than the CPU, a
  gradient requested, no C compiler (:func:`compiled` then returns None), an observer type
  without a translation (``pgain``: its P̂⁻¹ network at every RK4 stage is cheaper as
  batched torch products than as scalar C; ``open_loop``; user observers: their own
  ``simulate``, see :func:`compile_observers`).  The trajectories on which the compiled UKF's
  estimates are not finite (a covariance whose Cholesky factor fails, where the torch filter
  takes an eigenvalue-clamped one; a diverged filter) are run again by the torch UKF.

:func:`compile_observers` is what the job's evaluation calls: every observer it can compile,
the others as given, and which engine each one got (``metrics.json["evaluation"]
["protocol"]["engine"]``).
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np
import torch

from ..evaluation.baselines import EKF, UKF, EKFContinuous
from ..evaluation.plant import accumulate_compiled, jit_failure, jit_function
from ..kkl.model import KKLObserver
from ..observer import Observer, sample_steps, step_at
from ..systems import SymbolicSystem
from .ekf import ekf_ct_step_function, ekf_step_function, ukf_step_function
from .errors import DeployError
from .functions import observer_functions

log = logging.getLogger(__name__)

__all__ = ["CompiledObserver", "compile_observers", "compiled"]

Tensor = torch.Tensor

#: JIT-compiled steps by the hash of their serialized expressions (None: no compiler), the
#: :data:`CACHE_SIZE` most recent ones (a sweep worker compiles new networks for every run)
_STEPS: dict[str, ca.Function | None] = {}
CACHE_SIZE = 64


def _jit(fn: ca.Function) -> ca.Function | None:
    """``fn`` compiled to C, cached by its expressions; None without a compiler."""
    key = hashlib.sha256(fn.serialize().encode()).hexdigest()
    if key in _STEPS:
        _STEPS[key] = _STEPS.pop(key)        # the most recent last
        return _STEPS[key]
    sym = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    try:
        out = jit_function(f"{fn.name()}_jit", sym, fn.call(sym))
    except RuntimeError as exc:
        log.info("compiled rollout of %s: CasADi's JIT could not compile (%s); the torch "
                 "observer runs instead", fn.name(), jit_failure(exc))
        out = None
    while len(_STEPS) >= CACHE_SIZE:
        del _STEPS[next(iter(_STEPS))]
    _STEPS[key] = out
    return out


class CompiledObserver(Observer):
    """An observer whose sample step runs as CasADi-compiled C (:func:`compiled`).

    ``simulate(y, xhat0, dt, u=None)`` returns what the wrapped observer ``source`` returns
    (the same shape and dtype; the numbers of the module docstring); it takes the same
    arguments, checked by ``source``, and hands a call it cannot take (a tensor on another
    device than the CPU, a gradient) to ``source``.

    Attributes
    ----------
    source : Observer
        The torch observer.
    name : str
    nx, ny, nu : int
        Those of ``source``.
    kind : str
        ``"kkl"``, ``"ekf"``, ``"ekf_ct"`` or ``"ukf"``.
    """

    def __init__(self, source: Observer, step: ca.Function, kind: str):
        self.source = source
        self.kind = kind
        self.name = source.name
        self.nx, self.ny, self.nu = source.nx, source.ny, int(getattr(source, "nu", 0) or 0)
        self._step = step
        self._maps: dict[tuple[int, int], ca.Function] = {}

    def __repr__(self) -> str:
        return f"CompiledObserver({self.source!r})"

    @property
    def dtype(self) -> torch.dtype | None:
        """The source's dtype (a KKL model's; NumPy arguments are converted to it)."""
        return getattr(self.source, "dtype", None)

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    # ---------------------------------------------------------------------------------------
    def _accumulate(self, s0: np.ndarray, steps: list[np.ndarray], keep: int = 0,
                    width: int | None = None) -> np.ndarray:
        """The compiled step over the samples (:func:`~kkl_casadi.evaluation.plant.
        accumulate_compiled`), its mapped functions kept on the observer."""
        return accumulate_compiled(self._step, s0, steps, keep=keep, width=width,
                                   cache=self._maps)

    @staticmethod
    def _takes(grad: bool, *tensors) -> bool:
        """Whether the compiled step takes the call: no gradient, every tensor on the CPU."""
        return not grad and all(t.device.type == "cpu" for t in tensors
                                if isinstance(t, Tensor))

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None, *,
                 grad: bool = False) -> Tensor:
        """Estimates ``(B, N, nx)`` at the sample times of ``y (B, N, ny)`` from ``x̂₀ (B, nx)``
        (the known input ``u (B, N, nu)`` of a system with inputs), in ``y``'s dtype.

        ``grad=True`` (a KKL observer), or a filter whose ``requires_grad`` is set: the torch
        observer runs, with its graph."""
        # a filter differentiates through simulate when its requires_grad is set
        wants_grad = grad or bool(getattr(self.source, "requires_grad", False))
        if not self._takes(wants_grad, y, xhat0, u):
            kw = {} if u is None else {"u": u}
            if self.kind == "kkl":
                kw["grad"] = grad
            return self.source.simulate(y, xhat0, dt, **kw)
        u = self._checked(y, xhat0, dt, u)
        steps = sample_steps(dt, y.shape[1], who=f"{self.name}.simulate")
        if y.shape[0] == 0:
            return torch.empty((0, y.shape[1], self.nx), dtype=y.dtype)
        yn = y.detach().to(torch.float64).numpy()
        un = None if u is None else u.detach().to(torch.float64).numpy()
        x0 = xhat0.detach().to(torch.float64)
        with torch.no_grad():
            xh = self._estimates(yn, un, x0, steps)
        if self.kind == "ukf":      # where the Cholesky factor failed: the torch filter's own
            redo = ~torch.isfinite(xh).all(-1).all(-1)
            if bool(redo.any()):
                kw = {} if u is None else {"u": u[redo]}
                xh[redo] = self.source.simulate(y[redo].double(), xhat0[redo].double(), dt,
                                                **kw)
        return xh.to(y.dtype)

    def _checked(self, y, xhat0, dt, u):
        src = self.source
        if self.kind == "kkl":
            src._check(y, xhat0, self.nx, "xhat0", u)
            return u
        src.check_inputs(y, xhat0, dt)
        return src._input(y, u)

    def _estimates(self, y: np.ndarray, u: np.ndarray | None, x0: Tensor, steps) -> Tensor:
        B, N, _ = y.shape
        h = np.asarray([step_at(steps, k) for k in range(N)], float)
        if self.kind == "kkl":      # T̂, τ̂ by the model in its own dtype, batched
            model = self.source.model
            z0 = model.T(x0.to(self.source.dtype)).double().numpy()
            z = torch.from_numpy(self.latent(y, u, z0, h))
            return model.tau(z.to(self.source.dtype)).double()
        S0 = np.asarray(self.source.S0, float).reshape(1, -1, order="F")    # vec S₀
        s0 = np.hstack([x0.numpy(), np.repeat(S0, B, 0)])
        hk = np.broadcast_to(h[None, :, None], (B, N, 1))
        if self.kind in ("ekf", "ukf"):   # at t_k: the update with y_k, then the prediction
            ins = [y] + ([] if u is None else [u]) + [hk]
            return torch.from_numpy(self._accumulate(s0, ins, keep=1))
        # ekf_ct: one joint step of (x̂, S) per interval; x̂(t_0) = x̂_0
        xs = np.empty((B, N, self.nx))
        xs[:, 0] = x0.numpy()
        if N > 1:
            ins = [y[:, :-1], y[:, 1:]] + ([] if u is None else [u[:, :-1]]) + [hk[:, :-1]]
            xs[:, 1:] = self._accumulate(s0, ins, width=self.nx)
        return torch.from_numpy(xs)

    def latent(self, y: np.ndarray, u: np.ndarray | None, z0: np.ndarray,
               h: np.ndarray) -> np.ndarray:
        """The latent trajectory ``(B, N, nz)`` of a compiled KKL observer from ``z0 (B, nz)``
        (float64 arrays; ``h`` the step of each sample, :func:`~kkl_casadi.observer.step_at`)."""
        B, N, _ = y.shape
        zs = np.empty((B, N, z0.shape[1]))
        zs[:, 0] = z0
        if N > 1:
            hk = np.broadcast_to(h[None, :-1, None], (B, N - 1, 1))
            ins = [y[:, :-1], y[:, 1:]] + ([] if u is None else [u[:, :-1]]) + [hk]
            zs[:, 1:] = self._accumulate(z0, ins)
        return zs

    def simulate_latent(self, y: Tensor, z0: Tensor, dt: float, *, grad: bool = False,
                        u: Tensor | None = None) -> Tensor:
        """:meth:`KKLObserver.simulate_latent <kkl_casadi.kkl.KKLObserver.simulate_latent>`,
        compiled (a KKL observer only); in the model's dtype, as the torch observer."""
        if self.kind != "kkl":
            raise DeployError(f"{self.name} is a {self.kind} filter: it has no latent state")
        if not self._takes(grad, y, z0, u):
            return self.source.simulate_latent(y, z0, dt, grad=grad, u=u)
        self.source._check(y, z0, self.source.nz, "z0", u)
        steps = sample_steps(dt, y.shape[1], who=f"{self.name}.simulate")
        if y.shape[0] == 0:
            return torch.empty((0, y.shape[1], self.source.nz), dtype=self.source.dtype)
        h = np.asarray([step_at(steps, k) for k in range(y.shape[1])], float)
        z = self.latent(y.detach().double().numpy(),
                        None if u is None else u.detach().double().numpy(),
                        z0.detach().double().numpy(), h)
        return torch.from_numpy(z).to(self.source.dtype)

    def certificate(self):
        """The wrapped observer's certificate (a KKL observer)."""
        return self.source.certificate()


def _square_state(nx: int):
    """The filter's state ``s = (x, vec S)`` (column-major) split into ``x``, ``S``."""
    s = ca.SX.sym("s", nx + nx * nx)
    return s, s[:nx], ca.reshape(s[nx:], nx, nx)


def _sampled_step(f: ca.Function, obs, name: str) -> ca.Function:
    """A sampled-data filter's step ``(x, S, y_k, [u_k], dt) -> (x̂_{k|k}, S_{k|k}, x_{k+1},
    S_{k+1})`` (:func:`.ekf.ekf_step_function`, :func:`.ekf.ukf_step_function`) as
    ``(s, y_k, [u_k], dt) -> (s_{k+1}, x̂_{k|k})`` on the state ``s = (x, vec S)``."""
    s, x, S = _square_state(obs.nx)
    y = ca.SX.sym("y", obs.ny)
    u = [ca.SX.sym("u", obs.nu)] if obs.nu else []
    dt = ca.SX.sym("dt")
    xf, _Sf, xn, Sn = f(x, S, y, *u, dt)
    return ca.Function(name, [s, y, *u, dt], [ca.vertcat(xn, ca.vec(Sn)), xf])


def _ekf_step(obs: EKF, system: SymbolicSystem) -> ca.Function:
    return _sampled_step(ekf_step_function(system, obs.Q, obs.R), obs, "kkl_ekf_sample")


def _ukf_step(obs: UKF, system: SymbolicSystem) -> ca.Function:
    return _sampled_step(ukf_step_function(system, obs.Q, obs.R, **obs.spread), obs,
                         "kkl_ukf_sample")


def _ekf_ct_step(obs: EKFContinuous, system: SymbolicSystem) -> ca.Function:
    f = ekf_ct_step_function(system, obs.Q, obs.R)
    s, x, S = _square_state(obs.nx)
    yp, y = ca.SX.sym("y_prev", obs.ny), ca.SX.sym("y", obs.ny)
    u = [ca.SX.sym("u", obs.nu)] if obs.nu else []
    dt = ca.SX.sym("dt")
    xn, Sn = f(x, S, yp, y, *u, dt)
    return ca.Function("kkl_ekf_ct_sample", [s, yp, y, *u, dt], [ca.vertcat(xn, ca.vec(Sn))])


#: the observer classes with a compiled rollout (the exact classes: a subclass may compute
#: something else)
_KINDS = {KKLObserver: "kkl", EKF: "ekf", EKFContinuous: "ekf_ct", UKF: "ukf"}


def compiled(observer: Observer) -> CompiledObserver | None:
    """The observer with its sample step compiled to C (:class:`CompiledObserver`), or None.

    Parameters
    ----------
    observer : KKLObserver, EKF, EKFContinuous or UKF
        A KKL observer of any variant (NodeREN or fixed linear latent dynamics, with or
        without known inputs); a filter of a :class:`~kkl_casadi.SymbolicSystem` (its Q, R,
        S₀ kept).  The exact classes: a subclass may compute something else.

    Returns
    -------
    CompiledObserver, or None where CasADi's JIT finds no working C compiler.

    Raises
    ------
    DeployError
        Another observer type, a filter of a torch-only model, a model without a translation
        (:func:`~.functions.to_casadi`).
    """
    kind = _KINDS.get(type(observer))
    if kind is None:
        raise DeployError(f"no compiled rollout for a {type(observer).__name__}; compiled "
                          "takes a KKLObserver, an EKF, an EKFContinuous or a UKF")
    if kind == "kkl":
        if observer.device.type != "cpu":
            raise DeployError(f"{observer.name}: a compiled rollout needs the model on the CPU, "
                              f"it is on {observer.device}")
        step = observer_functions(observer, name="kkl")["step"]
    else:
        system = observer.system
        if not isinstance(system, SymbolicSystem):
            raise DeployError(f"{observer.name}: a compiled filter needs the SymbolicSystem "
                              f"(CasADi expressions), got a {type(system).__name__}")
        step = {"ekf": _ekf_step, "ekf_ct": _ekf_ct_step, "ukf": _ukf_step}[kind](observer,
                                                                                  system)
    fn = _jit(step)
    return None if fn is None else CompiledObserver(observer, fn, kind)


def compile_observers(observers: Mapping[str, Any], *, device: Any = None
                      ) -> tuple[dict[str, Any], dict[str, str]]:
    """Every observer that :func:`compiled` takes, compiled; the others as given.

    Parameters
    ----------
    observers : mapping name -> observer
    device : str or torch.device, optional
        Where the evaluation runs: nothing is compiled for another device than the CPU.

    Returns
    -------
    (dict, dict)
        The observers, the same names in the same order, and ``{name: "casadi" | "torch"}``:
        ``"casadi"`` for a :class:`CompiledObserver` (whose calls with a gradient still run
        in torch), ``"torch"`` for the others — every one without a C compiler.
    """
    out: dict[str, Any] = {}
    engine: dict[str, str] = {}
    cpu = device is None or torch.device(device).type == "cpu"
    for name, obs in observers.items():
        fast = None
        if cpu and type(obs) in _KINDS:
            try:
                fast = compiled(obs)
            except DeployError as exc:   # a torch-only model, a module without a translation
                log.info("observer %s keeps its torch rollout: %s", name, exc)
        out[name] = obs if fast is None else fast
        engine[name] = "torch" if fast is None else "casadi"
    return out, engine
