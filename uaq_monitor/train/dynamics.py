"""The transition monitor's model: a one-step dynamics model fit on nominal transitions.

"This state is unlike training" is the energy's question; "this world is unlike training" is
a question about transitions (PEDM, Haider et al. 2023; Danesh & Fern 2021). The model
predicts the change of the observation after an action,

    s' - s ~ N(mu(s, a), Sigma),   mu(s, a) = W phi(s, a),
    phi(s, a) = [1, s, onehot(a), s_i s_j (i <= j), s (x) onehot(a)],

a ridge regression on quadratic features (closed form, deterministic, fast to fit), with the
residual covariance Sigma estimated on held-out nominal transitions: the monitor is
calibrated against nominal noise, not against a perfect fit. Two scores, higher = nominal:

* ``transition_score = -log(1 + r^T Sigma^-1 r / d)``, ``r = s' - s - mu(s, a)``: the
  one-step residual. Sigma is full, not diagonal: one noise source often moves several
  dimensions at once (a jittered push force moves the cart's and the pole's velocities
  together), and a diagonal Sigma lets that shared noise drown a change that moves them in
  another ratio (gravity x5 under force jitter: ``docs/results/shifts.md``).
* ``observer_score``, the same form on the residual of a constant-gain state observer
  (Luenberger; observer-based residual generation, Frank 1990): the estimate follows the
  model, pulled towards each observation by a gain g,
  ``est_{t+1} = est_t' + mu(est_t', a_t)`` with ``est_t' = est_t + g (s_t - est_t)``, and the
  residual is ``s_{t+1} - est_{t+1}`` (its own Sigma, from the held-out runs). Iterating a
  learned model is not stable in every world (LunarLander's contacts), so g is the first of
  :data:`OBSERVER_GAINS` whose estimate never leaves the fit's range on the held-out runs,
  and at run time an estimate that does restarts from the next observation
  (:func:`~uaq_monitor.runtime.transition.bound_estimate`). White
  observation noise averages out along the estimate while a changed world (gravity, a stuck
  sensor) keeps pulling it away, so the observer catches what the one-step residual loses in
  sensor noise. It needs the stream's estimate, which
  :class:`uaq_monitor.runtime.transition.TransitionTrack` keeps.

Exported as its own ONNX graph: inputs ``obs`` [B, d] float32 (s, or the observer's
``est_t'``), ``action`` [B] int64, ``next_obs`` [B, d] float32; outputs ``pred_mean`` [B, d]
(predicted s'), ``pred_var`` [B, d] (diag Sigma), ``transition_score`` [B],
``observer_score`` [B] and ``innovation`` [B, d] (the whitened one-step residual
``L^T r``, N(0, I) for nominal transitions: the alarm's whiteness scores); read at run time by
:class:`uaq_monitor.runtime.transition.TransitionMonitor` (onnxruntime only).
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
from uaq_monitor.runtime.calibration import observation_bounds
from uaq_monitor.runtime.transition import (
    INNOVATION_OUTPUT,
    METADATA_KEY,
    OBSERVER_OUTPUT,
    SCHEMA_VERSION,
    SCORE_OUTPUT,
    bound_estimate,
)

#: Ridge penalty on the (standardised) features.
RIDGE = 1e-3
#: Fraction of the transitions kept out of the fit to estimate the residual variance.
HELDOUT = 0.2
#: Shrinkage of the residual correlation towards the identity (keeps Sigma invertible).
COV_RIDGE = 1e-5
#: The observer's gains g (how far each step's estimate is pulled towards the observation),
#: tried in order on the held-out runs: the first whose estimate never diverges there is
#: kept. g = 1 is the one-step model itself (the estimate is the prediction from the
#: observation), stable wherever the one-step prediction is.
OBSERVER_GAINS = (0.3, 0.5, 0.7, 1.0)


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
        self.register_buffer("log_var", torch.zeros(self.obs_dim))  # diag(Sigma), logged
        self.register_buffer("whiten", torch.eye(self.obs_dim))  # L, L L^T = Sigma^-1
        self.register_buffer("observer_whiten", torch.eye(self.obs_dim))  # the observer's L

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
        r = next_obs - mean  # [B, d]
        innovation = r @ self.whiten  # [B, d]: N(0, I) for nominal transitions
        score = -torch.log1p(innovation.pow(2).mean(dim=1))  # [B], higher = nominal
        obs_score = -torch.log1p((r @ self.observer_whiten).pow(2).mean(dim=1))
        return mean, var, score, obs_score, innovation


def _segments(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Index runs of consecutive transitions (next_obs[i] is obs[i + 1]): episodes, or the
    pieces of a replay buffer between its episode ends and its wrap-around."""
    cont = np.all(y[:-1] == x[1:], axis=1)
    cuts = np.flatnonzero(~cont) + 1
    return np.split(np.arange(len(x)), cuts)


