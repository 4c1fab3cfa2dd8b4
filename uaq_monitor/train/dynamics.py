"""The transition monitor's model: a one-step dynamics model fit on nominal transitions.

"This state is unlike training" is the energy's question; "this world is unlike training" is
a question about transitions (PEDM, Haider et al. 2023; Danesh & Fern 2021). The model
predicts the change of the observation after an action,

    s' - s ~ N(mu(s, a), diag(sigma^2)),   mu(s, a) = W phi(s, a),
    phi(s, a) = [1, s, onehot(a), s_i s_j (i <= j), s (x) onehot(a)],

a ridge regression on quadratic features (closed form, deterministic, fast to fit), with one
residual variance per dimension estimated on held-out nominal transitions: the monitor is
calibrated against nominal noise, not against a perfect fit. Its score is

    transition_score = -log(1 + mean_d (s'_d - s_d - mu_d)^2 / sigma_d^2),

higher = the transition is like the nominal ones. Exported as its own ONNX graph (inputs
``obs`` [B, d] float32, ``action`` [B] int64, ``next_obs`` [B, d] float32; outputs
``pred_mean`` [B, d] (predicted s'), ``pred_var`` [B, d] and ``transition_score`` [B]), read
at run time by :class:`uaq_monitor.runtime.transition.TransitionMonitor` (onnxruntime only).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uaq_monitor import __version__
from uaq_monitor.errors import ConfigError, require
from uaq_monitor.runtime.transition import METADATA_KEY, SCHEMA_VERSION, SCORE_OUTPUT

#: Ridge penalty on the (standardised) features.
RIDGE = 1e-3
#: Fraction of the transitions kept out of the fit to estimate the residual variance.
HELDOUT = 0.2


class QuadraticDynamics(nn.Module):
    """``(obs [B, d], action [B]) -> predicted next obs [B, d]`` and its variance, plus the
    transition score of ``next_obs``; weights from :func:`fit_dynamics`."""

    def __init__(self, obs_dim: int, n_actions: int) -> None:
        super().__init__()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        iu = torch.triu_indices(self.obs_dim, self.obs_dim)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        n_feat = self.n_features()
        self.register_buffer("feat_mean", torch.zeros(n_feat))
        self.register_buffer("feat_scale", torch.ones(n_feat))
        self.register_buffer("eye", torch.eye(self.n_actions))
        self.linear = nn.Linear(n_feat, self.obs_dim)
        self.register_buffer("log_var", torch.zeros(self.obs_dim))

    def n_features(self) -> int:
        d, a = self.obs_dim, self.n_actions
        return d + a + d * (d + 1) // 2 + d * a

    def features(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """phi(s, a) [B, F], standardised with the fit's feature mean and scale."""
        onehot = self.eye[action]  # [B, A]
        quad = obs[:, self.iu0] * obs[:, self.iu1]  # [B, d (d + 1) / 2]
        cross = (obs.unsqueeze(2) * onehot.unsqueeze(1)).flatten(1)  # [B, d * A]
        phi = torch.cat([obs, onehot, quad, cross], dim=1)
        return (phi - self.feat_mean) / self.feat_scale

    def forward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        mean = obs + self.linear(self.features(obs, action))  # [B, d]
        var = self.log_var.exp().expand_as(mean)  # [B, d]
        z2 = (next_obs - mean).pow(2) / var
        score = -torch.log1p(z2.mean(dim=1))  # [B], higher = nominal
        return mean, var, score


def fit_dynamics(
    obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, n_actions: int, seed: int = 0
) -> tuple[QuadraticDynamics, dict[str, Any]]:
    """Fit the model on nominal transitions (obs [n, d], actions [n], next_obs [n, d]); the
    residual variances come from a held-out :data:`HELDOUT` split. Returns the model and a
    record of the fit."""
    x = np.asarray(obs, np.float32)
    a = np.asarray(actions, np.int64).reshape(-1)
    y = np.asarray(next_obs, np.float32)
    if x.ndim != 2 or y.shape != x.shape or a.shape[0] != x.shape[0]:
        raise ConfigError(
            f"transitions must be obs [n, d], actions [n], next_obs [n, d]; got {list(x.shape)},"
            f" {list(a.shape)}, {list(y.shape)}"
        )
    if len(x) < 50:
        raise ConfigError(f"the dynamics model needs at least 50 transitions, got {len(x)}")
    if a.min() < 0 or a.max() >= n_actions:
        raise ConfigError(f"actions must be in 0..{n_actions - 1}")
    model = QuadraticDynamics(x.shape[1], n_actions)
    perm = np.random.default_rng(seed).permutation(len(x))
    n_held = max(1, int(HELDOUT * len(x)))
    held, fit = perm[:n_held], perm[n_held:]
    with torch.no_grad():
        phi_raw = model.features(torch.from_numpy(x), torch.from_numpy(a)).double().numpy()
    mean = phi_raw[fit].mean(axis=0)
    scale = phi_raw[fit].std(axis=0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    phi = (phi_raw - mean) / scale
    target = (y - x).astype(np.float64)
    f = np.c_[phi[fit], np.ones(len(fit))]
    gram = f.T @ f + RIDGE * len(fit) * np.diag(np.r_[np.ones(phi.shape[1]), 0.0])
    w = np.linalg.solve(gram, f.T @ target[fit])  # [F + 1, d]
    resid = target[held] - np.c_[phi[held], np.ones(n_held)] @ w
    var = np.maximum(resid.var(axis=0), 1e-12)
    with torch.no_grad():
        model.feat_mean.copy_(torch.from_numpy(mean))
        model.feat_scale.copy_(torch.from_numpy(scale))
        model.linear.weight.copy_(torch.from_numpy(w[:-1].T))
        model.linear.bias.copy_(torch.from_numpy(w[-1]))
        model.log_var.copy_(torch.from_numpy(np.log(var)))
    record = {"n_transitions": int(len(x)), "n_heldout": int(n_held),
              "residual_std": np.sqrt(var).tolist(), "ridge": RIDGE, "seed": seed}  # fmt: skip
    return model.eval(), record


def export_dynamics(
    model: QuadraticDynamics, out: str | Path, *, env_id: str | None, fit: dict[str, Any]
) -> dict[str, Any]:
    """Write ``model`` as an ONNX graph with its metadata; returns the metadata."""
    onnx = require("onnx", "train")
    d, n_act = model.obs_dim, model.n_actions
    names = ["pred_mean", "pred_var", SCORE_OUTPUT]
    ex = (torch.zeros(1, d), torch.zeros(1, dtype=torch.int64), torch.zeros(1, d))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model, ex, str(out), dynamo=False, input_names=["obs", "action", "next_obs"],
            output_names=names, opset_version=17,
            dynamic_axes={k: {0: "batch"} for k in ["obs", "action", "next_obs", *names]},
        )  # fmt: skip
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": "quadratic-ridge-gaussian",
        "env_id": env_id,
        "obs_dim": d,
        "n_actions": n_act,
        "score_output": SCORE_OUTPUT,
        "score_direction": "higher_is_in_distribution",
        "fit": fit,
        "package_version": __version__,
    }
    m = onnx.load(str(out))
    entry = m.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, str(out))
    return meta
