"""torch → CasADi: the trained observer and ``P̂⁻¹`` as pure SX functions.

:func:`to_casadi` walks the module tree of a trained model and writes each module as CasADi SX
with one small translator per module type (``nn.Linear``, ``nn.Tanh``, ``nn.Sequential``,
:class:`~kkl_casadi.kkl.maps.ScaledMLP`, :class:`~kkl_casadi.kkl.noderen.NodeREN`,
:class:`~kkl_casadi.kkl.noderen.LinearLatent`, :class:`~kkl_casadi.riccati.InfoInvNet`,
:class:`~kkl_casadi.riccati.ConstantInfoInv`).  A module of any other type (a subclass too: it
may compute something else) raises :class:`~.errors.DeployError`.

Every parameter and buffer is read from a float64 copy of the model and baked into the
expressions as a float64 constant, so the functions need neither torch nor kkl_casadi at run
time, can be saved with ``casadi.Function.save`` and code-generated to C.  A float32 model
(the quick and paper presets) is translated exactly as its float64 copy
(``copy.deepcopy(model).double()``) computes.

The translation follows the torch code operation by operation:

* ``ScaledMLP``: ``c_out + s_out ⊙ (N(u) + W u)``, ``u = (x − c_in) / s_in``, tanh layers;
* ``NodeREN``: the derived matrices of :meth:`NodeREN.matrices` (computed once by torch, as
  :meth:`KKLObserver.simulate_latent` does), then ``w = tanh(C₁z + D₁₁w + D₁₂y + b_v)`` by
  forward substitution — D₁₁ is strictly lower triangular, so neuron ``i`` needs only the
  neurons before it and the implicit layer is solved exactly — and
  ``ż = Az + B₁w + B₂y + b_x``;
* ``LinearLatent``: ``ż = Dz + Fy``;
* ``InfoInvNet``: scaling, MLP, anchor shift, ``softplus(· + log(e − 1))`` on the diagonal
  (torch's threshold 20 included), the scatter into ``L``, ``M L (M L)ᵀ + εI``;
* the observer step: the RK4 step of :func:`kkl_casadi.integrate.rk4_step` over [t_k, t_{k+1}]
  with y linear from y_k to y_{k+1} (the causal scheme of the evaluation, docs/design.md);
* ``kkl_regress`` (:class:`~kkl_casadi.kkl.regress.RegressionKKL`): its maps as above, and the
  exact step of its filters for a y linear between the samples
  (:func:`~kkl_casadi.kkl.regress.filter_outputs`), the step length a symbolic input.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Callable

import casadi as ca
import numpy as np
import torch
from torch import nn

from ..kkl.maps import ScaledMLP
from ..kkl.model import KKLModel, KKLObserver
from ..kkl.noderen import LinearLatent, NodeREN
from ..kkl.regress import RegressionKKL
from ..riccati.network import ConstantInfoInv, InfoInvNet
from .errors import DeployError

__all__ = ["to_casadi", "observer_functions", "info_inv_function", "regression_functions"]

_C_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
#: torch.nn.functional.softplus: ``x`` above the threshold, ``log1p(exp(x))`` below.
_SOFTPLUS_THRESHOLD = 20.0

# translators: module type -> fn(module, *inputs, where) -> SX
_MAPS: dict[type, Callable] = {}      # x (n_in, 1) -> (n_out, 1) or (n, n)
_LATENTS: dict[type, Callable] = {}   # (z, y) -> zdot


def _register(table: dict, *types):
    def deco(fn):
        for t in types:
            table[t] = fn
        return fn
    return deco


def _type_name(obj) -> str:
    t = type(obj)
    return f"{t.__module__}.{t.__qualname__}"


def _supported(table: dict) -> str:
    return ", ".join(sorted(t.__name__ for t in table))


def _translate(table: dict, mod, *args, where: str):
    fn = table.get(type(mod))
    if fn is None:
        raise DeployError(f"{where}: no CasADi translation for a {_type_name(mod)}; "
                          f"supported here: {_supported(table)}")
    return fn(mod, *args, where=where)


def _expect_children(mod: nn.Module, allowed: set[str], where: str) -> None:
    extra = sorted(n for n, _ in mod.named_children() if n not in allowed)
    if extra:
        raise DeployError(f"{where}: {type(mod).__name__} has unexpected submodules {extra}; "
                          "only the structure built by kkl_casadi can be translated")


def _np(t: torch.Tensor | None, what: str) -> np.ndarray | None:
    if t is None:
        return None
    a = t.detach().cpu().to(torch.float64).numpy().copy()
    if not np.all(np.isfinite(a)):
        raise DeployError(f"{what} holds NaN or inf; retrain or reload the model")
    return a


def _mv(M: np.ndarray, v: ca.SX) -> ca.SX:
    return ca.mtimes(ca.DM(M), v)


def _f64(mod: nn.Module) -> nn.Module:
    """A float64 CPU copy (the numbers the translation bakes in), finite-checked."""
    m = copy.deepcopy(mod).to(device="cpu", dtype=torch.float64)
    for name, t in list(m.named_parameters()) + list(m.named_buffers()):
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise DeployError(f"{type(mod).__name__}.{name} holds NaN or inf; retrain or "
                              "reload the model")
    return m


# --------------------------------------------------------------------------------------------
# plain layers

@_register(_MAPS, nn.Linear)
def _linear(mod: nn.Linear, v: ca.SX, *, where: str) -> ca.SX:
    out = _mv(_np(mod.weight, f"{where}.weight"), v)
    if mod.bias is not None:
        out = out + ca.DM(_np(mod.bias, f"{where}.bias"))
    return out


@_register(_MAPS, nn.Tanh)
def _tanh(mod: nn.Tanh, v: ca.SX, *, where: str) -> ca.SX:
    return ca.tanh(v)


@_register(_MAPS, nn.Sequential)
def _sequential(mod: nn.Sequential, v: ca.SX, *, where: str) -> ca.SX:
    for i, child in enumerate(mod):
        v = _translate(_MAPS, child, v, where=f"{where}.{i}")
    return v


# --------------------------------------------------------------------------------------------
# stage 2: T̂, τ̂ and the latent dynamics

@_register(_MAPS, ScaledMLP)
def _scaled_mlp(mod: ScaledMLP, x: ca.SX, *, where: str) -> ca.SX:
    _expect_children(mod, {"linears", "skip"}, where)
    u = (x - ca.DM(_np(mod.in_center, where))) / ca.DM(_np(mod.in_scale, where))
    v = u
    layers = list(mod.linears)
    for i, lin in enumerate(layers[:-1]):
        v = ca.tanh(_translate(_MAPS, lin, v, where=f"{where}.linears.{i}"))
    v = _translate(_MAPS, layers[-1], v, where=f"{where}.linears.{len(layers) - 1}")
    if mod.skip is not None:
        v = v + _translate(_MAPS, mod.skip, u, where=f"{where}.skip")
    return ca.DM(_np(mod.out_center, where)) + ca.DM(_np(mod.out_scale, where)) * v


@_register(_LATENTS, NodeREN)
def _noderen(mod: NodeREN, z: ca.SX, y: ca.SX, *, where: str) -> ca.SX:
    _expect_children(mod, set(), where)
    with torch.no_grad():
        mats = {k: _np(v, f"{where}.{k}") for k, v in mod.matrices().items()}
    A, B1, C1, D11 = mats["A"], mats["B1"], mats["C1"], mats["D11"]
    if np.any(np.triu(D11) != 0.0):
        raise DeployError(f"{where}: D11 is not strictly lower triangular; the implicit layer "
                          "has no explicit solution")
    nq = C1.shape[0]
    v0 = _mv(C1, z)
    if mats["bv"] is not None:
        v0 = v0 + ca.DM(mats["bv"])
    if mats["D12"] is not None:
        v0 = v0 + _mv(mats["D12"], y)
    # forward substitution: after w_i, add its column D11[:, i] w_i to the later pre-activations
    acc = [v0[i] for i in range(nq)]
    w = []
    for i in range(nq):
        wi = ca.tanh(acc[i])
        w.append(wi)
        for j in range(i + 1, nq):
            acc[j] = acc[j] + wi * float(D11[j, i])
    out = _mv(A, z) + _mv(B1, ca.vertcat(*w))
    if mats["B2"] is not None:
        out = out + _mv(mats["B2"], y)
    if mats["bx"] is not None:
        out = out + ca.DM(mats["bx"])
    return out


@_register(_LATENTS, LinearLatent)
def _linear_latent(mod: LinearLatent, z: ca.SX, y: ca.SX, *, where: str) -> ca.SX:
    _expect_children(mod, set(), where)
    return _mv(_np(mod.D, f"{where}.D"), z) + _mv(_np(mod.F, f"{where}.F"), y)


# --------------------------------------------------------------------------------------------
# stage 1: P̂⁻¹

def _softplus(v: ca.SX) -> ca.SX:
    """``torch.nn.functional.softplus`` (beta 1, threshold 20), elementwise.

    The ``log1p(exp(·))`` branch sees ``min(v, 20)`` so that it stays finite (and so does its
    derivative) where the other branch is taken."""
    return ca.if_else(v > _SOFTPLUS_THRESHOLD, v,
                      ca.log1p(ca.exp(ca.fmin(v, _SOFTPLUS_THRESHOLD))))


@_register(_MAPS, InfoInvNet)
def _info_inv_net(mod: InfoInvNet, x: ca.SX, *, where: str) -> ca.SX:
    _expect_children(mod, {"mlp"}, where)
    nx = mod.nx
    s = (x - ca.DM(_np(mod._centre, where))) / ca.DM(_np(mod._half, where))
    raw = _translate(_MAPS, mod.mlp, s, where=f"{where}.mlp")
    if mod._has_anchor:
        sa = ca.SX.sym("s_anchor", mod.n_in)
        mlp = ca.Function("mlp", [sa], [_translate(_MAPS, mod.mlp, sa, where=f"{where}.mlp")])
        raw = raw - mlp(ca.DM(_np(mod._anchor_s, where)))
    E = _np(mod._scatter, f"{where}._scatter")
    is_diag = mod._is_diag.detach().cpu().numpy().astype(bool)
    if E.shape != (nx * (nx + 1) // 2, nx * nx) or not np.all((E == 0) | (E == 1)) \
            or not np.all(E.sum(axis=1) == 1):
        raise DeployError(f"{where}: the scatter buffer is not a 0/1 selection of the "
                          "lower triangle")
    L = ca.SX(nx, nx)
    for k in range(E.shape[0]):
        r, c = divmod(int(np.argmax(E[k])), nx)
        L[r, c] = _softplus(raw[k] + InfoInvNet._SP_SHIFT) if is_diag[k] else raw[k]
    ML = ca.mtimes(ca.DM(_np(mod._ref_chol, where)), L)
    return ca.densify(ca.mtimes(ML, ML.T) + float(mod.eps) * ca.DM.eye(nx))


@_register(_MAPS, ConstantInfoInv)
def _constant_info_inv(mod: ConstantInfoInv, x: ca.SX, *, where: str) -> ca.SX:
    _expect_children(mod, set(), where)
    return ca.SX(ca.DM(_np(mod.S, f"{where}.S")))


# --------------------------------------------------------------------------------------------
# public functions

def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _C_NAME.match(name):
        raise DeployError(f"name must be a C identifier (letters, digits, _), got {name!r}")
    return name


def observer_functions(observer: KKLObserver, *, name: str = "kkl") -> dict[str, ca.Function]:
    """The KKL observer as CasADi functions ``phi``, ``tau``, ``T``, ``step``.

    Parameters
    ----------
    observer : KKLObserver
        A trained observer (:func:`~kkl_casadi.kkl.load_observer`), any variant and dtype.
    name : str
        Prefix of the function names (``<name>_phi``, ...): the C symbols of generated code.

    Returns
    -------
    dict
        ``"phi"``: ``(z (nz), y (ny)) -> zdot (nz)``, the latent dynamics φ̂;
        ``"tau"``: ``z -> xhat (nx)``; ``"T"``: ``x (nx) -> z``;
        ``"step"``: ``(z, y_prev, y, dt) -> z_next``, one RK4 step of φ̂ from t_k to
        t_{k+1} = t_k + dt taken when ``y = y_{k+1}`` arrives, the measurement linear from
        ``y_prev = y_k`` to ``y`` over the step (the step of
        :meth:`KKLObserver.simulate_latent`).  An observer of a system with known inputs takes
        the input too, unscaled (the scaling to [−1, 1] is inside), ``u = u_k`` held over the
        step: ``phi(z, y, u)`` and ``step(z, y_prev, y, u, dt)``.
    """
    if not isinstance(observer, KKLObserver):
        raise DeployError(f"expected a KKLObserver, got {_type_name(observer)}")
    name = _check_name(name)
    model = observer.model
    if type(model) is not KKLModel:
        raise DeployError(f"observer.model: no CasADi translation for a {_type_name(model)}")
    _expect_children(model, {"T", "tau", "phi"}, "observer.model")
    model = _f64(model)
    nx, ny, nz = observer.nx, observer.ny, observer.nz
    x = ca.SX.sym("x", nx)
    z = ca.SX.sym("z", nz)
    y = ca.SX.sym("y", ny)
    dt = ca.SX.sym("dt")
    T_expr = _translate(_MAPS, model.T, x, where="T")
    tau_expr = _translate(_MAPS, model.tau, z, where="tau")
    ins, names = [z, y], ["z", "y"]
    v = y
    if observer.nu:  # φ̂'s input (y, ū), ū = (u − c)/r (KKLModel.latent_input)
        u = ca.SX.sym("u", observer.nu)
        c, r = _np(model.u_centre, "u_centre"), _np(model.u_scale, "u_scale")
        v = ca.vertcat(y, (u - ca.DM(c)) / ca.DM(r))
        ins, names = [z, y, u], ["z", "y", "u"]
    phi_expr = _translate(_LATENTS, model.phi, z, v, where="phi")
    for what, e, n in (("T", T_expr, nz), ("tau", tau_expr, nx), ("phi", phi_expr, nz)):
        if e.shape != (n, 1):
            raise DeployError(f"{what} translates to shape {e.shape}, expected ({n}, 1)")
    phi = ca.Function(f"{name}_phi", ins, [phi_expr], names, ["zdot"])
    y_prev = ca.SX.sym("y_prev", ny)
    held = ins[2:]                      # the known input, held over the step
    y_mid = 0.5 * (y_prev + y)          # y linear from y_k to y_{k+1}: RK4's stage values
    k1 = phi(z, y_prev, *held)
    k2 = phi(z + 0.5 * dt * k1, y_mid, *held)
    k3 = phi(z + 0.5 * dt * k2, y_mid, *held)
    k4 = phi(z + dt * k3, y, *held)
    z_next = z + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return {
        "phi": phi,
        "tau": ca.Function(f"{name}_tau", [z], [tau_expr], ["z"], ["xhat"]),
        "T": ca.Function(f"{name}_T", [x], [T_expr], ["x"], ["z"]),
        "step": ca.Function(f"{name}_step", [z, y_prev, *ins[1:], dt], [z_next],
                            ["z", "y_prev", *names[1:], "dt"], ["z_next"]),
    }


def regression_functions(observer: RegressionKKL, *, name: str = "kkl"
                         ) -> dict[str, ca.Function]:
    """``kkl_regress`` as the CasADi functions ``phi``, ``tau``, ``T``, ``step`` of
    :func:`observer_functions` (the same signatures, so it exports and deploys alike).

    ``phi(z, y) = F z + G y``; ``step(z, y_prev, y, dt)`` is the exact step of the filters
    for y linear from ``y_prev`` to ``y`` over ``dt`` (eq. of
    :func:`~kkl_casadi.kkl.regress.filter_outputs`): with ``x = λ dt``, ``a = e^{−x}``,

    .. math::

        z^+ = a z + b_0 (G y_{prev}) + b_1 (G (y - y_{prev})), \\qquad
        b_0 = \\frac{1 - a}{λ}, \\quad
        b_1 = dt \\sum_{m=0}^{9} \\frac{(-x)^m}{(m+2)!} \\ (x < 0.1), \\
        \\frac{x - (1 - a)}{λ x} \\ \\text{otherwise},

    ``1 − a`` as ``−expm1(−x)`` where ``x`` is small (:func:`casadi.expm1`).
    """
    if not isinstance(observer, RegressionKKL):
        raise DeployError(f"expected a RegressionKKL, got {_type_name(observer)}")
    name = _check_name(name)
    nx, ny, nz = observer.nx, observer.ny, observer.nz
    lam = np.asarray(observer.eigenvalues, float)
    lam_z = ca.DM(np.tile(lam, ny))                    # the rate of each entry of z
    G = ca.DM(np.asarray(observer._g, float))
    x, z, y = ca.SX.sym("x", nx), ca.SX.sym("z", nz), ca.SX.sym("y", ny)
    y_prev, dt = ca.SX.sym("y_prev", ny), ca.SX.sym("dt")
    T_expr = _translate(_MAPS, _f64(observer.T), x, where="T")
    tau_expr = _translate(_MAPS, _f64(observer.tau), z, where="tau")
    for what, e, n in (("T", T_expr, nz), ("tau", tau_expr, nx)):
        if e.shape != (n, 1):
            raise DeployError(f"{what} translates to shape {e.shape}, expected ({n}, 1)")
    xr = lam_z * dt
    a = ca.exp(-xr)
    om = -ca.expm1(-xr)                                 # 1 − a to full precision
    series = ca.SX.zeros(nz, 1)
    for m in range(9, -1, -1):                          # Σ (−x)^m / (m+2)!, Horner
        series = 1.0 / math.factorial(m + 2) - xr * series
    xs = ca.fmax(xr, 0.1)                               # the closed form where it is used
    b1 = ca.if_else(xr < 0.1, dt * series, (xs + ca.expm1(-xs)) / (lam_z * xs))
    b0 = om / lam_z
    z_next = a * z + b0 * ca.mtimes(G, y_prev) + b1 * ca.mtimes(G, y - y_prev)
    phi = ca.Function(f"{name}_phi", [z, y], [-lam_z * z + ca.mtimes(G, y)], ["z", "y"],
                      ["zdot"])
    return {
        "phi": phi,
        "tau": ca.Function(f"{name}_tau", [z], [tau_expr], ["z"], ["xhat"]),
        "T": ca.Function(f"{name}_T", [x], [T_expr], ["x"], ["z"]),
        "step": ca.Function(f"{name}_step", [z, y_prev, y, dt], [z_next],
                            ["z", "y_prev", "y", "dt"], ["z_next"]),
    }


def info_inv_function(info_inv: InfoInvNet | ConstantInfoInv, *,
                      name: str = "info_inv") -> ca.Function:
    """``x (nx) -> P̂⁻¹(x) (nx × nx)`` as a CasADi function (stage-1 network or constant);
    for ``P̂⁻¹(x, u)`` of a system with inputs the argument is the joint point ``(x, u)``."""
    if type(info_inv) not in (InfoInvNet, ConstantInfoInv):
        raise DeployError(f"expected an InfoInvNet or ConstantInfoInv, got "
                          f"{_type_name(info_inv)}")
    name = _check_name(name)
    m = _f64(info_inv)
    nx = m.n_in if isinstance(m, InfoInvNet) else int(m.S.shape[0])
    x = ca.SX.sym("x", nx)
    P = _translate(_MAPS, m, x, where=type(m).__name__)
    return ca.Function(name, [x], [P], ["x"], ["info_inv"])


def to_casadi(obj, *, name: str | None = None):
    """Translate a trained kkl_casadi model to pure CasADi SX (no callbacks, no torch).

    Parameters
    ----------
    obj : KKLObserver, RegressionKKL, InfoInvNet, ConstantInfoInv, ScaledMLP, NodeREN or
        LinearLatent
    name : str, optional
        Function name (prefix for an observer); a C identifier.  Defaults: ``"kkl"`` for an
        observer, ``"info_inv"``, ``"mlp"``, ``"phi"``.

    Returns
    -------
    dict of casadi.Function or casadi.Function
        An observer gives ``{"phi", "tau", "T", "step"}`` (:func:`observer_functions`); a
        P̂⁻¹ gives ``x -> P̂⁻¹(x)`` (nx × nx); a ``ScaledMLP`` ``x -> y``; a latent model
        ``(z, y) -> zdot``.

    Raises
    ------
    DeployError
        An object or submodule of a type without a translation, non-finite parameters, a name
        that is not a C identifier.
    """
    if isinstance(obj, KKLObserver):
        return observer_functions(obj, name=name or "kkl")
    if isinstance(obj, RegressionKKL):
        return regression_functions(obj, name=name or "kkl")
    if type(obj) in (InfoInvNet, ConstantInfoInv):
        return info_inv_function(obj, name=name or "info_inv")
    if type(obj) is ScaledMLP:
        m = _f64(obj)
        x = ca.SX.sym("x", m.n_in)
        return ca.Function(_check_name(name or "mlp"), [x],
                           [_translate(_MAPS, m, x, where="ScaledMLP")], ["x"], ["y"])
    if type(obj) in _LATENTS:
        m = _f64(obj)
        z, y = ca.SX.sym("z", m.nz), ca.SX.sym("y", m.ny)
        return ca.Function(_check_name(name or "phi"), [z, y],
                           [_translate(_LATENTS, m, z, y, where=type(m).__name__)],
                           ["z", "y"], ["zdot"])
    raise DeployError(f"no CasADi translation for a {_type_name(obj)}; give a KKLObserver "
                      "(load_observer), an InfoInvNet (load_info_inv), a ConstantInfoInv, a "
                      "ScaledMLP, a NodeREN or a LinearLatent")
