"""CasADi → PyTorch: translate a ``casadi.Function`` into straight-line torch code.

The translator has three parts:

1. the op table (:mod:`kkl_casadi.casadi_to_torch.ops`): one torch template per CasADi scalar op;
2. the graph walk (:func:`_walk`): reads the SX algorithm instruction by instruction
   (``instruction_id/input/output/constant``) and keeps, for every CasADi work register, the
   SSA name (or exact constant) it currently holds — CasADi reuses registers, SSA never does;
3. the converter (:func:`_generate` and :class:`TorchFunction`): emits readable Python source,
   compiles it once and wraps it in an ``nn.Module``.

Shapes: a CasADi column vector of length n ↔ a tensor ``(..., n)``; any other
``(r, c)`` matrix ↔ ``(..., r, c)``.  Leading dimensions broadcast across inputs; dtype and device
follow the inputs.  Sparse inputs are read through their sparsity pattern (nonzero k lives at
``(row[k], col[k])``), structural zeros of sparse outputs are written as zeros.  The generated
code is pure (no in-place writes), so autograd and ``torch.func`` (vmap, jvp, jacrev, jacfwd,
hessian) work to any order.
"""

from __future__ import annotations

import itertools
import linecache
import math
import re
from dataclasses import dataclass

import casadi as ca
import torch
from torch import nn

from ..errors import DataError, ExportError, InputTypeError
from .ops import (OP_ASSIGN, OP_CALL, OP_CONST, OP_INPUT, OP_NAMES, OP_OUTPUT, OP_PARAMETER,
                  OPS, TENSOR_ARGS, remainder)

__all__ = ["to_torch", "TorchFunction"]

_counter = itertools.count()


@dataclass(frozen=True)
class _Port:
    """Shape of one CasADi input/output and how its nonzeros map to tensor indices."""
    name: str
    nrow: int
    ncol: int
    rows: tuple[int, ...]
    cols: tuple[int, ...]

    @property
    def is_vector(self) -> bool:
        return self.ncol == 1

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.nrow,) if self.is_vector else (self.nrow, self.ncol)

    @property
    def dense(self) -> bool:
        return len(self.rows) == self.nrow * self.ncol

    def index(self, k: int) -> str:
        """Tensor index (after ``...``) of nonzero ``k``."""
        if self.is_vector:
            return str(self.rows[k])
        return f"{self.rows[k]}, {self.cols[k]}"


def _port(name: str, sp: ca.Sparsity) -> _Port:
    rows, cols = sp.get_triplet()
    return _Port(name, sp.size1(), sp.size2(), tuple(int(r) for r in rows),
                 tuple(int(c) for c in cols))


