"""Run a deployed policy under the Guard, in-process.

* :class:`GuardedEnv` wraps an env: the action passed to ``step`` is the policy's choice for the
  current observation; the Guard scores that observation and the wrapper executes what the
  guarded step (:mod:`uaq_monitor.runtime.stream`) says: by default the policy's action until
  the episode-level shift alarm fires and the Guard's fallback after it, every per-state
  decision reported. ``info["uaq"]`` carries the step's record.
* :class:`GuardedPolicy` is the same decision as a callable ``obs -> action`` for code that
  runs its own loop.
* :class:`GuardedVectorEnv` is the vector-env variant, one batched Guard call per step.

All three are thin: the step itself is :class:`~uaq_monitor.runtime.stream.GuardStream`
(:class:`~uaq_monitor.runtime.stream.GuardStreams` for the vector env), the same one the
service, the demo, the benchmarks and ``uaq calibrate``'s rollouts step. ``on_ood`` /
``on_alarm``: what to execute on a per-state OOD decision / once the alarm fired; 'report'
for both is the shadow mode (nothing executed differs from the policy's action).

Each takes an optional ``metrics`` (``uaq_monitor.serve.metrics.Metrics.for_guard(guard)``,
extra ``serve``): the service's Prometheus metrics, counted in-process.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.runtime.stream import (
    DEFAULT_ON_OOD,
    GuardStream,
    GuardStreams,
    deployment_mismatch,
)

#: What to do on an OOD observation: report only (the default), execute the Guard's fallback,
#: a no-op action, or end the episode.
ON_OOD = ("report", "fallback", "noop", "terminate")
#: What to do once the episode-level shift alarm fires: only report it, take the Guard's
#: fallback from then on (the default where the Guard has one), or end the episode.
ON_ALARM = ("report", "fallback", "terminate")


def _stream_mode(mode: str | None, allowed: tuple[str, ...], what: str) -> str | None:
    """A wrapper's mode as the stream's: 'terminate' is the stream's 'abstain'."""
    if mode is not None and mode not in allowed:
        raise ConfigError(f"{what} must be one of {allowed}, got {mode!r}")
    return "abstain" if mode == "terminate" else mode


def _warn_mismatch(stream) -> None:
    message = deployment_mismatch(stream.guard, stream.on_ood)
    if message is not None:
        warnings.warn(message, UserWarning, stacklevel=3)


def _check_actions(guard: Guard, n_actions: int) -> None:
    if guard.artifact.n_actions != n_actions:
        raise ConfigError(f"the model has {guard.artifact.n_actions} actions, the env {n_actions}")


class GuardedEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """An env whose ``step(action)`` runs what the guarded step decides for the current state.

    Args:
        env: a gymnasium env with a Discrete action space and the model's observation shape.
        guard: a loaded :class:`~uaq_monitor.runtime.guard.Guard`.
        on_ood: on a per-state OOD decision: 'report' (default: ``info`` only), 'fallback'
            (execute the Guard's fallback), 'noop' (execute ``noop_action``) or 'terminate'
            (end the episode: ``truncated=True``, the env is not stepped).
        noop_action: the no-op action for ``on_ood='noop'``.
        on_alarm: once the calibration's shift alarm fired: 'fallback' (the Guard's fallback
            for the rest of the episode; the default where the Guard has a fallback),
            'report' (the default otherwise) or 'terminate'.

    ``info["uaq"]`` (:meth:`~uaq_monitor.runtime.stream.StepRecord.to_info`): energy,
    threshold, in_distribution, requested_action, executed_action (None when the episode was
    ended), fallback_used, reason, transition_score, observer_score and tail_score (of the
    transition into the current observation; None on the first step or without a dynamics
    model; the tail's without contact flags) and alarm (latched; None without one).
    ``reset`` puts the record of the first observation, with the model's own greedy action,
    in its info; the first ``step`` executes for that same observation (one observation, one
    decision).
    """

    def __init__(
        self,
        env: gym.Env,
        guard: Guard,
        *,
        on_ood: str = DEFAULT_ON_OOD,
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str | None = None,
    ) -> None:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ConfigError(f"GuardedEnv needs a Discrete action space, got {env.action_space}")
        shape = tuple(env.observation_space.shape or ())
        if shape != guard.artifact.obs_shape:
            raise ConfigError(
                f"the env observes shape {list(shape)}, the model expects "
                f"{list(guard.artifact.obs_shape)}"
            )
        _check_actions(guard, int(env.action_space.n))
        self.stream = GuardStream(
            guard,
            on_ood=_stream_mode(on_ood, ON_OOD, "on_ood"),
            on_alarm=_stream_mode(on_alarm, ON_ALARM, "on_alarm"),
            noop_action=noop_action,
            metrics=metrics,
        )
        _warn_mismatch(self.stream)
        gym.utils.RecordConstructorArgs.__init__(
            self, guard=guard, on_ood=on_ood, noop_action=noop_action, on_alarm=on_alarm
        )
        gym.Wrapper.__init__(self, env)
        self.guard = guard
        self.metrics = metrics
        self.on_ood = on_ood
        self.on_alarm = "terminate" if self.stream.on_alarm == "abstain" else self.stream.on_alarm
        self.noop_action = None if noop_action is None else int(noop_action)
        self._obs: Any = None
        self._seen = None  # reset's observation, observed for its info, not yet acted on

    @property
    def alarm(self) -> bool | None:
        """The episode's shift alarm (latched; None without one)."""
        return self.stream.state.fired if self.stream.has_alarm else None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.stream.reset()
        self._obs = obs
        self._seen = self.stream.observe(obs)
        info = dict(info)
        info["uaq"] = self._seen.to_info()
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        # reset's observation was observed for its info; the later ones when acted on
        seen, self._seen = self._seen, None
        if seen is None:
            seen = self.stream.observe(self._obs)
        record = self.stream.act(seen, int(action))
        if record.executed_action is None:  # ended (or nothing to execute): the env is not stepped
            return self._obs, 0.0, False, True, {"uaq": record.to_info()}
        obs, reward, terminated, truncated, info = self.env.step(record.executed_action)
        self._obs = obs
        info = dict(info)
        info["uaq"] = record.to_info()
        return obs, reward, terminated, truncated, info


