"""Greedy rollouts: the evaluation return and the in-distribution evaluation states.

The policy is any callable mapping a batch of observations [B, *obs_shape] to actions [B], so
the same code evaluates a torch network, an exported ONNX model or a guarded policy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]
#: Evaluation episodes of run seed s start at seed EVAL_SEED_OFFSET + s, apart from training.
EVAL_SEED_OFFSET = 1_000_000
#: The trainer's selection episodes (``TrainConfig.select_every``) of run seed s start at
#: SELECT_SEED_OFFSET + s: apart from training and from the evaluation that reports the pick.
SELECT_SEED_OFFSET = 3_000_000


@dataclass
class RolloutResult:
    """``states`` [T, *obs_shape]: every observation the policy acted on, in visit order;
    ``actions`` [T] the actions taken on them and ``next_states`` [T, *obs_shape] the
    observations that followed (the transitions, for the dynamics model)."""

    returns: list[float]
    lengths: list[int]
    states: np.ndarray
    seeds: list[int]
    actions: np.ndarray | None = None
    next_states: np.ndarray | None = None

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))


def plays_on(played: int, steps: int, episodes: int, min_steps: int = 0,
             max_episodes: int | None = None) -> bool:  # fmt: skip
    """Whether a rollout that has ``played`` episodes of ``steps`` steps in all plays another:
    until ``episodes``, then while fewer than ``min_steps`` steps, at most ``max_episodes``
    (:func:`rollout`; the dynamics fit's rule, ``benchmarks/shifts.py`` too)."""
    cap = math.inf if max_episodes is None else max_episodes
    return played < episodes or (steps < min_steps and played < cap)


def rollout(
    policy: Policy, env_id: str, episodes: int, seed: int, epsilon: float = 0.0,
    min_steps: int = 0, max_episodes: int | None = None,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> RolloutResult:  # fmt: skip
    """Run ``episodes`` greedy episodes; episode i is reset with seed ``seed + i``. With
    ``epsilon > 0`` that share of actions is uniformly random (seeded by ``seed``): wider
    coverage of the transitions, for fitting a dynamics model. ``min_steps``: go on with
    further episodes (seeds ``seed + episodes``, ...) until that many steps were played, at
    most ``max_episodes`` in all (short episodes: as many transitions as long ones give).
    ``keep``: what to keep of each observation (``states`` and ``next_states`` hold
    ``keep(obs)``; default the whole observation): a frame stack's last frames, say."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    n_actions = int(getattr(env.action_space, "n", 0))
    returns: list[float] = []
    lengths: list[int] = []
    states: list[np.ndarray] = []
    actions: list[int] = []
    nexts: list[np.ndarray] = []
    seeds: list[int] = []
    try:
        while plays_on(len(seeds), len(states), episodes, min_steps, max_episodes):
            ep_seed = seed + len(seeds)
            seeds.append(ep_seed)
            obs, _ = env.reset(seed=ep_seed)
            total, length, done = 0.0, 0, False
            while not done:
                states.append(np.asarray(obs) if keep is None else keep(obs))
                if epsilon > 0 and rng.random() < epsilon:
                    action = int(rng.integers(n_actions))
                else:
                    action = int(np.asarray(policy(np.asarray(obs)[None]))[0])
                obs, reward, terminated, truncated, _ = env.step(action)
                actions.append(action)
                nexts.append(np.asarray(obs) if keep is None else keep(obs))
                total += float(reward)
                length += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(length)
    finally:
        env.close()
    return RolloutResult(returns, lengths, np.stack(states), seeds, np.asarray(actions),
                         np.stack(nexts))  # fmt: skip


@dataclass
class GuardedEpisode:
    """One episode stepped by a :class:`~uaq_monitor.runtime.stream.GuardStream`: the record
    of every observation acted on, the return, and whether the stream ended it (nothing to
    execute: an abstaining step)."""

    records: list
    ret: float
    ended_by_guard: bool = False
    #: the observations acted on, one per record
    observations: list = field(default_factory=list)

    @property
    def length(self) -> int:
        return len(self.records)

    def column(self, name: str) -> np.ndarray:
        """One field of the records as float64 [T] (None -> NaN)."""
        return np.array([np.nan if (v := getattr(r, name)) is None else v for r in self.records],
                        dtype=float)  # fmt: skip

    def first_alarm(self) -> int | None:
        """The step at which the shift alarm fired, or None."""
        hits = [t for t, r in enumerate(self.records) if r.alarm]
        return hits[0] if hits else None


def guarded_episode(stream, env, seed: int | None, policy: Callable | None = None,
                    options: dict | None = None,
                    keep_observations: bool = True) -> GuardedEpisode:  # fmt: skip
    """Play one episode of ``env`` (reset with ``seed``) under ``stream``, exactly as
    :class:`~uaq_monitor.wrappers.GuardedEnv` does: each observation acted on is one
    ``stream.step(obs, policy(obs))`` (``policy`` None: the model's greedy action) and the
    record's ``executed_action`` is executed; a None ends the episode.
    ``keep_observations=False``: the episode keeps its records only."""
    obs, _ = env.reset(seed=seed, options=options)
    stream.reset()
    ep = GuardedEpisode([], 0.0)
    while obs is not None:
        rec = stream.step(obs, None if policy is None else int(policy(obs)))
        obs = _play(ep, rec, obs, env, keep_observations)
    return ep


def _play(ep: GuardedEpisode, rec, obs, env, keep: bool = True):
    """One guarded step of ``ep``: the record ``rec`` of ``obs`` kept (and ``obs`` where
    ``keep``) and its executed action executed on ``env``; the next observation, or None
    where the episode ends (nothing to execute: an abstaining step; or the env's end)."""
    ep.records.append(rec)
    if keep:
        ep.observations.append(obs)
    if rec.executed_action is None:
        ep.ended_by_guard = True
        return None
    obs, reward, terminated, truncated, _ = env.step(rec.executed_action)
    ep.ret += float(reward)
    return None if terminated or truncated else obs


def guarded_episodes(streams, make_env: Callable, seeds: list[int],
                     keep_observations: bool = True) -> list[GuardedEpisode]:  # fmt: skip
    """The episodes of :func:`guarded_episode`, one per seed (in their order), played side by
    side by ``streams`` (a :class:`~uaq_monitor.runtime.stream.GuardStreams` of width B:
    one batched Guard call and one batched transition call a step for B episodes, the same
    rule row by row) on an env of ``make_env()`` per row (B, or one per seed where fewer); a
    row whose episode ends (the env's end, or nothing to execute: an abstaining step) starts
    the next seed's. Once no seed is left, the streams of the finished rows (and of rows
    beyond the seeds) step their last observation again, read by no episode.
    ``keep_observations=False``: the episodes keep their records only (a hundred Pong games'
    frame stacks are 7 GB)."""
    if not seeds:
        return []
    envs = [make_env() for _ in range(min(streams.n, len(seeds)))]
    episodes: list[GuardedEpisode | None] = [None] * len(seeds)
    current: list[int | None] = [None] * streams.n  # the index into seeds each row plays
    obs: list = [None] * streams.n
    starts = np.zeros(streams.n, bool)
    queue = iter(range(len(seeds)))

    def start(row: int) -> None:
        i = next(queue, None)
        current[row] = i
        if i is not None:
            obs[row], _ = envs[row].reset(seed=seeds[i])
            episodes[i] = GuardedEpisode([], 0.0)
            starts[row] = True

    try:
        for row in range(streams.n):
            start(row)
            if current[row] is None:  # more rows than seeds: the first's observation
                obs[row] = obs[0]
        while any(i is not None for i in current):
            batch = streams.step(np.stack([np.asarray(o) for o in obs]), starts=starts)
            starts[:] = False
            for row, i in enumerate(current):
                if i is None:
                    continue
                nxt = _play(episodes[i], batch[row], obs[row], envs[row], keep_observations)
                if nxt is None:
                    start(row)
                else:
                    obs[row] = nxt
    finally:
        for env in envs:
            env.close()
    return episodes
