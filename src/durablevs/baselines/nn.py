"""Neural baselines of the DURableVS paper (Table I): multilayer perceptrons joints -> pixels.

Index letters: T samples, n joints, m features, c cameras; D = c * m * 2 network outputs.

=======  ==========================================  ==============
method   hidden layers                               activations
=======  ==========================================  ==============
nn1      200                                         tanh
nn2      200                                         relu
nn3      100, 50                                     tanh, relu
nn4      100, 50                                     relu, relu
=======  ==========================================  ==============

They are trained on exactly the pairs (q_t, pixels_t) the structured model learns from:

* inputs normalised by the training joints' mean and standard deviation; outputs by each output's mean
  over the samples that observe it, and one standard deviation per camera and image axis (so the loss
  stays proportional to the squared pixel error);
* masked mean squared error: unobserved features (NaN) contribute nothing;
* Adam, full batch, at most ``max_steps`` steps, early stopping on a validation split (``val_fraction``
  of the samples, at least one), keeping the weights with the lowest validation error;
* ``restarts`` random initialisations (seeded from ``seed``), trained together as one batched ensemble;
  the member with the lowest validation error is kept.

The model file uses the durablevs envelope with ``"kind": "nn"`` and every weight as plain lists; loading
it needs this module imported (it registers the kind with ``io.model_file.register_model_kind``). With 12 features in
2 cameras an MLP has D = 48 outputs: the paper's count of 2798 parameters for 50 hidden units is
6*50 + 50 + 50*48 + 48.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch
from torch import nn

from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.io.dataset import Dataset
from durablevs.io.model_file import FORMAT, VERSION, json_array, register_model_kind

log = logging.getLogger(__name__)

ARCHITECTURES = {
    "nn1": ((200,), ("tanh",)),
    "nn2": ((200,), ("relu",)),
    "nn3": ((100, 50), ("tanh", "relu")),
    "nn4": ((100, 50), ("relu", "relu")),
}
_ACT = {"tanh": nn.Tanh, "relu": nn.ReLU}
DTYPE = torch.float32  # tiny networks: float32 halves the training time; normalisation stays float64


class NNModel(nn.Module):
    """An MLP joints (T, n) -> pixels (T, c, m, 2), with its input/output normalisation as buffers."""

    def __init__(self, n: int, m: int, c: int, hidden, activations, *, method: str = "custom",
                 in_mean=None, in_std=None, out_mean=None, out_std=None, meta: dict | None = None):
        super().__init__()
        if len(hidden) != len(activations):
            raise DVSError(f"{len(hidden)} hidden layers but {len(activations)} activations")
        for a in activations:
            if a not in _ACT:
                raise DVSError(f"unknown activation {a!r}; expected one of {sorted(_ACT)}")
        self._n, self._m, self._c = int(n), int(m), int(c)
        self.hidden = tuple(int(h) for h in hidden)
        self.activations = tuple(activations)
        self.method = method
        D = 2 * m * c
        layers: list[nn.Module] = []
        w = n
        for h, a in zip(self.hidden, self.activations):
            layers += [nn.Linear(w, h, dtype=DTYPE), _ACT[a]()]
            w = h
        layers.append(nn.Linear(w, D, dtype=DTYPE))
        self.net = nn.Sequential(*layers)
        f = lambda x, size, fill: torch.as_tensor(np.full(size, fill) if x is None else np.asarray(x, np.float64))  # noqa: E731
        self.register_buffer("in_mean", f(in_mean, n, 0.0))
        self.register_buffer("in_std", f(in_std, n, 1.0))
        self.register_buffer("out_mean", f(out_mean, D, 0.0))
        self.register_buffer("out_std", f(out_std, D, 1.0))
        self.meta = dict(meta or {})

    n = property(lambda self: self._n)
    m = property(lambda self: self._m)
    c = property(lambda self: self._c)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def forward_normalised(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised inputs (T, n) -> normalised outputs (T, D), float32."""
        return self.net(x)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """q (..., n) -> uv (..., c, m, 2), float64."""
        x = ((q.to(torch.float64) - self.in_mean) / self.in_std).to(DTYPE)
        y = self.net(x).to(torch.float64) * self.out_std + self.out_mean
        return y.reshape(q.shape[:-1] + (self.c, self.m, 2))

    @torch.no_grad()
    def predict_np(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> uv (T, c, m, 2). A network has no notion of visibility: every feature is predicted."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.n:
            raise DVSError(f"joints must have shape (T, {self.n}) for this model, found {q.shape}")
        return self(torch.as_tensor(q)).numpy()

    def to_dict(self) -> dict:
        lin = [mod for mod in self.net if isinstance(mod, nn.Linear)]
        lst = lambda t: t.detach().cpu().to(torch.float64).numpy().tolist()  # noqa: E731
        return {
            "format": FORMAT, "version": VERSION, "kind": "nn",
            "n": self.n, "m": self.m, "c": self.c,
            "method": self.method, "hidden": list(self.hidden), "activations": list(self.activations),
            "normalisation": {"in_mean": lst(self.in_mean), "in_std": lst(self.in_std),
                              "out_mean": lst(self.out_mean), "out_std": lst(self.out_std)},
            "layers": [{"weight": lst(L.weight), "bias": lst(L.bias)} for L in lin],
            "meta": self.meta,
        }


def model_from_dict(obj: dict, path: str = "<model>") -> NNModel:
    """Inverse of ``NNModel.to_dict``; every shape is checked and named in the error."""
    try:
        n, m, c = int(obj["n"]), int(obj["m"]), int(obj["c"])
        hidden, acts = list(obj["hidden"]), list(obj["activations"])
        norm, layers = obj["normalisation"], obj["layers"]
    except (KeyError, TypeError, ValueError):
        raise DVSError(f"{path}: nn model file lacks n, m, c, hidden, activations, normalisation or layers") from None
    if min(n, m, c) < 1:
        raise DVSError(f"{path}: n, m, c must be >= 1, found {n}, {m}, {c}")
    D = 2 * m * c

    def arr(x, shape, what):
        return json_array(x, shape, path, what)

    try:
        model = NNModel(n, m, c, hidden, acts, method=str(obj.get("method", "custom")),
                        in_mean=arr(norm.get("in_mean"), (n,), "in_mean"),
                        in_std=arr(norm.get("in_std"), (n,), "in_std"),
                        out_mean=arr(norm.get("out_mean"), (D,), "out_mean"),
                        out_std=arr(norm.get("out_std"), (D,), "out_std"), meta=obj.get("meta") or {})
    except AttributeError:
        raise DVSError(f"{path}: 'normalisation' must be an object") from None
    lin = [mod for mod in model.net if isinstance(mod, nn.Linear)]
    if not isinstance(layers, list) or len(layers) != len(lin):
        raise DVSError(f"{path}: expected {len(lin)} layers for hidden sizes {hidden}, found "
                       f"{len(layers) if isinstance(layers, list) else type(layers).__name__}")
    with torch.no_grad():
        for i, (L, d) in enumerate(zip(lin, layers)):
            if not isinstance(d, dict):
                raise DVSError(f"{path}: layer {i} must be an object with 'weight' and 'bias'")
            L.weight.copy_(torch.as_tensor(arr(d.get("weight"), tuple(L.weight.shape), f"layer {i} weight")))
            L.bias.copy_(torch.as_tensor(arr(d.get("bias"), tuple(L.bias.shape), f"layer {i} bias")))
    return model


register_model_kind("nn", model_from_dict)


# ---------------------------------------------------------------------------------------------------
# training


def _normalisation(q: np.ndarray, y: np.ndarray, obs: np.ndarray, c: int, m: int):
    """q (T, n), y (T, D) with 0 where unobserved, obs (T, D) bool -> in_mean, in_std, out_mean, out_std."""
    in_mean = q.mean(0)
    in_std = np.maximum(q.std(0), 1e-3)
    cnt = obs.sum(0)
    # per camera and axis: mean / std over every observed value (fallback for never-observed features)
    yc = y.reshape(-1, c, m, 2)
    oc = obs.reshape(-1, c, m, 2)
    s1 = (yc * oc).sum((0, 2))
    s2 = (yc ** 2 * oc).sum((0, 2))
    nc = np.maximum(oc.sum((0, 2)), 1)
    cam_mean = s1 / nc
    cam_std = np.sqrt(np.maximum(s2 / nc - cam_mean ** 2, 1.0))  # (c, 2), at least 1 px
    fallback = np.broadcast_to(cam_mean[:, None, :], (c, m, 2)).reshape(-1)
    out_mean = np.where(cnt > 0, (y * obs).sum(0) / np.maximum(cnt, 1), fallback)
    out_std = np.broadcast_to(cam_std[:, None, :], (c, m, 2)).reshape(-1).copy()
    return in_mean, in_std, out_mean, out_std


def split_indices(T: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random train / validation split; at least one sample on each side (T >= 2)."""
    if T < 2:
        raise DVSError(f"a neural baseline needs at least 2 samples (one for validation), found {T}")
    k = int(round(val_fraction * T))
    k = min(max(k, 1), T - 1)
    perm = rng.permutation(T)
    return np.sort(perm[k:]), np.sort(perm[:k])


class _Ensemble(nn.Module):
    """R independent MLPs evaluated with batched matrix products: (R, T, n) -> (R, T, D).

    Adam acts element-wise, so training the R members together is exactly R independent trainings, at
    the cost of about one (the networks are far too small to keep a CPU busy)."""

    def __init__(self, R: int, n: int, hidden, activations, D: int):
        super().__init__()
        sizes = [n, *hidden, D]
        self.W = nn.ParameterList()
        self.b = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:]):
            # nn.Linear's default initialisation (Kaiming-uniform with a = sqrt(5)): U(-1/sqrt(a), 1/sqrt(a))
            k = 1.0 / np.sqrt(a)
            self.W.append(nn.Parameter(torch.empty(R, a, b, dtype=DTYPE).uniform_(-k, k)))
            self.b.append(nn.Parameter(torch.empty(R, 1, b, dtype=DTYPE).uniform_(-k, k)))
        self.acts = [torch.tanh if a == "tanh" else torch.relu for a in activations]

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        h = X
        for i, (W, b) in enumerate(zip(self.W, self.b)):
            h = torch.baddbmm(b, h, W)
            if i < len(self.acts):
                h = self.acts[i](h)
        return h

    def member_state(self, r: int) -> list:
        return [(W[r].detach().T.clone(), b[r, 0].detach().clone()) for W, b in zip(self.W, self.b)]


def train_nn(ds: Dataset, method: str = "nn1", seed: int = 0, *,
             hidden=None, activations=None, restarts: int = 4, max_steps: int = 2000, lr: float = 5e-3,
             weight_decay: float = 0.0, val_fraction: float = 0.2, eval_every: int = 10,
             patience: int = 200) -> tuple[NNModel, dict]:
    """Train one of the baselines (or a custom MLP: ``hidden``, ``activations``). Returns (model, info).

    ``restarts`` networks from different random initialisations are trained together; each stops
    ``patience`` steps after its best validation loss; the member with the lowest one is returned."""
    method = method.lower()
    if hidden is None:
        if method not in ARCHITECTURES:
            raise DVSError(f"unknown neural baseline {method!r}; expected one of {', '.join(ARCHITECTURES)}")
        hidden, activations = ARCHITECTURES[method]
    if ds.joints is None or ds.pixels is None:
        raise DVSError("a neural baseline needs 'joints' (T, n) and 'pixels' (T, c, m, 2)")
    if restarts < 1 or max_steps < 1:
        raise DVSError(f"restarts and max_steps must be >= 1, found {restarts} and {max_steps}")
    t0 = time.perf_counter()
    T, n, c, m = ds.T, ds.n, ds.c, ds.m
    D = 2 * c * m
    q = ds.joints.astype(np.float64)
    obs = np.repeat(ds.observed[..., None], 2, -1).reshape(T, -1)  # (T, D)
    y = np.nan_to_num(ds.pixels).reshape(T, -1)
    if not obs.any():
        raise DVSError("no feature is observed in any sample; nothing to learn from")
    rng = np.random.default_rng(seed)
    tr, va = split_indices(T, val_fraction, rng)
    in_mean, in_std, out_mean, out_std = _normalisation(q[tr], y[tr], obs[tr], c, m)
    X = torch.as_tensor((q - in_mean) / in_std, dtype=DTYPE)
    Y = torch.as_tensor(np.where(obs, (y - out_mean) / out_std, 0.0), dtype=DTYPE)
    M = torch.as_tensor(obs, dtype=DTYPE)
    R = restarts
    Xt, Yt, Mt = (a[tr].expand(R, -1, -1) for a in (X, Y, M))
    Xv, Yv, Mv = (a[va].expand(R, -1, -1) for a in (X, Y, M))
    nt, nv = float(M[tr].sum().clamp_min(1)), float(M[va].sum().clamp_min(1))
    torch.manual_seed(seed)
    ens = _Ensemble(R, n, hidden, activations, D)
    try:  # the fused CPU kernel is ~25% faster per step on these tiny tensors
        opt = torch.optim.Adam(ens.parameters(), lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        opt = torch.optim.Adam(ens.parameters(), lr=lr, weight_decay=weight_decay)
    best_v = np.full(R, np.inf)
    best_step = np.zeros(R, dtype=int)
    best_state: list = [None] * R
    active = np.ones(R, dtype=bool)
    step = 0
    for step in range(1, max_steps + 1):
        opt.zero_grad(set_to_none=True)
        # sum over members of each member's masked mean squared error: gradients stay independent
        loss = (((ens(Xt) - Yt) * Mt) ** 2).sum() / nt
        loss.backward()
        opt.step()
        if step % eval_every == 0 or step == max_steps:
            with torch.no_grad():
                v = ((((ens(Xv) - Yv) * Mv) ** 2).sum((1, 2)) / nv).numpy()
            for r in np.flatnonzero(active):
                if v[r] < best_v[r]:
                    best_v[r], best_step[r] = v[r], step
                    best_state[r] = ens.member_state(r)
                elif step - best_step[r] >= patience:
                    active[r] = False
            if not active.any():
                break
    r = int(np.argmin(best_v))
    model = NNModel(n, m, c, hidden, activations, method=method, in_mean=in_mean, in_std=in_std,
                    out_mean=out_mean, out_std=out_std)
    with torch.no_grad():
        for L, (W, b) in zip([mod for mod in model.net if isinstance(mod, nn.Linear)], best_state[r]):
            L.weight.copy_(W)
            L.bias.copy_(b)
    secs = time.perf_counter() - t0
    tr_err = error_stats(model.predict_np(q[tr]), ds.pixels[tr])
    va_err = error_stats(model.predict_np(q[va]), ds.pixels[va])
    info = {"method": method, "seconds": secs, "train_error": tr_err, "validation_error": va_err,
            "best_step": int(best_step[r]), "steps": step, "restarts": R, "restart_chosen": r,
            "train_samples": int(len(tr)), "validation_samples": int(len(va)),
            "num_parameters": model.num_parameters(), "hidden": list(hidden), "activations": list(activations),
            "n": n, "m": m, "c": c}
    model.meta = {k: info[k] for k in ("method", "seconds", "train_error", "validation_error", "best_step",
                                       "restarts", "train_samples", "validation_samples")} | {"seed": seed}
    log.info(f"{method}: {model.num_parameters()} parameters, {R} restarts, best at step {best_step[r]} of {step}, "
             f"{secs:.2f} s; validation error mean {va_err['mean']:.3f} px (train {tr_err['mean']:.3f} px)")
    return model, info


def learn_nn(ds: Dataset, method: str, seed: int = 0, **kw):
    """The ``dvs learn --method nn1..nn4`` entry point: (model, info dict)."""
    return train_nn(ds, method, seed, **kw)