class GuardedPolicy:
    """``obs -> action``: the guarded step for ``policy(obs)`` (by default the model's own
    greedy action), for code that runs its own loop.

    ``on_ood``: 'report' (default), 'fallback' or 'noop'; ``on_alarm``: 'fallback' (default
    where the Guard has a fallback) or 'report'. The last step's record is ``self.last`` (the
    fields of ``info["uaq"]``). Consecutive calls are one episode's consecutive observations
    (the transition from the last observation, after the returned action, to this one is
    scored): call :meth:`reset` when an episode starts. Returns None only where there is
    nothing to execute (the model could not act and the Guard has no fallback).
    """

    def __init__(
        self,
        guard: Guard,
        policy: Callable[[np.ndarray], int] | None = None,
        *,
        on_ood: str = DEFAULT_ON_OOD,
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str | None = None,
    ) -> None:
        if on_ood == "terminate" or on_alarm == "terminate":
            raise ConfigError("a policy cannot end the episode; use 'fallback', 'noop' or 'report'")
        self.stream = GuardStream(
            guard,
            on_ood=_stream_mode(on_ood, ON_OOD[:3], "on_ood"),
            on_alarm=_stream_mode(on_alarm, ON_ALARM[:2], "on_alarm"),
            noop_action=noop_action,
            metrics=metrics,
        )
        _warn_mismatch(self.stream)
        self.guard = guard
        self.policy = policy
        self.on_ood = on_ood
        self.on_alarm = self.stream.on_alarm
        self.noop_action = noop_action
        self.metrics = metrics
        self.last: dict[str, Any] | None = None

    @property
    def alarm(self) -> bool | None:
        """The episode's shift alarm (latched; None without one)."""
        return self.stream.state.fired if self.stream.has_alarm else None

    def reset(self) -> None:
        """A new episode: forget the last observation, reset the shift alarm."""
        self.stream.reset()

    def __call__(self, obs) -> int | None:
        requested = None if self.policy is None else int(self.policy(obs))
        record = self.stream.step(obs, requested)
        self.last = record.to_info()
        return record.executed_action


class GuardedVectorEnv(gym.vector.VectorWrapper):
    """Vector-env variant of :class:`GuardedEnv`, one batched guarded step per env step
    (:class:`~uaq_monitor.runtime.stream.GuardStreams`). ``infos["uaq"]`` holds the record's
    fields as arrays over the sub-envs (actions -1 and scores NaN where there are none).

    ``on_ood``: 'report' (default), 'fallback' or 'noop'; ``on_alarm``: 'fallback' (default
    where the Guard has a ``fallback_action``) or 'report'. Every sub-env must be stepped, so
    a fallback needs the Guard's ``fallback_action`` (the backstop of a fallback policy that
    fails). Each sub-env is its own stream, restarted by gymnasium's autoreset (next-step or
    same-step mode).
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        guard: Guard,
        *,
        on_ood: str = DEFAULT_ON_OOD,
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str | None = None,
    ) -> None:
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ConfigError(f"GuardedVectorEnv needs Discrete actions, got {space}")
        if on_ood == "terminate" or on_alarm == "terminate":
            raise ConfigError("GuardedVectorEnv cannot end one sub-env's episode; use "
                              "'fallback', 'noop' or 'report'")  # fmt: skip
        _check_actions(guard, int(space.n))
        if on_alarm is None:
            on_alarm = "fallback" if guard.fallback_action is not None else "report"
        if "fallback" in (on_ood, on_alarm) and guard.fallback_action is None:
            raise ConfigError("GuardedVectorEnv with a fallback needs a Guard with a "
                              "fallback_action (every sub-env must get an action)")  # fmt: skip
        super().__init__(env)
        self.streams = GuardStreams(
            guard,
            self.num_envs,
            on_ood=_stream_mode(on_ood, ON_OOD[:3], "on_ood"),
            on_alarm=_stream_mode(on_alarm, ON_ALARM[:2], "on_alarm"),
            noop_action=noop_action,
            metrics=metrics,
        )
        _warn_mismatch(self.streams)
        self.guard = guard
        self.on_ood = on_ood
        self.on_alarm = on_alarm
        self.noop_action = noop_action
        self.metrics = metrics
        self._obs: np.ndarray | None = None
        self._starts = np.ones(self.num_envs, bool)  # the current observation starts an episode
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        self._same_step = str(mode).endswith("SAME_STEP")
        self._done = np.zeros(self.num_envs, bool)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._starts[:] = True
        self._done[:] = False
        return obs, info

    def step(self, actions):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        record = self.streams.step(self._obs, np.asarray(actions, np.int64), starts=self._starts)
        obs, reward, terminated, truncated, info = self.env.step(record.executed_action)
        done = np.asarray(terminated) | np.asarray(truncated)
        # next-step autoreset: a sub-env done last step returns its reset observation now;
        # same-step: a sub-env done now already returns the next episode's first observation
        self._starts = done if self._same_step else self._done
        self._done = done
        self._obs = obs
        info = dict(info)
        info["uaq"] = record.to_info()
        return obs, reward, terminated, truncated, info
