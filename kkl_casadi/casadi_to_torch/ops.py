"""The op table of the CasADi → torch translator.

One entry per CasADi scalar operation (``casadi.OP_*`` codes of CasADi 3.6–3.8): its arity and a
torch expression template in which ``{0}``, ``{1}`` are the operands.  The semantics follow
CasADi's C++ definitions (``casadi/core/calculus.hpp``), not Python's where they differ:

* ``REMAINDER`` is IEEE ``std::remainder`` (quotient rounded half to even), not Python's ``%``
  (``torch.remainder`` is Python's modulo, so it is **not** used);
* ``FMOD`` is C ``fmod`` (sign of the dividend) = ``torch.fmod``;
* ``FMIN``/``FMAX`` are C ``fmin``/``fmax`` (a NaN operand is ignored) = ``torch.fmin/fmax``;
* comparisons and logic return 0.0/1.0 in the working dtype; ``AND``/``OR``/``NOT`` test
  ``!= 0``; ``IF_ELSE_ZERO(c, x)`` is ``c != 0 ? x : 0``;
* ``SIGN`` is −1, ±0 (the zero itself), +1, NaN for NaN;
* ``ERFINV``: CasADi's own numeric erfinv is an approximation accurate to about 1e-6 relative; the
  export uses ``torch.erfinv``, exact to rounding (checked against ``scipy.special.erfinv``).

Templates reference these names from the generated function's namespace: ``torch``, ``_dt``
(working dtype), ``_zero`` (0-d zero tensor of that dtype/device), ``_remainder``.

Operands that are compile-time constants are inlined as exact float literals, except for ops
in :data:`TENSOR_ARGS`, whose torch functions need tensor operands: there constants are passed
as 0-d tensors (``_k[i]``).
"""

from __future__ import annotations

import casadi as ca
import torch

# op code -> (name, arity, template)
OPS: dict[int, tuple[str, int, str]] = {}


def _op(code_name: str, arity: int, template: str) -> None:
    code = getattr(ca, "OP_" + code_name, None)
    if code is not None:  # ops missing from an older CasADi are simply absent
        OPS[int(code)] = (code_name, arity, template)


# arithmetic
_op("ADD", 2, "{0} + {1}")
_op("SUB", 2, "{0} - {1}")
_op("MUL", 2, "{0} * {1}")
_op("DIV", 2, "{0} / {1}")
_op("NEG", 1, "-{0}")
_op("TWICE", 1, "2.0 * {0}")
_op("SQ", 1, "{0} * {0}")
_op("INV", 1, "1.0 / {0}")
_op("POW", 2, "torch.pow({0}, {1})")
_op("CONSTPOW", 2, "torch.pow({0}, {1})")
_op("SQRT", 1, "torch.sqrt({0})")
_op("EXP", 1, "torch.exp({0})")
_op("LOG", 1, "torch.log({0})")
_op("LOG1P", 1, "torch.log1p({0})")
_op("EXPM1", 1, "torch.expm1({0})")
_op("HYPOT", 2, "torch.hypot({0}, {1})")
# trigonometric and hyperbolic
_op("SIN", 1, "torch.sin({0})")
_op("COS", 1, "torch.cos({0})")
_op("TAN", 1, "torch.tan({0})")
_op("ASIN", 1, "torch.asin({0})")
_op("ACOS", 1, "torch.acos({0})")
_op("ATAN", 1, "torch.atan({0})")
_op("ATAN2", 2, "torch.atan2({0}, {1})")
_op("SINH", 1, "torch.sinh({0})")
_op("COSH", 1, "torch.cosh({0})")
_op("TANH", 1, "torch.tanh({0})")
_op("ASINH", 1, "torch.asinh({0})")
_op("ACOSH", 1, "torch.acosh({0})")
_op("ATANH", 1, "torch.atanh({0})")
# special functions
_op("ERF", 1, "torch.erf({0})")
_op("ERFINV", 1, "torch.erfinv({0})")
# non-smooth
_op("FABS", 1, "torch.abs({0})")
_op("SIGN", 1, "torch.copysign(torch.sign({0}), {0})")  # sign(-0.0) = -0.0 as CasADi
_op("COPYSIGN", 2, "torch.copysign({0}, {1})")
_op("FLOOR", 1, "torch.floor({0})")
_op("CEIL", 1, "torch.ceil({0})")
_op("FMOD", 2, "torch.fmod({0}, {1})")
_op("REMAINDER", 2, "_remainder({0}, {1})")
_op("FMIN", 2, "torch.fmin({0}, {1})")
_op("FMAX", 2, "torch.fmax({0}, {1})")
# comparisons and logic (0.0 / 1.0 in the working dtype)
_op("LT", 2, "({0} < {1}).to(_dt)")
_op("LE", 2, "({0} <= {1}).to(_dt)")
_op("EQ", 2, "({0} == {1}).to(_dt)")
_op("NE", 2, "({0} != {1}).to(_dt)")
_op("NOT", 1, "({0} == 0).to(_dt)")
_op("AND", 2, "(({0} != 0) & ({1} != 0)).to(_dt)")
_op("OR", 2, "(({0} != 0) | ({1} != 0)).to(_dt)")
_op("IF_ELSE_ZERO", 2, "torch.where({0} != 0, {1}, _zero)")
# identities with side effects in CasADi (printing, lifting hints): value of the first operand
_op("PRINTME", 2, "{0}")
_op("LIFT", 2, "{0}")

#: ops whose torch function needs tensors (not Python floats) for constant operands
TENSOR_ARGS = frozenset(
    int(getattr(ca, "OP_" + n)) for n in
    ("ATAN2", "HYPOT", "COPYSIGN", "FMOD", "REMAINDER", "FMIN", "FMAX", "IF_ELSE_ZERO")
    if hasattr(ca, "OP_" + n))

# structural instructions of the SX algorithm, handled by the graph walk
OP_INPUT = int(ca.OP_INPUT)
OP_OUTPUT = int(ca.OP_OUTPUT)
OP_CONST = int(ca.OP_CONST)
OP_ASSIGN = int(ca.OP_ASSIGN)
OP_PARAMETER = int(ca.OP_PARAMETER)
OP_CALL = int(ca.OP_CALL)

#: CasADi's names of every op code, for error messages
OP_NAMES = {int(getattr(ca, k)): k[3:] for k in dir(ca) if k.startswith("OP_")}


def remainder(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """IEEE ``remainder(x, y) = x − n·y`` with ``n = round_half_even(x / y)``, exactly.

    The value is computed without rounding error: ``r = fmod(x, 2|y|)`` is exact and lies in
    (−2|y|, 2|y|); the quotient of ``x`` by ``|y|`` is then ``2q + r/|y|`` with an even part
    ``2q``, so at most one exact (Sterbenz) correction by ``|y|`` or ``2|y|`` gives the IEEE
    result with ties to even.  Derivatives are CasADi's: ∂/∂x = 1, ∂/∂y = −n.
    """
    ay = torch.abs(y)
    r = torch.fmod(x, 2.0 * ay)          # exact, sign of x
    ar = torch.abs(r)
    s = torch.sign(r)
    half, three_half = 0.5 * ay, 1.5 * ay
    val = torch.where(ar <= half, r,
                      torch.where(ar < three_half, r - s * ay, r - 2.0 * s * ay))
    # exact value (a - a == 0 exactly), CasADi's derivatives: those of x - n y, n held constant
    n = ((x - val) / y).detach().round()
    smooth = x - torch.where(n != 0, n * y, 0.0)   # 0·inf must not poison remainder(x, inf)
    return val.detach() + (smooth - smooth.detach())
