"""The transition monitor's model: a one-step dynamics model fit on nominal transitions.

"This state is unlike training" is the energy's question; "this world is unlike training" is
a question about transitions (PEDM, Haider et al. 2023; Danesh & Fern 2021). The model
predicts the next observation after an action as a Gaussian, ``s' ~ N(mean(s, a),
var(s, a))``, in one of three kinds (:func:`fit_dynamics` fits them all and keeps the
ridge model unless a learned one has the clearly higher held-out likelihood, recorded in the
file):

* :class:`QuadraticDynamics`, ``mean = s + W phi(s, a)``, ``phi(s, a) = [1, s, onehot(a),
  s_i s_j (i <= j), s (x) onehot(a)]``: a ridge regression on quadratic features (closed
  form, deterministic), with a constant variance. Where the world is smooth and nearly
  deterministic (CartPole) it predicts to float precision.
* :class:`EnsembleDynamics`: an ensemble of MLPs with a Gaussian head (PEDM's probabilistic
  ensemble), inputs and targets standardised per dimension, fit with torch at calibrate
  time; its variance depends on the state (contacts, velocity limits: Acrobot,
  LunarLander).
* :class:`HybridDynamics`: the ridge model with the ensemble fit on its residual (what the
  quadratic features cannot write: CartPole's trigonometry, Acrobot's coupled links), the
  ensemble's variance.

The residual ``z = (s' - mean) / sqrt(var)`` is whitened with its covariance on held-out
nominal runs: the monitor is calibrated against nominal noise, not against a perfect fit.
Two scores, higher = nominal:

* ``transition_score = -log(1 + |innovation|^2 / d)``, ``innovation = z L``, ``L L^T =
  Cov(z)^-1``: the one-step residual. The covariance is full, not diagonal: one noise
  source often moves several dimensions at once (a jittered push force moves the cart's and
  the pole's velocities together), and a diagonal one lets that shared noise drown a change
  that moves them in another ratio (gravity x5 under force jitter:
  ``docs/results/shifts.md``).
* ``observer_score``, the same form on the residual of a constant-gain state observer
  (Luenberger; observer-based residual generation, Frank 1990): the estimate follows the
  model, pulled towards each observation by a gain g,
  ``est_{t+1} = mean(est_t', a_t)`` with ``est_t' = est_t + g (s_t - est_t)``, and the
  residual is ``s_{t+1} - est_{t+1}`` (its own covariance, from the held-out runs). Iterating
  a learned model is not stable in every world (LunarLander's contacts), so g is the first
  of :data:`OBSERVER_GAINS` whose estimate never leaves the fit's range on the held-out
  runs, and at run time an estimate that does restarts from the next observation
  (:func:`~uaq_monitor.runtime.transition.bound_estimate`). White
  observation noise averages out along the estimate while a changed world (gravity, a stuck
  sensor) keeps pulling it away, so the observer catches what the one-step residual loses in
  sensor noise. It needs the stream's estimate, which
  :class:`uaq_monitor.runtime.transition.TransitionTrack` keeps.

Exported as its own ONNX graph: inputs ``obs`` [B, d] float32 (s, or the observer's
``est_t'``), ``action`` [B] int64, ``next_obs`` [B, d] float32; outputs ``pred_mean`` [B, d]
(predicted s'), ``pred_var`` [B, d] (its variance), ``transition_score`` [B],
``observer_score`` [B] and ``innovation`` [B, d] (the whitened one-step residual, N(0, I)
for nominal transitions: the alarm's whiteness scores); the same graph for both kinds, read
at run time by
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
    DYNAMICS_KINDS,
    INNOVATION_OUTPUT,
    METADATA_KEY,
    OBSERVER_OUTPUT,
    SCHEMA_VERSION,
    SCORE_OUTPUT,
    TAIL_OUTPUT,
    bound_estimate,
    difference_scale,
)

#: Ridge penalty on the (standardised) features.
RIDGE = 1e-3
#: Fraction of the transitions kept out of the fit to estimate the residual variance.
HELDOUT = 0.2
#: Fraction of the fit's transitions (whole runs) on which the learned model's training
#: keeps its best weights.
VALIDATION = 0.1
#: Shrinkage of the residual correlation towards the identity (keeps Sigma invertible).
COV_RIDGE = 1e-5
#: The observer's gains g (how far each step's estimate is pulled towards the observation),
#: tried in order on the held-out runs: the first whose estimate never diverges there is
#: kept. g = 1 is the one-step model itself (the estimate is the prediction from the
#: observation), stable wherever the one-step prediction is.
OBSERVER_GAINS = (0.3, 0.5, 0.7, 1.0)
#: The contact tail count (:class:`ContactTail`): at most MAX_FLAGS contact flags make its
#: modes (4 ** flags of them per action); a mode's own regression and its cells need
#: MODE_ROWS rows (thinner modes take their action's regression, or the pooled one, and have
#: no cells); the regressions' ridge penalty MODE_RIDGE is far below :data:`RIDGE`, so that a
#: mode the world fits to float precision keeps it. A residual below its mode's nominal
#: TAIL_QUANTILE on a dimension (or above 1 - TAIL_QUANTILE) exceeds that cell; a cell's
#: range is widened until no nominal run exceeds it TAIL_RUN times within TAIL_WINDOW steps.
MAX_FLAGS = 3
MODE_ROWS = 200
MODE_RIDGE = 1e-7
TAIL_QUANTILE = 0.001
TAIL_WINDOW = 25
TAIL_RUN = 3
#: The learned model: members, hidden units per layer (two layers), batch, the epochs
#: through the fit's rows and a cap on the optimiser's steps (calibration stays seconds).
ENSEMBLE_MEMBERS = 5
ENSEMBLE_HIDDEN = 128
ENSEMBLE_BATCH = 256
ENSEMBLE_EPOCHS = 30
ENSEMBLE_STEPS = 4000
#: Adam's learning rate, decayed to zero along the steps (cosine). 1e-3 held constant left
#: the members short of their fit at this budget (held-out log-likelihood per transition of
#: the ensemble, before -> after, with validation on whole runs: deterministic CartPole 33.8
#: -> 39.6, Acrobot 21.7 -> 28.0; LunarLander 40.0 -> 37.7, where the hybrid is the more
#: likely, 42.4).
ENSEMBLE_LR = 1e-2
#: ``auto`` keeps the ridge model unless the more likely learned model's (the ensemble's or
#: the hybrid's) held-out log-likelihood is higher by this much per transition (nats): the
#: simpler, deterministic model where they tie
#: (white noise dominates them all: DEXTER's ARNS Light CartPole, ridge 14.743, hybrid
#: 14.741, ensemble 14.738).
ENSEMBLE_MARGIN = 0.1


class _Dynamics(nn.Module):
    """The graph both models share: ``predict(obs, action) -> (mean [B, d], var [B, d])``
    (the predicted next observation and its per-dimension variance) and the scores of
    ``next_obs`` from the standardised residual ``z = (next_obs - mean) / sqrt(var)``:
    ``innovation = z L`` with ``L L^T`` the inverse covariance of z on held-out runs (its
    correlation and any scale the model's variance misses), the one-step score
    ``-log(1 + |innovation|^2 / d)`` and the observer's, the same on its own ``L``."""

    KIND = ""

    def __init__(self, obs_dim: int, n_actions: int) -> None:
        super().__init__()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        self.register_buffer("eye", torch.eye(self.n_actions))
        self.register_buffer("whiten", torch.eye(self.obs_dim))  # L, L L^T = Cov(z)^-1
        self.register_buffer("observer_whiten", torch.eye(self.obs_dim))  # the observer's L
        # the contact tail count (:class:`ContactTail`), set where the observation has
        # contact flags: the graph then has a ``tail_score`` output
        self.tail: nn.Module | None = None

    def predict(self, obs: torch.Tensor, action: torch.Tensor):
        raise NotImplementedError

    def forward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        mean, var = self.predict(obs, action)  # [B, d], [B, d]
        z = (next_obs - mean) * torch.rsqrt(var)
        innovation = z @ self.whiten  # [B, d]: N(0, I) for nominal transitions
        score = -torch.log1p(innovation.pow(2).mean(dim=1))  # [B], higher = nominal
        obs_score = -torch.log1p((z @ self.observer_whiten).pow(2).mean(dim=1))
        if self.tail is None:
            return mean, var, score, obs_score, innovation
        return mean, var, score, obs_score, innovation, self.tail(obs, action, next_obs)


class QuadraticDynamics(_Dynamics):
    """The ridge model: ``mean = obs + W phi(obs, action)``, a constant variance (the
    held-out residuals'); weights from :func:`fit_ridge`."""

    KIND = "quadratic-ridge-gaussian-fullcov"

    def __init__(self, obs_dim: int, n_actions: int) -> None:
        super().__init__(obs_dim, n_actions)
        iu = torch.triu_indices(self.obs_dim, self.obs_dim)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        n_feat = self.n_features()
        self.register_buffer("feat_mean", torch.zeros(n_feat))
        self.register_buffer("feat_scale", torch.ones(n_feat))
        self.linear = nn.Linear(n_feat, self.obs_dim)
        self.register_buffer("log_var", torch.zeros(self.obs_dim))  # residual variance, logged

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

    def predict(self, obs: torch.Tensor, action: torch.Tensor):
        mean = obs + self.linear(self.features(obs, action))
        return mean, self.log_var.exp().expand_as(mean)


class EnsembleDynamics(_Dynamics):
    """The learned model (PEDM, Haider et al. 2023; PETS, Chua et al. 2018): an ensemble of
    :data:`ENSEMBLE_MEMBERS` MLPs, each a Gaussian over the standardised change of the
    observation given the standardised observation and the one-hot action; the prediction
    is the mixture's mean and variance (the members' noise plus their disagreement). The
    members are batched in one set of weights [K, in, out]; weights from
    :func:`fit_ensemble`."""

    KIND = "mlp-ensemble-gaussian"

    def __init__(self, obs_dim: int, n_actions: int, members: int = 5, hidden: int = 128):
        super().__init__(obs_dim, n_actions)
        d, k = self.obs_dim, int(members)
        sizes = [d + self.n_actions, hidden, hidden, 2 * d]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            self.weights.append(nn.Parameter(torch.randn(k, fan_in, fan_out) / fan_in**0.5))
            self.biases.append(nn.Parameter(torch.zeros(k, 1, fan_out)))
        # soft bounds on the log-variance (PETS), learnt: far from the data it cannot run off
        self.max_log_var = nn.Parameter(torch.full((d,), 0.5))
        self.min_log_var = nn.Parameter(torch.full((d,), -10.0))
        for name in ("in_mean", "out_mean"):
            self.register_buffer(name, torch.zeros(d))
        for name in ("in_scale", "out_scale"):
            self.register_buffer(name, torch.ones(d))

    def members(self, obs: torch.Tensor, action: torch.Tensor):
        """Each member's standardised mean and log-variance of the change, [K, B, d] each;
        ``obs`` [B, d] or [K, B, d] (one batch per member, in training)."""
        x = torch.cat([(obs - self.in_mean) / self.in_scale, self.eye[action]], dim=-1)
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.matmul(x, w) + b
            if i < n - 1:
                x = torch.nn.functional.silu(x)
        mu, raw = x[..., : self.obs_dim], x[..., self.obs_dim :]
        lv = self.max_log_var - torch.nn.functional.softplus(self.max_log_var - raw)
        return mu, self.min_log_var + torch.nn.functional.softplus(lv - self.min_log_var)

    def predict(self, obs: torch.Tensor, action: torch.Tensor):
        mu, lv = self.members(obs, action)
        m = mu.mean(dim=0)
        v = lv.exp().mean(dim=0) + (mu - m).pow(2).mean(dim=0)
        return obs + self.out_mean + self.out_scale * m, v * self.out_scale.pow(2)


class HybridDynamics(_Dynamics):
    """The ridge model with the learned one on its residual: ``mean = ridge mean + the
    ensemble's predicted residual``, the ensemble's variance. The ridge part keeps what it
    writes to float precision (a position integrated from its velocity, CartPole's nearly
    linear swing); the ensemble learns the rest (CartPole's trigonometry, Acrobot's
    coupled links) and the state's own noise. Fit by :func:`fit_hybrid`."""

    KIND = "ridge-plus-mlp-ensemble-gaussian"

    def __init__(self, base: QuadraticDynamics, residual: EnsembleDynamics) -> None:
        super().__init__(base.obs_dim, base.n_actions)
        self.base, self.residual = base, residual

    def predict(self, obs: torch.Tensor, action: torch.Tensor):
        mean, _ = self.base.predict(obs, action)
        step, var = self.residual.predict(obs, action)  # obs + the predicted residual
        return mean + (step - obs), var


def flag_dims(x: np.ndarray, y: np.ndarray) -> list[int]:
    """The observation's contact flags: the dimensions whose nominal values are 0 and 1 only
    (both seen; LunarLander's leg contacts), at most :data:`MAX_FLAGS` of them."""
    both = np.concatenate([x, y])
    binary = [i for i in range(both.shape[1])
              if np.isin(both[:, i], (0.0, 1.0)).all()
              and len(np.unique(both[:, i])) == 2]  # fmt: skip
    return binary[:MAX_FLAGS]


class ContactTail(nn.Module):
    """The contact tail count: whether a transition's residuals leave the nominal range of
    its contact mode (``tail_score`` -1, else 0: higher = nominal; 0 for all but a few
    nominal steps in a thousand); the alarm's CUSUM counts such steps.

    A lander in free flight obeys gravity and its engines' impulses, whose dispersion is
    bounded; on the ground it obeys contacts. One model for both (the ridge or the ensemble
    of :func:`fit_dynamics`) spreads the contacts' scatter over flight, where a changed
    world (gravity x1.5, a weak engine, wind) then hides within one Gaussian scale. Here
    each mode, the action with the contact flags before and after the step
    (:func:`flag_dims`; a touch-down is its own mode), has its own ridge regression of the
    continuous dimensions' change on ``[c, c_i c_j (i <= j), 1]`` (:data:`MODE_RIDGE`: a
    mode the world fits to float precision keeps it), and each cell (contact-free mode: no
    flag on before or after the step; continuous dimension; side) the nominal
    :data:`TAIL_QUANTILE` (or 1 - it) of its residuals (on the ground the nominal residuals
    scatter in ways the flags do not tell, a lander sliding on a slope with both legs down,
    and those stretches set the alarm's threshold on nominal episodes: on LunarLander the
    99.5% quantile of the nominal sums was 9.9 counted steps with every mode's cells, 6.1
    with the contact-free ones, for the same counts under gravity x1.5); a
    step that exceeds a cell counts once, however many it exceeds (a crash exceeds them all
    at once; a changed gravity one at a time, step after step: on LunarLander the count of
    cells set the alarm's threshold on nominal crashes and caught gravity x1.5 at a median
    of 20 steps after the onset, the step indicator at 15.5, in a prototype). A cell whose
    nominal exceedances come in stretches (a regime the flags do not tell: a lander resting
    on its hull with both leg flags off) has its range widened past them
    (:func:`fit_contact_tail`): it still counts what lies beyond. A mode
    with fewer than :data:`MODE_ROWS` fit rows takes its action's regression (or the pooled
    one) and has no cells."""

    def __init__(self, obs_dim: int, n_actions: int, flags: list[int]) -> None:
        super().__init__()
        flags = [int(i) for i in flags]
        cont = [i for i in range(obs_dim) if i not in flags]
        self.flags, self.n_flags, self.n_actions = flags, len(flags), int(n_actions)
        self.n_modes = self.n_actions * 4 ** len(flags)
        self.register_buffer("flag_idx", torch.tensor(flags, dtype=torch.int64))
        self.register_buffer("cont_idx", torch.tensor(cont, dtype=torch.int64))
        self.register_buffer("bits", 2 ** torch.arange(len(flags), dtype=torch.int64))
        iu = torch.triu_indices(len(cont), len(cont))
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        n_feat = len(cont) + len(cont) * (len(cont) + 1) // 2
        self.register_buffer("feat_mean", torch.zeros(n_feat))
        self.register_buffer("feat_scale", torch.ones(n_feat))
        self.register_buffer("weight", torch.zeros(self.n_modes, n_feat + 1, len(cont)))
        for name in ("low", "high", "keep_low", "keep_high"):  # the cells, [modes, c]
            self.register_buffer(name, torch.zeros(self.n_modes, len(cont)))

    def mode(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        """The mode index [B] of each transition (:attr:`n_modes` of them)."""
        before = ((obs[:, self.flag_idx] > 0.5).long() * self.bits).sum(dim=1)
        after = ((next_obs[:, self.flag_idx] > 0.5).long() * self.bits).sum(dim=1)
        side = 2**self.n_flags
        return (action * side + before) * side + after

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """``[c, c_i c_j, 1]`` [B, F + 1], standardised with the fit's mean and scale."""
        c = obs[:, self.cont_idx]
        phi = torch.cat([c, c[:, self.iu0] * c[:, self.iu1]], dim=1)
        phi = (phi - self.feat_mean) / self.feat_scale
        return torch.cat([phi, torch.ones_like(phi[:, :1])], dim=1)

    def residual(self, obs, action, next_obs) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mode [B], residual [B, c])``: the continuous dimensions' change less the mode's
        regression."""
        m = self.mode(obs, action, next_obs)
        change = (next_obs - obs)[:, self.cont_idx]
        pred = torch.matmul(self.features(obs).unsqueeze(1), self.weight[m]).squeeze(1)
        return m, change - pred

    def forward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        m, r = self.residual(obs, action, next_obs)
        low = (r < self.low[m]).float() * self.keep_low[m]
        high = (r > self.high[m]).float() * self.keep_high[m]
        return -((low + high).sum(dim=1) > 0).float()


def _segments(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Index runs of consecutive transitions (next_obs[i] is obs[i + 1]): episodes, or the
    pieces of a replay buffer between its episode ends and its wrap-around."""
    cont = np.all(y[:-1] == x[1:], axis=1)
    cuts = np.flatnonzero(~cont) + 1
    return np.split(np.arange(len(x)), cuts)


def _heldout(segments: list[np.ndarray], n: int, seed: int,
             fraction: float = HELDOUT) -> np.ndarray:  # fmt: skip
    """A mask of about ``fraction`` of the transitions, taken as whole runs (the observer is
    run along them): random runs, or the tail of the only run."""
    held = np.zeros(n, bool)
    if len(segments) == 1:
        held[int((1.0 - fraction) * n) :] = True
        return held
    for i in np.random.default_rng(seed).permutation(len(segments)):
        if held.sum() >= fraction * n:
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


def observer_residuals(model: _Dynamics, x, a, y, gain: float,
                       bounds) -> tuple[np.ndarray, int]:  # fmt: skip
    """Standardised residuals [T, d] of the observer along one run of transitions, as the
    run time steps it (:meth:`~uaq_monitor.runtime.transition.TransitionMonitor.step_batch`):
    the estimate starts at obs[0], each step predicts from it pulled towards the
    observation, ``est' = mu(est + g (obs - est), a)``, and the residual is ``(next_obs -
    est') / sqrt(var)``; an estimate that diverges
    (:func:`~uaq_monitor.runtime.transition.bound_estimate`) restarts from the next
    observation. Returns the residuals of the steps that did not diverge and the number of
    restarts."""
    est = x[0].astype(np.float32)
    out, restarts = [], 0
    with torch.no_grad():
        for t in range(len(x)):
            blend = est + gain * (x[t] - est)
            mean, var = model.predict(torch.from_numpy(blend[None]), torch.from_numpy(a[t : t + 1]))
            mean, var = mean.numpy(), var.numpy()
            new, bad = bound_estimate(mean, bounds)
            if bad[0]:
                restarts += 1
                est = x[t + 1].astype(np.float32) if t + 1 < len(x) else est
                continue
            est = new[0]
            out.append((y[t] - est) / np.sqrt(var[0]))
    return np.array(out, float).reshape(-1, x.shape[1]), restarts


def choose_gain(model: _Dynamics, runs, bounds) -> tuple[float, np.ndarray, dict]:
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


def _std(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and scale (1 where a dimension does not vary)."""
    sd = v.std(axis=0)
    return v.mean(axis=0), np.where(sd > 1e-8, sd, 1.0)


def fit_ridge(x, a, y, n_actions: int, fit: np.ndarray) -> QuadraticDynamics:
    """The ridge model on the rows ``fit`` (a mask), its variance from the rows left out."""
    model = QuadraticDynamics(x.shape[1], n_actions)
    with torch.no_grad():
        phi_raw = model.features(torch.from_numpy(x), torch.from_numpy(a)).double().numpy()
    mean, scale = _std(phi_raw[fit])
    phi = np.c_[(phi_raw - mean) / scale, np.ones(len(x))]
    target = (y - x).astype(np.float64)
    f = phi[fit]
    w = _ridge_solve(f, target[fit], RIDGE)  # [F + 1, d]
    sd, _, _ = _whitening(target[~fit] - phi[~fit] @ w)
    with torch.no_grad():
        model.feat_mean.copy_(torch.from_numpy(mean))
        model.feat_scale.copy_(torch.from_numpy(scale))
        model.linear.weight.copy_(torch.from_numpy(w[:-1].T))
        model.linear.bias.copy_(torch.from_numpy(w[-1]))
        model.log_var.copy_(torch.from_numpy(2.0 * np.log(sd)))
    return model


def _ridge_solve(phi: np.ndarray, target: np.ndarray, ridge: float = MODE_RIDGE) -> np.ndarray:
    """Ridge weights [F + 1, d] of ``target`` on standardised features with a last column
    of ones (not penalised), penalty ``ridge`` per row (:data:`RIDGE` for the ridge model,
    :data:`MODE_RIDGE` for the contact tail's regressions)."""
    penalty = np.r_[np.ones(phi.shape[1] - 1), 0.0]
    gram = phi.T @ phi + ridge * len(phi) * np.diag(penalty)
    return np.linalg.solve(gram, phi.T @ target)


def _kth_in_windows(v: np.ndarray, w: int) -> np.ndarray:
    """The largest, over the ``w``-step windows of ``v`` [T, ...], of each window's
    :data:`TAIL_RUN`-th largest value ([...]; -inf where no window holds that many)."""
    win = np.lib.stride_tricks.sliding_window_view(v, w, axis=0)
    return (-np.partition(-win, TAIL_RUN - 1, axis=-1)[..., TAIL_RUN - 1]).max(axis=0)


def fit_contact_tail(
    x, a, y, n_actions: int, quantile_runs: list[tuple], selection_runs: list[tuple],
    flags: list[int] | None = None,
) -> tuple[ContactTail, dict[str, Any]] | None:  # fmt: skip
    """The :class:`ContactTail` of a world whose observation has contact flags
    (:func:`flag_dims` of the fit's transitions ``x, a, y``; None where it has none), and
    its record. Its regressions are fit on those transitions; each cell's nominal range on
    the transitions of ``quantile_runs`` (nominal runs, ``(obs, actions, next_obs)`` each, as
    deployed), widened where one of ``selection_runs`` (other such runs) would exceed it
    :data:`TAIL_RUN` times within :data:`TAIL_WINDOW` steps: to the :data:`TAIL_RUN`-th
    largest (smallest) of the cell's residuals in any such window (dropping those cells,
    as an earlier rule did, lost LunarLander's no-op horizontal-velocity cell, which the
    widening moves by 1.5%, and with it a wind blowing one way). ``flags``: the caller's
    :func:`flag_dims` of the same transitions, where it has them already."""
    flags = flag_dims(x, y) if flags is None else flags
    if not flags:
        return None
    tail = ContactTail(x.shape[1], n_actions, flags)
    with torch.no_grad():
        xt, at, yt = (torch.from_numpy(np.asarray(v)) for v in (x, a, y))
        modes = tail.mode(xt, at, yt).numpy()
        phi_raw = tail.features(xt)[:, :-1].double().numpy()  # unstandardised yet
    mean, scale = _std(phi_raw)
    phi = np.c_[(phi_raw - mean) / scale, np.ones(len(x))]
    target = (y - x)[:, tail.cont_idx.numpy()].astype(np.float64)
    per_action = 4**tail.n_flags
    pooled = _ridge_solve(phi, target)
    by_action = {}
    for act in range(n_actions):
        rows = a == act
        by_action[act] = (
            _ridge_solve(phi[rows], target[rows]) if rows.sum() >= MODE_ROWS else pooled
        )
    weight = np.stack([_ridge_solve(phi[modes == m], target[modes == m])
                       if (modes == m).sum() >= MODE_ROWS else by_action[m // per_action]
                       for m in range(tail.n_modes)])  # fmt: skip
    with torch.no_grad():
        tail.feat_mean.copy_(torch.from_numpy(mean))
        tail.feat_scale.copy_(torch.from_numpy(scale))
        tail.weight.copy_(torch.from_numpy(weight))

    def residuals(runs):
        out = []
        with torch.no_grad():
            for rx, ra, ry in runs:
                m, r = tail.residual(*(torch.from_numpy(np.asarray(v)) for v in (rx, ra, ry)))
                out.append((m.numpy(), r.double().numpy()))
        return out

    n_modes, c = tail.n_modes, len(tail.cont_idx)
    low, high = np.full((n_modes, c), -np.inf), np.full((n_modes, c), np.inf)
    ref = residuals(quantile_runs)
    m_ref = np.concatenate([m for m, _ in ref])
    r_ref = np.concatenate([r for _, r in ref])
    for m in np.unique(m_ref):
        rows = m_ref == m
        if rows.sum() >= MODE_ROWS:
            low[m], high[m] = np.quantile(r_ref[rows], [TAIL_QUANTILE, 1 - TAIL_QUANTILE], axis=0)
    # cells in the contact-free modes only (no flag on before or after the step): on the
    # ground the nominal residuals scatter in ways the flags do not tell (a lander sliding
    # on a slope with both legs down), which set the alarm's threshold on nominal episodes
    has = np.isfinite(low).all(axis=1) & (np.arange(n_modes) % per_action == 0)
    keep = np.repeat(has[:, None, None], c, axis=1).repeat(2, axis=2)
    q_low, q_high = low.copy(), high.copy()
    cells = np.flatnonzero(has)
    for mm, r in residuals(selection_runs):
        # each cell's range widened to what no selection run exceeds TAIL_RUN times within
        # TAIL_WINDOW steps: the TAIL_RUN-th largest (smallest) of the cell's residuals in
        # any window of the run, its other modes' steps left out
        if len(mm) < TAIL_RUN:  # too short to exceed any cell that often
            continue
        w = min(TAIL_WINDOW, len(mm))
        mine = mm[:, None] == cells[None, :]  # [T, cells]
        up = np.where(mine[..., None], r[:, None, :], -np.inf)  # [T, cells, c]
        down = np.where(mine[..., None], -r[:, None, :], -np.inf)
        high[cells] = np.maximum(high[cells], _kth_in_windows(up, w))
        low[cells] = np.minimum(low[cells], -_kth_in_windows(down, w))
    with torch.no_grad():
        tail.low.copy_(torch.from_numpy(np.where(has[:, None], low, 0.0)))
        tail.high.copy_(torch.from_numpy(np.where(has[:, None], high, 0.0)))
        tail.keep_low.copy_(torch.from_numpy(keep[..., 0].astype(np.float32)))
        tail.keep_high.copy_(torch.from_numpy(keep[..., 1].astype(np.float32)))
    record = {"flags": flags, "modes": n_modes, "modes_with_cells": int(has.sum()),
              "cells": int(has.sum()) * c * 2, "cells_counted": int(keep.sum()),
              "cells_widened": int((low[has] < q_low[has]).sum()
                                   + (high[has] > q_high[has]).sum()),
              "quantile": TAIL_QUANTILE, "window": TAIL_WINDOW, "run": TAIL_RUN,
              "mode_ridge": MODE_RIDGE, "fit_transitions": int(len(x)),
              "quantile_runs": len(quantile_runs),
              "selection_runs": len(selection_runs)}  # fmt: skip
    return tail.eval(), record


def fit_ensemble(x, a, y, n_actions: int, fit: np.ndarray, seed: int,
                 target: np.ndarray | None = None) -> EnsembleDynamics:  # fmt: skip
    """The learned model on the rows ``fit`` (a mask): inputs and targets standardised per
    dimension on them, each member trained on its own bootstrap batches by Gaussian
    likelihood (Adam), :data:`ENSEMBLE_STEPS` steps at most, keeping the weights with the
    best likelihood on whole runs of about a tenth of the rows kept for it (random rows
    of the same runs would not see a model that learns its training episodes instead of
    the world: on LunarLander four times the steps at lr 3e-3 took the held-out likelihood
    from 41.0 to 33.2). ``target``: what the members learn as the next observation (default ``y``;
    :func:`fit_hybrid`'s residual)."""
    rows = np.flatnonzero(fit)
    gen = np.random.default_rng(seed)
    val_mask = _heldout(_segments(x[rows], y[rows]), len(rows), seed, VALIDATION)
    val, train = rows[val_mask], rows[~val_mask]
    threads = torch.get_num_threads()
    try:  # a small model: one thread is several times faster than contended ones
        torch.set_num_threads(1)
        return _train_ensemble(x, a, y if target is None else target, n_actions, train, val,
                               gen, seed)  # fmt: skip
    finally:
        torch.set_num_threads(threads)


def fit_hybrid(x, a, y, n_actions: int, fit: np.ndarray, seed: int,
               base: QuadraticDynamics) -> HybridDynamics:  # fmt: skip
    """The ridge model ``base`` (:func:`fit_ridge` on the same rows) and the learned model
    fit, the same way as :func:`fit_ensemble`, on its residual ``next_obs - ridge mean``."""
    with torch.no_grad():
        mean, _ = base.predict(torch.from_numpy(x), torch.from_numpy(a))
    target = (x + (y - mean.numpy())).astype(np.float32)  # the ensemble's "next obs"
    residual = fit_ensemble(x, a, y, n_actions, fit, seed, target=target)
    return HybridDynamics(base, residual).eval()


def _train_ensemble(x, a, y, n_actions: int, train, val, gen, seed: int) -> EnsembleDynamics:
    d = x.shape[1]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = EnsembleDynamics(d, n_actions, ENSEMBLE_MEMBERS, ENSEMBLE_HIDDEN)
        with torch.no_grad():
            for buf, v in zip((model.in_mean, model.in_scale), _std(x[train]), strict=True):
                buf.copy_(torch.from_numpy(v.astype(np.float32)))
            for buf, v in zip((model.out_mean, model.out_scale), _std(y[train] - x[train]),
                              strict=True):  # fmt: skip
                buf.copy_(torch.from_numpy(v.astype(np.float32)))
        xt, at, yt = (torch.from_numpy(v) for v in (x, a, y))
        target = ((yt - xt) - model.out_mean) / model.out_scale

        def nll(idx: torch.Tensor) -> torch.Tensor:  # idx [K, B]
            mu, lv = model.members(xt[idx], at[idx])
            return ((mu - target[idx]).pow(2) * torch.exp(-lv) + lv).mean()

        opt = torch.optim.Adam(model.parameters(), lr=ENSEMBLE_LR, weight_decay=1e-5)
        steps = int(np.clip(ENSEMBLE_EPOCHS * len(train) / ENSEMBLE_BATCH, 500, ENSEMBLE_STEPS))
        decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        k = ENSEMBLE_MEMBERS
        val_idx = torch.from_numpy(np.tile(val, (k, 1)))
        best, best_state = float("inf"), None
        for step in range(steps):
            idx = torch.from_numpy(gen.choice(train, (k, ENSEMBLE_BATCH)))
            loss = nll(idx) + 0.01 * (model.max_log_var.sum() - model.min_log_var.sum())
            opt.zero_grad()
            loss.backward()
            opt.step()
            decay.step()
            if (step + 1) % 250 == 0 or step == steps - 1:
                with torch.no_grad():
                    v = float(nll(val_idx))
                if v < best:
                    best = v
                    best_state = {n: t.detach().clone() for n, t in model.state_dict().items()}
        model.load_state_dict(best_state)
    return model.eval()


def _standardised(model: _Dynamics, x, a, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(z [n, d], log var [n, d], mean [n, d])``: the residuals of the model's prediction
    over its standard deviation, its log-variance and the prediction."""
    with torch.no_grad():
        mean, var = model.predict(torch.from_numpy(x), torch.from_numpy(a))
    mean, var = mean.double().numpy(), var.double().numpy()
    return (y - mean) / np.sqrt(var), np.log(var), mean


def heldout_loglik(z: np.ndarray, log_var: np.ndarray, folds: list[np.ndarray]) -> float:
    """The mean Gaussian log-likelihood per transition of held-out rows (their standardised
    residuals ``z`` and log-variances, :func:`_standardised`) under the model as the monitor
    uses it (its variance, and the residuals' covariance from held-out rows): two-fold over
    ``folds`` (positions in those rows), the covariance from one, the likelihood on the
    other. What :func:`fit_dynamics` chooses the model by."""
    d = z.shape[1]
    total, n = 0.0, 0
    for i, test in enumerate(folds):
        other = np.concatenate([f for j, f in enumerate(folds) if j != i])
        _, _, whiten = _whitening(z[other])
        logdet = -2.0 * np.log(np.diag(whiten)).sum()  # log det Cov(z)
        maha = ((z[test] @ whiten) ** 2).sum(axis=1)
        ll = -0.5 * (d * np.log(2 * np.pi) + log_var[test].sum(axis=1) + logdet + maha)
        total, n = total + ll.sum(), n + len(test)
    return float(total / n)


def _folds(runs: list[np.ndarray]) -> list[np.ndarray]:
    """Two folds of the held-out rows: alternate runs, or the halves of the only one."""
    if len(runs) == 1:
        half = len(runs[0]) // 2
        return [runs[0][:half], runs[0][half:]]
    return [np.concatenate(runs[0::2]), np.concatenate(runs[1::2])]


def fit_dynamics(
    obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, n_actions: int, seed: int = 0,
    kind: str = "auto",
) -> tuple[_Dynamics, dict[str, Any]]:  # fmt: skip
    """Fit the model on nominal transitions (obs [n, d], actions [n], next_obs [n, d]), in
    the order they happened (consecutive transitions of an episode next to each other: the
    observer's residuals are measured along them). ``kind``: ``"ridge"``
    (:class:`QuadraticDynamics`), ``"ensemble"`` (:class:`EnsembleDynamics`), ``"hybrid"``
    (:class:`HybridDynamics`) or ``"auto"``: the three, and the more likely learned one where
    its held-out likelihood (:func:`heldout_loglik`) is higher than the ridge model's by more
    than :data:`ENSEMBLE_MARGIN`, else the ridge model; the
    residual covariances come from held-out runs of about :data:`HELDOUT` of the
    transitions. Returns the model and a record of the fit (the choice and each model's
    held-out likelihood in ``model_choice``)."""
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
    if kind not in DYNAMICS_KINDS:
        raise ConfigError(f"the dynamics model is one of {', '.join(DYNAMICS_KINDS)}; got {kind!r}")
    segments = _segments(x, y)
    held = _heldout(segments, len(x), seed)
    runs = [i[held[i]] for i in segments if held[i].any()]  # held-out runs (or a run's tail)
    hx, ha, hy = x[held], a[held], y[held]
    folds = [np.searchsorted(np.flatnonzero(held), f) for f in _folds(runs)]
    models: dict[str, _Dynamics] = {}
    if kind in ("auto", "ridge", "hybrid"):
        models["ridge"] = fit_ridge(x, a, y, n_actions, ~held)
    if kind in ("auto", "ensemble"):
        models["ensemble"] = fit_ensemble(x, a, y, n_actions, ~held, seed)
    if kind in ("auto", "hybrid"):
        models["hybrid"] = fit_hybrid(x, a, y, n_actions, ~held, seed, base=models["ridge"])
    if kind == "hybrid":
        del models["ridge"]  # its base only
    on_held = {k: _standardised(m, hx, ha, hy) for k, m in models.items()}
    lik = {k: heldout_loglik(z, lv, folds) for k, (z, lv, _) in on_held.items()}
    finite = {k: v if np.isfinite(v) else -np.inf for k, v in lik.items()}
    if kind == "auto":
        learned = max(("hybrid", "ensemble"), key=finite.__getitem__)
        chosen = learned if finite[learned] > finite["ridge"] + ENSEMBLE_MARGIN else "ridge"
    else:
        chosen = kind
    model = models[chosen]
    z, _, pred = on_held[chosen]
    _, corr, whiten = _whitening(z)
    with torch.no_grad():
        model.whiten.copy_(torch.from_numpy(whiten))
    bounds = observation_bounds(np.r_[x, y])
    bounds = (np.asarray(bounds["low"], np.float32), np.asarray(bounds["high"], np.float32))
    gain, obs_resid, trial = choose_gain(model, [(x[i], a[i], y[i]) for i in runs], bounds)
    obs_sd, obs_corr, obs_whiten = _whitening(obs_resid)
    with torch.no_grad():
        model.observer_whiten.copy_(torch.from_numpy(obs_whiten))
    resid = hy - pred
    record = {"kind": model.KIND,
              "model_choice": {"heldout_loglik": {k: round(v, 4) for k, v in lik.items()},
                               "chosen": chosen, "asked": kind,
                               "rule": "the more likely of the ensemble and the hybrid where its "
                                      "held-out log-likelihood per transition is higher than "
                                      f"ridge's by > {ENSEMBLE_MARGIN}, else ridge"},
              "n_transitions": int(len(x)), "n_heldout": int(held.sum()),
              "n_runs": len(segments), "residual_std": resid.std(axis=0).tolist(),
              "residual_corr": np.round(corr, 4).tolist(), "observer_gain": gain,
              "observer_gain_choice": trial, "observer_residual_std": obs_sd.tolist(),
              "estimate_bounds": [bounds[0].tolist(), bounds[1].tolist()],
              "change_scale": difference_scale(x, y).tolist(), "ridge": RIDGE,
              "cov_ridge": COV_RIDGE, "seed": seed}  # fmt: skip
    return model.eval(), record


def export_graph(model: nn.Module, out: str | Path, obs_dim: int, output_names: list[str],
                 meta: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """Write ``model`` (``forward(obs [B, d], action [B], next_obs [B, d])``) as a transition
    monitor's ONNX graph with its outputs ``output_names`` and ``meta`` under
    :data:`~uaq_monitor.runtime.transition.METADATA_KEY`, with the fields every such file
    has (the schema version, the score's output and direction, the package version);
    returns the metadata. The dynamics model's graph and the inverse-dynamics model's
    (:mod:`uaq_monitor.train.inverse`)."""
    onnx = require("onnx", "train")
    d = int(obs_dim)
    ex = (torch.zeros(1, d), torch.zeros(1, dtype=torch.int64), torch.zeros(1, d))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model, ex, str(out), dynamo=False, input_names=["obs", "action", "next_obs"],
            output_names=output_names, opset_version=17,
            dynamic_axes={k: {0: "batch"} for k in ["obs", "action", "next_obs", *output_names]},
        )  # fmt: skip
    meta = {
        "schema_version": SCHEMA_VERSION,
        **meta,
        "obs_dim": d,
        "score_output": SCORE_OUTPUT,
        "score_direction": "higher_is_in_distribution",
        "package_version": __version__,
    }
    m = onnx.load(str(out))
    entry = m.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, str(out))
    return meta


def export_dynamics(
    model: _Dynamics, out: str | Path, *, env_id: str | None, fit: dict[str, Any]
) -> dict[str, Any]:
    """Write ``model`` as an ONNX graph with its metadata; returns the metadata."""
    names = ["pred_mean", "pred_var", SCORE_OUTPUT, OBSERVER_OUTPUT, INNOVATION_OUTPUT]
    if model.tail is not None:
        names.append(TAIL_OUTPUT)
    meta = {
        "kind": model.KIND,
        "env_id": env_id,
        "n_actions": model.n_actions,
        "observer_output": OBSERVER_OUTPUT,
        "observer_gain": fit["observer_gain"],
        "estimate_bounds": fit["estimate_bounds"],
        "change_scale": fit.get("change_scale"),
        "innovation_output": INNOVATION_OUTPUT,
        "fit": fit,
    }
    return export_graph(model, out, model.obs_dim, names, meta)
