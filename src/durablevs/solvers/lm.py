"""Levenberg-Marquardt with exact forward-mode Jacobians and a Schur complement for per-sample variables.

A problem has two kinds of variables:

* *global* variables (model parameters shared by all samples), dense, P free tangent coordinates;
* *block* variables with a leading sample axis T (end-effector poses, joints), k free coordinates each,
  where the residuals of sample t depend only on block t.

The residual function returns ``r (T, R)`` (one row per sample) and optionally a global residual
``r_g (G,)`` (priors / gauge terms on the globals). Because sample t depends only on block t, the
Jacobian with respect to *all* blocks is obtained by pushing the same k tangent directions through every
sample at once ("compressed" Jacobian, as in graph-colouring AD), so one forward-mode pass of P + k
directions gives everything, and the normal equations are reduced onto the globals by the Schur complement:
cost and memory grow linearly with T.

Manifold variables: ``kind="se3_right"`` is updated T <- T exp(delta) (perturbation in the body frame, for
T_world_ee and T_world_base), ``kind="se3_left"`` T <- exp(delta) T (for T_cam_world: perturbation in the
camera frame); each contributes 6 tangent columns ([translation, rotation]).
Damping follows Marquardt (diagonal of J^T J with a floor) and Nielsen's update rule
(Madsen, Nielsen & Tingleff, "Methods for non-linear least squares problems", 2004, sec. 3.2).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.func import jacfwd

from durablevs.core.geometry import make_T, se3_exp, skew
from durablevs.solvers.robust import RobustKernel

Tensor = torch.Tensor
# float64 entries of one chunk of per-sample Jacobians (t, R, P + K) on the fast path (~32 MB)
CHUNK_ELEMENTS = 1 << 22


@dataclass
class Var:
    """A variable: its value, its manifold kind and a mask of free tangent coordinates.

    euclid: tangent shape = value.shape. se3_*: value (..., 4, 4), tangent (..., 6).
    For block variables the leading axis of ``value`` is the sample axis and ``free`` has the shape of
    one sample's tangent (shared by all samples).
    """

    value: Tensor
    kind: str = "euclid"
    free: Tensor | None = None

    def tangent_shape(self, block: bool = False) -> tuple:
        shp = tuple(self.value.shape) if self.kind == "euclid" else tuple(self.value.shape[:-2]) + (6,)
        return shp[1:] if block else shp

    def selector(self, block: bool = False) -> Tensor:
        """(N_tangent, N_free) 0/1 matrix mapping free coordinates into the full tangent."""
        shp = self.tangent_shape(block)
        N = math.prod(shp)
        free = torch.ones(shp, dtype=torch.bool) if self.free is None else self.free.reshape(shp).bool()
        idx = torch.nonzero(free.reshape(-1)).reshape(-1)
        S = torch.zeros(N, idx.numel(), dtype=self.value.dtype)
        S[idx, torch.arange(idx.numel())] = 1.0
        return S

    def retract(self, delta: Tensor) -> Tensor:
        """delta has the tangent shape (broadcast over the sample axis for blocks)."""
        if self.kind == "euclid":
            return self.value + delta
        E = se3_exp(delta)
        if self.kind == "se3_right":
            return self.value @ E
        if self.kind == "se3_left":
            return E @ self.value
        raise ValueError(f"unknown variable kind {self.kind!r}")

    def retract_linear(self, delta: Tensor) -> Tensor:
        """First-order retraction: the same derivative at delta = 0 as ``retract``, without exp."""
        if self.kind == "euclid":
            return self.value + delta
        W = skew(delta[..., 3:])
        R, t = self.value[..., :3, :3], self.value[..., :3, 3]
        if self.kind == "se3_right":  # T (I + [delta]^)
            return make_T(R + R @ W, t + (R @ delta[..., :3, None])[..., 0])
        return make_T(R + W @ R, t + (W @ t[..., None])[..., 0] + delta[..., :3])  # (I + [delta]^) T


@dataclass
class LMResult:
    values: dict
    cost: float  # final robust cost (sum of rho over 2-D residuals, plus |r_g|^2)
    initial_cost: float
    iterations: int
    converged: bool
    reason: str
    history: list = field(default_factory=list)


ResidualFn = Callable[[dict], tuple]


def levenberg_marquardt(
    residual_fn: ResidualFn,
    globals_: dict[str, Var],
    blocks: dict[str, Var] | None = None,
    *,
    robust: RobustKernel | None = None,
    group: int = 2,
    max_iter: int = 100,
    ftol: float = 1e-10,
    gtol: float = 1e-12,
    xtol: float = 1e-12,
    lam0: float = 1e-3,
    min_diag: float = 1e-9,
    callback: Callable | None = None,
    jac_fn: Callable | None = None,
    prior_fn: Callable | None = None,
) -> LMResult:
    """Minimise sum_t rho(|r_t|) + |r_g|^2 over the free coordinates of ``globals_`` and ``blocks``.

    residual_fn(values: dict[name, Tensor]) -> (r (T, R), r_g (G,) or None); R must be a multiple of
    ``group`` (the robust kernel acts on each consecutive ``group`` of residuals, one image point).
    Returns the optimised values (the input Vars are updated in place too).

    Fast path: ``jac_fn(values) -> (J_globals, J_blocks)``, dicts of analytic Jacobians of ``r`` in full
    tangent coordinates, (T, R, *tangent_shape) for globals and (T, R, *block_tangent) for blocks, and
    ``prior_fn(values) -> r_g`` (the same r_g that residual_fn returns), whose small Jacobian is then taken
    by forward-mode autodiff. Without ``jac_fn`` everything is differentiated by ``torch.func.jacfwd``
    (the reference path; the two are tested against each other).
    """
    blocks = blocks or {}
    robust = robust or RobustKernel("l2")
    gsel = {k: v.selector(False) for k, v in globals_.items()}
    bsel = {k: v.selector(True) for k, v in blocks.items()}
    # the selectors' columns as indices: J @ S (S a 0/1 column selector) is the exact column gather J[..., idx]
    # (None: every coordinate free, no gather needed)
    gidx = {k: None if S.shape[0] == S.shape[1] else S.argmax(0) for k, S in gsel.items()}
    bidx = {k: None if S.shape[0] == S.shape[1] else S.argmax(0) for k, S in bsel.items()}
    P = sum(S.shape[1] for S in gsel.values())
    K = sum(S.shape[1] for S in bsel.values())
    dtype = next(iter({**globals_, **blocks}.values())).value.dtype

    def values_at(dg: Tensor, db: Tensor, batch_block: Tensor | None = None) -> dict:
        vals, off = {}, 0
        for k, var in globals_.items():
            S = gsel[k]
            d = (S @ dg[off: off + S.shape[1]]).reshape(var.tangent_shape())
            off += S.shape[1]
            vals[k] = var.retract(d)
        off = 0
        for k, var in blocks.items():
            S = bsel[k]
            if batch_block is None:  # one direction shared by all samples (Jacobian pass)
                d = (S @ db[off: off + S.shape[1]]).reshape(var.tangent_shape(True))
            else:  # a different step per sample: db (T, K)
                d = (batch_block[:, off: off + S.shape[1]] @ S.T).reshape((-1,) + var.tangent_shape(True))
            off += S.shape[1]
            vals[k] = var.retract(d)
        return vals

    def evaluate(vals):
        r, rg = residual_fn(vals)
        if rg is None:
            rg = torch.zeros(0, dtype=dtype)
        return r, rg

    def robust_cost(r, rg):
        Tn, R = r.shape
        e = r.reshape(Tn, R // group, group).norm(dim=-1)
        return float(robust.rho(e).sum() + (rg * rg).sum()), e

    zg = torch.zeros(P, dtype=dtype)
    zb = torch.zeros(K, dtype=dtype)
    r, rg = evaluate(values_at(zg, zb))
    cost, e = robust_cost(r, rg)
    initial_cost = cost
    lam, nu = lam0, 2.0
    history = [cost]
    reason, converged, it = "max_iter", False, 0

    def fun(dg, db):
        return evaluate(values_at(dg, db))

    def prior_at(dg):
        # priors depend on the globals only: retract those, take the blocks as they are
        vals, off = {k: v.value for k, v in blocks.items()}, 0
        for k, var in globals_.items():
            S = gsel[k]
            vals[k] = var.retract_linear((S @ dg[off: off + S.shape[1]]).reshape(var.tangent_shape()))
            off += S.shape[1]
        rgv = prior_fn(vals)
        return torch.zeros(0, dtype=dtype) if rgv is None else rgv

    # fast path: the per-sample Jacobians are built and reduced onto the normal equations a chunk of samples
    # at a time (jac_fn taking ``rows``), so no (T, R, P) array is held; the reference path is one chunk
    chunked = jac_fn is not None and "rows" in inspect.signature(jac_fn).parameters

    ref: dict = {}  # the reference path's prior Jacobian, from the same jacfwd as the data's

    def chunk_jacobians(rows: slice):
        """(Jr_g (t, R, P), Jr_b (t, R, K)) of the samples ``rows`` (all samples without ``chunked``)."""
        if jac_fn is None:
            (Jr_g, Jr_b), (ref["Jg_g"], _) = jacfwd(fun, argnums=(0, 1))(zg, zb)
            return Jr_g, Jr_b
        if chunked:
            vals = {k: v.value for k, v in globals_.items()} | {k: v.value[rows] for k, v in blocks.items()}
            Jgd, Jbd = jac_fn(vals, rows=rows)
        else:
            Jgd, Jbd = jac_fn({k: v.value for k, v in {**globals_, **blocks}.items()})
        Tc = int(r[rows].shape[0])
        R_ = r.shape[1]
        def gather(J, idx):
            J = J.reshape(Tc, R_, -1)
            return J if idx is None else J.index_select(-1, idx)

        empty = torch.zeros(Tc, R_, 0, dtype=dtype)
        Jr_g = torch.cat([gather(Jgd[k], gidx[k]) for k in globals_], -1) if P else empty
        Jr_b = torch.cat([gather(Jbd[k], bidx[k]) for k in blocks], -1) if K else empty
        return Jr_g, Jr_b

    def prior_jacobian():
        if jac_fn is None:
            return ref.pop("Jg_g") if "Jg_g" in ref else jacfwd(lambda dg: fun(dg, zb)[1])(zg)
        if prior_fn is not None and rg.numel():
            # few rows: reverse mode, batched over the rows (jacfwd cost ~35 ms a call in a fresh process)
            return torch.autograd.functional.jacobian(prior_at, zg, vectorize=True)
        return torch.zeros(rg.numel(), P, dtype=dtype)

    for it in range(1, max_iter + 1):
        Tn, R = r.shape
        # IRLS weights per 2-D residual
        w = robust.weight(e).repeat_interleave(group, dim=1).sqrt()  # (T, R)
        rw = r * w
        step_rows = max(1, Tn) if not chunked else max(1, CHUNK_ELEMENTS // max(1, R * (P + K)))
        # the normal equations of the data, sum over chunks of plain matrix products (torch.einsum's
        # contractions over (t, r) were ~1.4x slower): Vd (P, P), bd (P,), and per sample U (T, K, K),
        # W (T, K, P), bb (T, K)
        Vd = torch.zeros(P, P, dtype=dtype)
        bd = torch.zeros(P, dtype=dtype)
        U = torch.empty(Tn, K, K, dtype=dtype)
        W = torch.empty(Tn, K, P, dtype=dtype)
        bb = torch.empty(Tn, K, dtype=dtype)
        for lo in range(0, Tn, step_rows):
            rows = slice(lo, min(Tn, lo + step_rows))
            Jr_g, Jr_b = chunk_jacobians(rows)
            wc, rwc = w[rows, :, None], rw[rows]
            Jg = Jr_g * wc  # (t, R, P)
            Jf = Jg.reshape(Jg.shape[0] * R, P)  # the stacked rows
            Vd += Jf.T @ Jf
            bd += Jf.T @ rwc.reshape(-1)
            if K:
                Jb = Jr_b * wc  # (t, R, K)
                JbT = Jb.transpose(1, 2)  # (t, K, R)
                U[rows] = JbT @ Jb
                W[rows] = JbT @ Jg
                bb[rows] = (JbT @ rwc[..., None])[..., 0]
            del Jr_g, Jr_b, Jg, Jf
        Jg_g = prior_jacobian()
        V = Vd + Jg_g.T @ Jg_g
        bg = bd + Jg_g.T @ rg
        if K:
            gnorm = max(float(bg.abs().max()) if P else 0.0, float(bb.abs().max()))
        else:
            gnorm = float(bg.abs().max()) if P else 0.0
        if gnorm < gtol:
            reason, converged = "gradient", True
            break
        dV = torch.diagonal(V).clamp_min(min_diag * (float(torch.diagonal(V).max()) if P else 1.0) + 1e-30)
        if K:
            dU = torch.diagonal(U, dim1=-2, dim2=-1)
            dU = dU.clamp_min(min_diag * float(dU.max()) + 1e-30)
        accepted = False
        for _ in range(30):
            if K:
                Ud = U + torch.diag_embed(lam * dU)
                Lu = torch.linalg.cholesky(Ud)
                if P:
                    UiW = torch.cholesky_solve(W, Lu)  # (T, K, P)
                    Uib = torch.cholesky_solve(bb[..., None], Lu)[..., 0]
                    S = V + torch.diag(lam * dV) - W.reshape(Tn * K, P).T @ UiW.reshape(Tn * K, P)
                    rhs = -bg + W.reshape(Tn * K, P).T @ Uib.reshape(-1)
                    dg = torch.linalg.solve(S, rhs)
                    db = -(Uib + UiW @ dg)
                else:
                    dg = zg
                    db = -torch.cholesky_solve(bb[..., None], Lu)[..., 0]
            else:
                dg = torch.linalg.solve(V + torch.diag(lam * dV), -bg)
                db = None
            # predicted decrease of the (reweighted) quadratic model, from the normal equations: with J d the
            # change of the weighted data residuals, rw . J d = bd . dg + sum_t bb_t . db_t and |J d|^2 =
            # dg Vd dg + sum_t (2 db_t W_t dg + db_t U_t db_t)
            lin = bd @ dg
            quad = dg @ (Vd @ dg)
            if K:
                lin = lin + (bb * db).sum()
                quad = quad + (db * (2 * (W @ dg) + (U @ db[..., None])[..., 0])).sum()
            Jgd = Jg_g @ dg
            pred = -(2 * lin + quad + 2 * (rg * Jgd).sum() + (Jgd * Jgd).sum())
            new_vals = values_at(dg, zb, db if K else torch.zeros(Tn, 0, dtype=dtype)) if K else values_at(dg, zb)
            r_new, rg_new = evaluate(new_vals)
            cost_new, e_new = robust_cost(r_new, rg_new)
            rho = (cost - cost_new) / float(pred) if float(pred) > 0 else -1.0
            if math.isfinite(cost_new) and cost_new < cost and rho > 0:
                step = float(torch.cat([dg, db.reshape(-1)]).norm()) if K else float(dg.norm())
                for k, v in new_vals.items():
                    (globals_.get(k) or blocks[k]).value = v.detach()
                rel = (cost - cost_new) / max(cost, 1e-300)
                r, rg, cost, e = r_new, rg_new, cost_new, e_new
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted = True
                break
            lam *= nu
            nu *= 2.0
        history.append(cost)
        if callback is not None:
            callback(it, cost)
        if not accepted:
            reason, converged = "no_decrease", True
            break
        if rel < ftol:
            reason, converged = "ftol", True
            break
        if step < xtol:
            reason, converged = "xtol", True
            break
    vals = {k: v.value for k, v in {**globals_, **blocks}.items()}
    return LMResult(vals, cost, initial_cost, it, converged, reason, history)