def _heldout(segments: list[np.ndarray], n: int, seed: int) -> np.ndarray:
    """A mask of about :data:`HELDOUT` of the transitions, taken as whole runs (the observer
    is run along them): random runs, or the tail of the only run."""
    held = np.zeros(n, bool)
    if len(segments) == 1:
        held[int((1.0 - HELDOUT) * n) :] = True
        return held
    for i in np.random.default_rng(seed).permutation(len(segments)):
        if held.sum() >= HELDOUT * n:
            break
        held[segments[i]] = True
    return held


def _whitening(resid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual std [d], correlation [d, d] and L [d, d] with L L^T = Sigma^-1. Sigma gets a
    small relative ridge (:data:`COV_RIDGE`), so that a dimension the fit predicts exactly
    (a position integrated from its velocity) or two that move together stay invertible.
    No floor relative to the observation's scale: the exactness of such a dimension is what
    makes a sensor fault on it stand out (a floor of 1e-3 of the observation's std cost
    the paper's OOD states on deterministic CartPole 31 of 100 episodes,
    ``benchmarks/shifts.py``)."""
    d = resid.shape[1]
    sd = np.sqrt(np.maximum(resid.var(axis=0), 1e-12))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.corrcoef(resid.T) if len(resid) > 1 else np.eye(d)
    corr = np.nan_to_num(np.atleast_2d(corr), nan=0.0) * (1.0 - COV_RIDGE) + COV_RIDGE * np.eye(d)
    whiten = np.linalg.cholesky(np.linalg.inv(corr)) / sd[:, None]
    return sd, corr, whiten


def observer_residuals(model: QuadraticDynamics, x, a, y, gain: float,
                       bounds) -> tuple[np.ndarray, int]:  # fmt: skip
    """Residuals [T, d] of the observer along one run of transitions, as the run time steps
    it (:meth:`~uaq_monitor.runtime.transition.TransitionMonitor.step_batch`): the estimate
    starts at obs[0], each step predicts from it pulled towards the observation,
    ``est' = mu(est + g (obs - est), a)``, and the residual is ``next_obs - est'``; an
    estimate that diverges (:func:`~uaq_monitor.runtime.transition.bound_estimate`)
    restarts from the next observation. Returns the residuals of the steps that did not
    diverge and the number of restarts."""
    est = x[0].astype(np.float32)
    out, restarts = [], 0
    with torch.no_grad():
        for t in range(len(x)):
            blend = est + gain * (x[t] - est)
            pred = model(torch.from_numpy(blend[None]), torch.from_numpy(a[t : t + 1]),
                         torch.from_numpy(y[t : t + 1]))[0].numpy()  # fmt: skip
            new, bad = bound_estimate(pred, bounds)
            if bad[0]:
                restarts += 1
                est = x[t + 1].astype(np.float32) if t + 1 < len(x) else est
                continue
            est = new[0]
            out.append(y[t] - est)
    return np.array(out, float).reshape(-1, x.shape[1]), restarts


def choose_gain(model: QuadraticDynamics, runs, bounds) -> tuple[float, np.ndarray, dict]:
    """The first of :data:`OBSERVER_GAINS` whose estimate never diverges along the held-out
    ``runs`` (``(x, a, y)`` each), its residuals, and a record of the trial (the restarts of
    every gain tried)."""
    tried = {}
    for g in OBSERVER_GAINS:
        parts = [observer_residuals(model, x, a, y, g, bounds) for x, a, y in runs]
        resid = np.concatenate([r for r, _ in parts])
        restarts = sum(n for _, n in parts)
        tried[str(g)] = restarts
        if (restarts == 0 and np.isfinite(resid).all()) or g == OBSERVER_GAINS[-1]:
            reason = ("the smallest gain whose estimate never diverged on the held-out runs"
                      if restarts == 0 else "no gain was stable on the held-out runs: the "
                      "largest, with its restarts")  # fmt: skip
            return g, resid[np.isfinite(resid).all(axis=1)], {"restarts_by_gain": tried,
                                                              "reason": reason}  # fmt: skip
    raise AssertionError("unreachable")


def fit_dynamics(
    obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, n_actions: int, seed: int = 0
) -> tuple[QuadraticDynamics, dict[str, Any]]:
    """Fit the model on nominal transitions (obs [n, d], actions [n], next_obs [n, d]), in
    the order they happened (consecutive transitions of an episode next to each other: the
    observer's residuals are measured along them). The residual covariances come from held-out
    runs of about :data:`HELDOUT` of the transitions. Returns the model and a record of the
    fit."""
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
    segments = _segments(x, y)
    held = _heldout(segments, len(x), seed)
    with torch.no_grad():
        phi_raw = model.features(torch.from_numpy(x), torch.from_numpy(a)).double().numpy()
    mean = phi_raw[~held].mean(axis=0)
    scale = phi_raw[~held].std(axis=0)
    scale = np.where(scale > 1e-8, scale, 1.0)
    phi = np.c_[(phi_raw - mean) / scale, np.ones(len(x))]
    target = (y - x).astype(np.float64)
    f = phi[~held]
    gram = f.T @ f + RIDGE * len(f) * np.diag(np.r_[np.ones(phi.shape[1] - 1), 0.0])
    w = np.linalg.solve(gram, f.T @ target[~held])  # [F + 1, d]
    sd, corr, whiten = _whitening(target[held] - phi[held] @ w)
    with torch.no_grad():
        model.feat_mean.copy_(torch.from_numpy(mean))
        model.feat_scale.copy_(torch.from_numpy(scale))
        model.linear.weight.copy_(torch.from_numpy(w[:-1].T))
        model.linear.bias.copy_(torch.from_numpy(w[-1]))
        model.log_var.copy_(torch.from_numpy(2.0 * np.log(sd)))
        model.whiten.copy_(torch.from_numpy(whiten))
    bounds = observation_bounds(np.r_[x, y])
    bounds = (np.asarray(bounds["low"], np.float32), np.asarray(bounds["high"], np.float32))
    runs = [i[held[i]] for i in segments if held[i].any()]  # held-out runs (or a run's tail)
    gain, obs_resid, trial = choose_gain(model, [(x[i], a[i], y[i]) for i in runs], bounds)
    obs_sd, obs_corr, obs_whiten = _whitening(obs_resid)
    with torch.no_grad():
        model.observer_whiten.copy_(torch.from_numpy(obs_whiten))
    record = {"n_transitions": int(len(x)), "n_heldout": int(held.sum()),
              "n_runs": len(segments), "residual_std": sd.tolist(),
              "residual_corr": np.round(corr, 4).tolist(), "observer_gain": gain,
              "observer_gain_choice": trial, "observer_residual_std": obs_sd.tolist(),
              "estimate_bounds": [bounds[0].tolist(), bounds[1].tolist()], "ridge": RIDGE,
              "cov_ridge": COV_RIDGE, "seed": seed}  # fmt: skip
    return model.eval(), record


def export_dynamics(
    model: QuadraticDynamics, out: str | Path, *, env_id: str | None, fit: dict[str, Any]
) -> dict[str, Any]:
    """Write ``model`` as an ONNX graph with its metadata; returns the metadata."""
    onnx = require("onnx", "train")
    d, n_act = model.obs_dim, model.n_actions
    names = ["pred_mean", "pred_var", SCORE_OUTPUT, OBSERVER_OUTPUT, INNOVATION_OUTPUT]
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
        "kind": "quadratic-ridge-gaussian-fullcov",
        "env_id": env_id,
        "obs_dim": d,
        "n_actions": n_act,
        "score_output": SCORE_OUTPUT,
        "observer_output": OBSERVER_OUTPUT,
        "observer_gain": fit["observer_gain"],
        "estimate_bounds": fit["estimate_bounds"],
        "innovation_output": INNOVATION_OUTPUT,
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