def _as_sx_function(fun: ca.Function) -> ca.Function:
    """Return an SX function equivalent to ``fun`` or raise :class:`ExportError`."""
    if not isinstance(fun, ca.Function):
        raise ExportError(f"to_torch expects a casadi.Function, got {type(fun).__name__}: "
                          "build one with casadi.Function(name, inputs, outputs)")
    if fun.is_a("SXFunction"):
        return fun
    if fun.is_a("MXFunction"):
        try:
            return fun.expand()
        except Exception as exc:  # noqa: BLE001 - CasADi raises RuntimeError with context
            raise ExportError(
                f"MX function {fun.name()!r} cannot be expanded to SX ({_one_line(exc)}); "
                "rebuild it from SX symbols, or from MX operations that expand()") from exc
    raise ExportError(
        f"function {fun.name()!r} is a {fun.class_name()}; only SX functions and MX functions "
        "that expand() can be exported: rebuild it from SX symbols")


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """The message of ``exc`` on one line (CasADi's span several), cut at ``limit`` chars."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit - 1] + "…"


def _literal(v: float) -> str:
    """Exact Python source of a float constant (``repr`` round-trips every double)."""
    if math.isnan(v):
        return "math.nan"
    if math.isinf(v):
        return "math.inf" if v > 0 else "-math.inf"
    return repr(float(v))


def _walk(fun: ca.Function, ins: list[_Port], outs: list[_Port]):
    """Walk the SX algorithm; return (code lines, output elements, constants, dependencies).

    Output elements are, per output, a list (nonzero order) of SSA names or float constants.
    """
    name = fun.name()
    if fun.has_free():
        raise ExportError(
            f"function {name!r} has free symbols {[str(s) for s in fun.free_sx()]}: make them "
            "inputs of the function (or substitute numeric values) before exporting")
    lines: list[str] = []
    reg: dict[int, object] = {}        # work register -> SSA name (str) or float constant
    deps: dict[str, frozenset] = {}     # SSA name -> indices of the inputs it depends on
    consts: list[float] = []            # constants that must be 0-d tensors (TENSOR_ARGS)
    out_elems: list[list] = [[None] * len(p.rows) for p in outs]

    def operand(w, tensor: bool) -> str:
        v = reg[w]
        if isinstance(v, str):
            return v
        if tensor:
            consts.append(v)
            return f"_k[{len(consts) - 1}]"
        return _literal(v)

    for k in range(fun.n_instructions()):
        op = int(fun.instruction_id(k))
        i_args = [int(a) for a in fun.instruction_input(k)]
        o_args = [int(a) for a in fun.instruction_output(k)]
        if op == OP_INPUT:
            i, nz = i_args
            v = f"v{k}"
            lines.append(f"{v} = x{i}[..., {ins[i].index(nz)}]")
            reg[o_args[0]] = v
            deps[v] = frozenset((i,))
        elif op == OP_OUTPUT:
            o, nz = o_args
            out_elems[o][nz] = reg[i_args[0]]
        elif op == OP_CONST:
            reg[o_args[0]] = float(fun.instruction_constant(k))
        elif op == OP_ASSIGN:
            reg[o_args[0]] = reg[i_args[0]]
        elif op == OP_PARAMETER:
            raise ExportError(f"function {name!r} has a free parameter (OP_PARAMETER) at "
                              f"instruction {k}: make it an input of the function")
        elif op == OP_CALL:
            raise ExportError(
                f"function {name!r} calls another function (OP_CALL at instruction {k}, e.g. "
                "from a never_inline function); rebuild it with the call inlined "
                "(default options) so the algorithm is scalar ops only")
        elif op in OPS:
            opname, arity, template = OPS[op]
            args = i_args[:arity]
            vals = [reg[a] for a in args]
            if all(not isinstance(v, str) for v in vals):
                # constant folding with the same template, in float64
                ns = {"torch": torch, "math": math, "_dt": torch.float64,
                      "_zero": torch.zeros((), dtype=torch.float64), "_remainder": remainder}
                targs = [f"_a{j}" for j in range(arity)]
                for j, v in enumerate(vals):
                    ns[f"_a{j}"] = torch.tensor(v, dtype=torch.float64)
                reg[o_args[0]] = float(eval(template.format(*targs), ns))  # noqa: S307
                continue
            tensor = op in TENSOR_ARGS
            v = f"v{k}"
            lines.append(f"{v} = " + template.format(*(operand(a, tensor) for a in args)))
            reg[o_args[0]] = v
            deps[v] = frozenset().union(*(deps[x] for x in vals if isinstance(x, str)))
        else:
            raise ExportError(
                f"function {name!r} uses CasADi op {OP_NAMES.get(op, op)} (code {op}) at "
                f"instruction {k}, which the torch exporter does not support: rewrite the "
                "expression without it")
    return lines, out_elems, consts, deps


_SSA = re.compile(r"\bv\d+\b")


def _free_dead(lines: list[str], keep: set[str]) -> list[str]:
    """Insert ``del`` after the last use of each SSA value (liveness).

    Straight-line code would otherwise keep every intermediate tensor alive until the function
    returns; freeing them lets the allocator reuse memory (large functions run much faster).
    Values needed by autograd stay alive through the graph regardless.
    """
    last: dict[str, int] = {}
    for i, ln in enumerate(lines):
        for name in _SSA.findall(ln.split(" = ", 1)[1]):
            last[name] = i
    dead_at: dict[int, list[str]] = {}
    for name, i in last.items():
        if name not in keep:
            dead_at.setdefault(i, []).append(name)
    out = []
    for i, ln in enumerate(lines):
        out.append(ln)
        if i in dead_at:
            out.append("del " + ", ".join(sorted(dead_at[i], key=lambda v: int(v[1:]))))
    return out


def _generate(fun: ca.Function, ins: list[_Port], outs: list[_Port]):
    """Generate the source of ``_fn(x0, ..., _k)`` returning a tuple of output tensors."""
    lines, out_elems, consts, deps = _walk(fun, ins, outs)
    all_in = frozenset(i for i, p in enumerate(ins) if p.rows)
    fname = "".join(ch if ch.isalnum() else "_" for ch in fun.name())
    src = [f"def {fname}({', '.join([f'x{i}' for i in range(len(ins))] + ['_k'])}):"]
    body = []
    if ins:
        lead = [f"x{i}.shape[:{-len(p.shape)}]" for i, p in enumerate(ins)]
        body.append(f"_shape = {lead[0]}")
        if len(lead) > 1:
            # torch.broadcast_shapes costs more than a small function's arithmetic: it is
            # only called when the leading shapes differ
            same = " and ".join(f"{e} == _shape" for e in lead[1:])
            body.append(f"if not ({same}):")
            body.append(f"    _shape = torch.broadcast_shapes({', '.join(lead)})")
        body.append("_dt, _dev = x0.dtype, x0.device")
    else:
        body.append("_shape, _dt, _dev = (), torch.get_default_dtype(), None")
    if any("_zero" in ln for ln in lines):
        body.append("_zero = torch.zeros((), dtype=_dt, device=_dev)")
    keep = {e for elems in out_elems for e in elems if isinstance(e, str)}
    body += _free_dead(lines, keep)
    ret = []
    for o, (port, elems) in enumerate(zip(outs, out_elems)):
        # elements in row-major dense order (structural zeros -> 0.0)
        dense: dict[tuple[int, int], object] = {}
        for nz, e in enumerate(elems):
            dense[(port.rows[nz], port.cols[nz])] = 0.0 if e is None else e
        flat = [dense.get((r, c), 0.0) for r in range(port.nrow) for c in range(port.ncol)]
        items = []
        for e in flat:
            if isinstance(e, str):
                items.append(e if deps[e] == all_in else f"{e}.expand(_shape)")
            else:
                items.append(f"torch.full(_shape, {_literal(e)}, dtype=_dt, device=_dev)")
        if not items:
            expr = f"torch.zeros(_shape + {port.shape!r}, dtype=_dt, device=_dev)"
        else:
            expr = f"torch.stack([{', '.join(items)}], dim=-1)"
            if not port.is_vector:
                expr += f".unflatten(-1, ({port.nrow}, {port.ncol}))"
        body.append(f"y{o} = {expr}")
        ret.append(f"y{o}")
    body.append(f"return ({', '.join(ret)}{',' if len(ret) == 1 else ''})")
    src += ["    " + b for b in body]
    return "\n".join(src) + "\n", fname, consts


class TorchFunction(nn.Module):
    """A ``casadi.Function`` translated to torch (see :func:`to_torch`).

    Attributes
    ----------
    source : str
        The generated Python source that runs on ``forward``.
    name : str
        The CasADi function's name.
    n_instructions : int
        Length of the SX algorithm that was translated.
    """

    def __init__(self, fun: ca.Function):
        super().__init__()
        sx = _as_sx_function(fun)
        self.name = fun.name()
        self._ins = [_port(sx.name_in(i), sx.sparsity_in(i)) for i in range(sx.n_in())]
        self._outs = [_port(sx.name_out(i), sx.sparsity_out(i)) for i in range(sx.n_out())]
        self.n_instructions = int(sx.n_instructions())
        self.source, fname, consts = _generate(sx, self._ins, self._outs)
        filename = f"<kkl_casadi.to_torch:{self.name}:{next(_counter)}>"
        linecache.cache[filename] = (len(self.source), None, self.source.splitlines(True),
                                     filename)
        ns = {"torch": torch, "math": math, "_remainder": remainder}
        exec(compile(self.source, filename, "exec"), ns)  # noqa: S102 - our own generated code
        self._fn = ns[fname]
        self._consts = tuple(consts)
        self._kcache: dict = {}

    @property
    def input_shapes(self) -> list[tuple[int, ...]]:
        """Trailing shape expected for each input."""
        return [p.shape for p in self._ins]

    @property
    def output_shapes(self) -> list[tuple[int, ...]]:
        """Trailing shape of each output."""
        return [p.shape for p in self._outs]

    def _k(self, dtype, device):
        key = (dtype, device)
        k = self._kcache.get(key)
        if k is None:
            k = tuple(torch.tensor(c, dtype=dtype, device=device) for c in self._consts)
            self._kcache[key] = k
        return k

    def forward(self, *xs: torch.Tensor):
        """Evaluate the function on one tensor per CasADi input.

        Raises
        ------
        DataError
            Wrong number of inputs, a wrong trailing shape, or inputs of different dtype or
            device.
        InputTypeError
            An input is not a floating ``torch.Tensor`` (also a ``TypeError``).
        """
        if len(xs) != len(self._ins):
            raise DataError(f"{self.name} takes {len(self._ins)} input(s) "
                            f"({[p.name for p in self._ins]}), got {len(xs)}: pass one tensor "
                            "per CasADi input, in order")
        for i, (x, p) in enumerate(zip(xs, self._ins)):
            if not isinstance(x, torch.Tensor):
                raise InputTypeError(f"{self.name}: input {i} ({p.name}) must be a torch.Tensor, "
                                     f"got {type(x).__name__}: convert it with "
                                     "torch.as_tensor(...)")
            nd = len(p.shape)
            if tuple(x.shape[x.dim() - nd:]) != p.shape or x.dim() < nd:
                raise DataError(
                    f"{self.name}: input {i} ({p.name}) must have trailing shape {p.shape} "
                    f"(CasADi {p.nrow}x{p.ncol}), got {tuple(x.shape)}: reshape it to "
                    f"(..., {', '.join(map(str, p.shape))})")
            if not x.is_floating_point():
                raise InputTypeError(f"{self.name}: input {i} ({p.name}) must be a floating "
                                     f"tensor (float32/float64), got {x.dtype}: convert it with "
                                     ".double() or .float()")
        if xs:
            dt, dev = xs[0].dtype, xs[0].device
            for i, x in enumerate(xs[1:], 1):
                if x.dtype != dt or x.device != dev:
                    raise DataError(f"{self.name}: all inputs must share dtype and device; "
                                    f"input 0 is {dt}/{dev}, input {i} is {x.dtype}/{x.device}: "
                                    "convert them with .to(dtype, device)")
        else:
            dt, dev = torch.get_default_dtype(), torch.device("cpu")
        out = self._fn(*xs, self._k(dt, dev))
        return out[0] if len(out) == 1 else out

    def extra_repr(self) -> str:
        ins = ", ".join(f"{p.name}{p.shape}" for p in self._ins)
        outs = ", ".join(f"{p.name}{p.shape}" for p in self._outs)
        return f"name={self.name!r}, inputs=[{ins}], outputs=[{outs}], " \
               f"n_instructions={self.n_instructions}"


def to_torch(fun: ca.Function) -> TorchFunction:
    """Translate a ``casadi.Function`` into a torch ``nn.Module``.

    Parameters
    ----------
    fun : casadi.Function
        An SX function, or an MX function that ``expand()`` s to one.  All its symbols must be
        inputs (no free symbols); only scalar ops (no ``OP_CALL``) may remain after expansion.

    Returns
    -------
    TorchFunction
        Call it with one tensor per CasADi input (a column vector of length n ↔ ``(..., n)``,
        an ``(r, c)`` matrix ↔ ``(..., r, c)``; leading dimensions broadcast).  It returns one
        tensor for a single output, a tuple otherwise; dtype and device follow the inputs.
        ``module.source`` shows the generated code.

    Raises
    ------
    ExportError
        (a :class:`~kkl_casadi.KKLError`, hence a ``ValueError``) naming the function and the
        offending op or symbol.  Calling the returned module with bad inputs raises
        :class:`~kkl_casadi.errors.DataError` or :class:`~kkl_casadi.errors.InputTypeError`.

    Examples
    --------
    >>> import casadi as ca, torch
    >>> x = ca.SX.sym("x", 2)
    >>> f = ca.Function("f", [x], [ca.vertcat(x[1], -ca.sin(x[0]))])
    >>> to_torch(f)(torch.zeros(5, 2, dtype=torch.float64)).shape
    torch.Size([5, 2])
    """
    return TorchFunction(fun)
