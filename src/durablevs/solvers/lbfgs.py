"""Reference solver: autograd + L-BFGS on the summed squared (robust) residual, as the DURableVS paper did.

Same interface as ``levenberg_marquardt`` so every stage can run with either; used by ``--method lbfgs``
and by the benchmarks. Variables are optimised in the tangent space at their starting value.
"""

from __future__ import annotations

import math

import torch

from durablevs.solvers.lm import LMResult, Var
from durablevs.solvers.robust import RobustKernel


def lbfgs_minimize(residual_fn, globals_: dict[str, Var], blocks: dict[str, Var] | None = None, *,
                   robust: RobustKernel | None = None, group: int = 2, max_iter: int = 2000,
                   ftol: float = 1e-10, callback=None, **_ignored) -> LMResult:
    """Minimise sum rho(|r|) + |r_g|^2 with torch.optim.LBFGS (strong Wolfe line search)."""
    blocks = blocks or {}
    robust = robust or RobustKernel("l2")
    allv = {**globals_, **blocks}
    deltas, masks = {}, {}
    for k, v in allv.items():
        shp = v.tangent_shape(False)
        deltas[k] = torch.zeros(shp, dtype=v.value.dtype, requires_grad=True)
        if v.free is None:
            masks[k] = torch.ones(shp, dtype=v.value.dtype)
        else:
            f = v.free.to(v.value.dtype)
            masks[k] = f.expand(shp) if k in blocks else f.reshape(shp)

    def cost_fn():
        vals = {k: v.retract(deltas[k] * masks[k]) for k, v in allv.items()}
        r, rg = residual_fn(vals)
        Tn, R = r.shape
        e2 = (r.reshape(Tn, R // group, group) ** 2).sum(-1)
        e = torch.sqrt(e2 + 1e-30) if robust.kind != "l2" else None
        c = (robust.rho(e) if e is not None else e2).sum()
        if rg is not None:
            c = c + (rg * rg).sum()
        return c

    opt = torch.optim.LBFGS(list(deltas.values()), lr=1.0, max_iter=max_iter, tolerance_grad=1e-12,
                            tolerance_change=ftol, history_size=20, line_search_fn="strong_wolfe")
    with torch.no_grad():
        c0 = float(cost_fn())
    calls = [0]

    def closure():
        opt.zero_grad()
        c = cost_fn()
        c.backward()
        calls[0] += 1
        return c

    opt.step(closure)
    with torch.no_grad():
        c1 = float(cost_fn())
        for k, v in allv.items():
            v.value = v.retract(deltas[k] * masks[k]).detach()
    state = opt.state[opt.param_groups[0]["params"][0]]
    its = int(state.get("n_iter", 0))
    vals = {k: v.value for k, v in allv.items()}
    final = c1 if math.isfinite(c1) else float("inf")
    return LMResult(vals, final, c0, its, True, f"lbfgs ({calls[0]} evaluations)", [c0, c1])
