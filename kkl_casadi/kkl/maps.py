"""The maps ``T̂`` and ``τ̂``: scaled tanh MLPs with an optional linear skip path.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from ..errors import ConfigError

Tensor = torch.Tensor


class ScaledMLP(nn.Module):
    """MLP with affine input/output scaling: ``y = c_out + s_out ⊙ (N(u) + W u)``,
    ``u = (x − c_in) / s_in``.

    ``N`` is a tanh MLP (smooth, so τ̂ has the three bounded derivatives of Assumption 3);
    ``W u`` is an optional linear skip path (``skip=True``, initialised at zero) so that an
    affine map — the exact T and τ of a linear plant — is representable exactly, and a
    nearly linear one needs the MLP only for its nonlinear part.  The scalings are buffers
    (saved in the state dict, not trained).
    """

    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int, *,
                 in_center, in_scale, out_center=None, out_scale=None,
                 generator: torch.Generator | None = None, dtype: torch.dtype | None = None,
                 skip: bool = False):
        super().__init__()
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if layers < 1 or hidden < 1:
            raise ConfigError(f"MLP needs layers >= 1 and hidden >= 1, got {layers}, {hidden}")
        dims = [n_in] + [hidden] * layers + [n_out]
        self.linears = nn.ModuleList()
        for a, b in itertools.pairwise(dims):
            lin = nn.Linear(a, b, dtype=dtype)
            with torch.no_grad():
                lin.weight.copy_(torch.randn(b, a, generator=generator, dtype=dtype)
                                 * math.sqrt(1.0 / a))
                lin.bias.zero_()
            self.linears.append(lin)
        self.skip = nn.Linear(n_in, n_out, bias=False, dtype=dtype) if skip else None
        if self.skip is not None:
            with torch.no_grad():
                self.skip.weight.zero_()

        def buf(v, n, default):
            t = torch.full((n,), default, dtype=dtype) if v is None else \
                torch.as_tensor(v, dtype=dtype).reshape(n).clone()
            return t

        self.register_buffer("in_center", buf(in_center, n_in, 0.0))
        self.register_buffer("in_scale", buf(in_scale, n_in, 1.0))
        self.register_buffer("out_center", buf(out_center, n_out, 0.0))
        self.register_buffer("out_scale", buf(out_scale, n_out, 1.0))
        if torch.any(self.in_scale <= 0) or torch.any(self.out_scale <= 0):
            raise ConfigError("MLP scalings must be positive")
        self.n_in, self.n_out, self.hidden, self.layers = n_in, n_out, hidden, layers

    def forward(self, x: Tensor) -> Tensor:
        u = (x - self.in_center) / self.in_scale
        v = u
        for lin in self.linears[:-1]:
            v = torch.tanh(lin(v))
        v = self.linears[-1](v)
        if self.skip is not None:
            v = v + self.skip(u)
        return self.out_center + self.out_scale * v
