"""Run a deployed policy under the Guard, in-process.

* :class:`GuardedEnv` wraps an env: the action passed to ``step`` is the policy's choice for the
  current observation; the Guard scores that observation and, when it is OOD, the wrapper
  executes the fallback instead, or abstains (a configured no-op action, or ends the episode).
  ``info["uaq"]`` carries the decision.
* :class:`GuardedPolicy` is the same decision as a callable ``obs -> action`` for code that
  runs its own loop.
* :class:`GuardedVectorEnv` is the vector-env variant, one batched Guard call per step.

Each takes an optional ``metrics`` (``uaq_monitor.serve.metrics.Metrics.for_guard(guard)``,
extra ``serve``): the service's Prometheus metrics, counted in-process.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.guard import Guard

#: What to do on an OOD observation.
ON_OOD = ("fallback", "noop", "terminate")
#: What to do once the episode-level shift alarm fires: only report it in ``info``, take the
#: Guard's fallback from then on, or end the episode.
ON_ALARM = ("report", "fallback", "terminate")


#: No transition scored (the first step of an episode, or no dynamics model).
NO_TRANSITION: tuple[None, None] = (None, None)


def _uaq_info(
    d, requested: int, executed: int | None, transition=NO_TRANSITION, alarm=None
) -> dict[str, Any]:
    return {
        "energy": d.energy,
        "threshold": d.threshold,
        "in_distribution": d.in_distribution,
        "requested_action": requested,
        "executed_action": executed,
        "reason": d.reason,
        "transition_score": transition[0],
        "observer_score": transition[1],
        "alarm": alarm,
    }


def _check_mode(on_ood: str, guard: Guard, noop_action: int | None, n_actions: int) -> None:
    if on_ood not in ON_OOD:
        raise ConfigError(f"on_ood must be one of {ON_OOD}, got {on_ood!r}")
    if on_ood == "noop" and (noop_action is None or not 0 <= int(noop_action) < n_actions):
        raise ConfigError(
            f"on_ood='noop' needs noop_action in 0..{n_actions - 1}, got {noop_action!r}"
        )
    if on_ood == "fallback" and guard.on_ood != "fallback":
        raise ConfigError("on_ood='fallback' needs a Guard loaded with on_ood='fallback'")
    if guard.artifact.n_actions != n_actions:
        raise ConfigError(f"the model has {guard.artifact.n_actions} actions, the env {n_actions}")


class GuardedEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """An env whose ``step(action)`` runs ``action`` only when the current state is ID.

    Args:
        env: a gymnasium env with a Discrete action space and the model's observation shape.
        guard: a loaded :class:`~uaq_monitor.runtime.guard.Guard`.
        on_ood: 'fallback' (execute the Guard's fallback), 'noop' (execute ``noop_action``) or
            'terminate' (end the episode: ``truncated=True``, the env is not stepped).
        noop_action: the no-op action for ``on_ood='noop'``.
        on_alarm: with a calibration that carries the shift alarm: 'report' (``info`` only),
            'fallback' (the Guard's fallback for the rest of the episode) or 'terminate'.

    ``info["uaq"]``: energy, threshold, in_distribution, requested_action, executed_action
    (None when the episode was ended), reason, transition_score and observer_score (of the
    transition into the current observation; None on the first step or without a dynamics
    model; :mod:`uaq_monitor.train.dynamics`) and alarm (the
    episode-level shift alarm, latched; None without one). ``reset`` puts the decision for
    the first observation (with the Guard's own greedy action as ``requested_action``) in its
    info.
    """

    def __init__(
        self,
        env: gym.Env,
        guard: Guard,
        *,
        on_ood: str = "fallback",
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str = "report",
    ) -> None:
        if on_alarm not in ON_ALARM:
            raise ConfigError(f"on_alarm must be one of {ON_ALARM}, got {on_alarm!r}")
        if on_alarm == "fallback" and guard.on_ood != "fallback":
            raise ConfigError("on_alarm='fallback' needs a Guard loaded with on_ood='fallback'")
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ConfigError(f"GuardedEnv needs a Discrete action space, got {env.action_space}")
        shape = tuple(env.observation_space.shape or ())
        if shape != guard.artifact.obs_shape:
            raise ConfigError(
                f"the env observes shape {list(shape)}, the model expects "
                f"{list(guard.artifact.obs_shape)}"
            )
        _check_mode(on_ood, guard, noop_action, int(env.action_space.n))
        gym.utils.RecordConstructorArgs.__init__(
            self, guard=guard, on_ood=on_ood, noop_action=noop_action, on_alarm=on_alarm
        )
        gym.Wrapper.__init__(self, env)
        self.guard = guard
        self.metrics = metrics
        self.on_ood = on_ood
        self.noop_action = None if noop_action is None else int(noop_action)
        self._obs: Any = None
        # reset's decision on the first observation, reused by the first step: one
        # observation, one decision (the Guard's counts and the metrics agree)
        self._reset_decision = None
        self.on_alarm = on_alarm
        self.alarm = guard.new_alarm()  # this env's own stream of the shift alarm
        self._track = guard.new_track()  # and of the transition scores
        self._transition = NO_TRANSITION  # scores of the transition into self._obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._transition = NO_TRANSITION
        if self.alarm is not None:
            self.alarm.reset()
        if self._track is not None:
            self._track.reset()
        d = self._reset_decision = self.guard.decide(obs)
        info = dict(info)
        info["uaq"] = _uaq_info(d, d.requested_action, None, NO_TRANSITION, self._alarm_state())
        return obs, info

    def _alarm_state(self) -> bool | None:
        return None if self.alarm is None else self.alarm.fired

    def step(self, action):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        requested = int(action)
        d, self._reset_decision = self._reset_decision, None
        if d is None:
            d = self.guard.decide(self._obs)
        was_fired = self.alarm is not None and self.alarm.fired
        alarm = None
        if self.alarm is not None:
            alarm = self.alarm.update(d.energy, *self._transition)
        if self.metrics is not None:
            fb = self.on_ood == "fallback" and d.fallback_used
            self.metrics.observe_one(d.reason, d.energy, fb)
            self.metrics.observe_transition(self._transition[0], alarm and not was_fired,
                                            observer=self._transition[1])  # fmt: skip
        if alarm and self.on_alarm != "report":
            # the alarm overrides the per-state decision: the world changed
            executed = None if self.on_alarm == "terminate" else self.guard.fallback(self._obs)
        elif d.in_distribution:
            executed = requested
        elif self.on_ood == "fallback":
            executed = d.action
        elif self.on_ood == "noop":
            executed = self.noop_action
        else:
            executed = None
        if executed is None:  # ended (or a Guard that abstains): do not step the env
            info = {"uaq": _uaq_info(d, requested, None, self._transition, alarm)}
            return self._obs, 0.0, False, True, info
        obs, reward, terminated, truncated, info = self.env.step(executed)
        transition_in = self._transition
        if self._track is not None:
            self._transition = self._track.update(self._obs, executed, obs)
        self._obs = obs
        info = dict(info)
        info["uaq"] = _uaq_info(d, requested, executed, transition_in, alarm)
        return obs, reward, terminated, truncated, info


class GuardedPolicy:
    """``obs -> action``: ``policy(obs)`` when the Guard accepts obs, else the fallback.

    ``policy`` defaults to the model's own greedy action. ``on_ood='noop'`` returns
    ``noop_action``; 'fallback' the Guard's fallback. The last decision is kept in
    ``self.last`` (the same fields as ``info["uaq"]``). With a calibration that carries the
    shift alarm, consecutive calls are taken as one episode's consecutive observations (the
    transition from the last observation, after the returned action, to this one is scored):
    call :meth:`reset` when an episode starts. ``on_alarm``: 'report' or 'fallback'.
    """

    def __init__(
        self,
        guard: Guard,
        policy: Callable[[np.ndarray], int] | None = None,
        *,
        on_ood: str = "fallback",
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str = "report",
    ) -> None:
        if on_ood == "terminate" or on_alarm == "terminate":
            raise ConfigError("a policy cannot end the episode; use 'fallback' or 'noop'")
        if on_alarm not in ON_ALARM:
            raise ConfigError(f"on_alarm must be one of {ON_ALARM[:2]}, got {on_alarm!r}")
        if on_alarm == "fallback" and guard.on_ood != "fallback":
            raise ConfigError("on_alarm='fallback' needs a Guard loaded with on_ood='fallback'")
        _check_mode(on_ood, guard, noop_action, guard.artifact.n_actions)
        self.guard = guard
        self.policy = policy
        self.on_ood = on_ood
        self.noop_action = noop_action
        self.metrics = metrics
        self.on_alarm = on_alarm
        self.alarm = guard.new_alarm()
        self._track = guard.new_track()
        self.last: dict[str, Any] | None = None
        self._prev: tuple[np.ndarray, int] | None = None

    def reset(self) -> None:
        """A new episode: forget the last observation, reset the shift alarm."""
        self._prev = None
        if self.alarm is not None:
            self.alarm.reset()
        if self._track is not None:
            self._track.reset()

    def __call__(self, obs) -> int:
        d = self.guard.decide(obs)
        transition = NO_TRANSITION
        if self._prev is not None and self._track is not None:
            transition = self._track.update(*self._prev, obs)
        was_fired = self.alarm is not None and self.alarm.fired
        alarm = None if self.alarm is None else self.alarm.update(d.energy, *transition)
        if self.metrics is not None:
            fb = self.on_ood == "fallback" and d.fallback_used
            self.metrics.observe_one(d.reason, d.energy, fb)
            self.metrics.observe_transition(transition[0], bool(alarm) and not was_fired,
                                            observer=transition[1])  # fmt: skip
        requested = d.requested_action
        if self.policy is not None:
            requested = int(self.policy(obs))
        if alarm and self.on_alarm == "fallback":
            executed = self.guard.fallback(obs)
        elif d.in_distribution:
            executed = requested
        elif self.on_ood == "noop":
            executed = self.noop_action
        else:
            executed = d.action
        self.last = _uaq_info(d, requested, executed, transition, alarm)
        if executed is not None and np.all(np.isfinite(np.asarray(obs, dtype=np.float64))):
            self._prev = (np.asarray(obs, np.float32), int(executed))
        else:
            self._prev = None
        return executed


class GuardedVectorEnv(gym.vector.VectorWrapper):
    """Vector-env variant of :class:`GuardedEnv` ('fallback' or 'noop'), one batched Guard call
    per step. ``infos["uaq"]`` holds arrays over the sub-envs.

    With a calibration that carries the shift alarm, each sub-env has its own alarm stream:
    ``transition_score`` and ``observer_score`` (NaN where there is no transition: the first
    observation of an episode) and ``alarm`` (bool) are in ``infos["uaq"]``; ``on_alarm``
    'report' or 'fallback'.
    Sub-env episodes end and restart by gymnasium's autoreset (next-step or same-step mode).
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        guard: Guard,
        *,
        on_ood: str = "fallback",
        noop_action: int | None = None,
        metrics=None,
        on_alarm: str = "report",
    ) -> None:
        if on_alarm not in ON_ALARM[:2]:
            raise ConfigError(f"on_alarm must be one of {ON_ALARM[:2]}, got {on_alarm!r}")
        if on_alarm == "fallback" and guard.fallback_action is None:
            raise ConfigError("on_alarm='fallback' needs a Guard with a fallback_action")
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ConfigError(f"GuardedVectorEnv needs Discrete actions, got {space}")
        if on_ood == "terminate":
            raise ConfigError("GuardedVectorEnv supports on_ood='fallback' or 'noop'")
        _check_mode(on_ood, guard, noop_action, int(space.n))
        if on_ood == "fallback" and guard.fallback_action is None:
            # Every sub-env must get an action; a fallback policy that fails needs a backstop.
            raise ConfigError("GuardedVectorEnv with on_ood='fallback' needs a fallback_action")
        super().__init__(env)
        self.guard = guard
        self.on_ood = on_ood
        self.noop_action = noop_action
        self.metrics = metrics
        self.on_alarm = on_alarm
        self._obs: np.ndarray | None = None
        n = self.num_envs
        first = guard.new_alarm()
        self.alarms = None if first is None else [first, *(guard.new_alarm() for _ in range(n - 1))]
        self._transition = np.full(n, np.nan)  # scores of the transition into each obs
        self._observer = np.full(n, np.nan)
        self._estimate: np.ndarray | None = None  # the observer's, [n, d] (NaN: none yet)
        self._done = np.zeros(n, bool)  # the last step ended the sub-env's episode
        mode = getattr(env, "metadata", {}).get("autoreset_mode")
        self._same_step = str(mode).endswith("SAME_STEP")

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._transition[:] = np.nan
        self._observer[:] = np.nan
        self._estimate = None
        self._done[:] = False
        for a in self.alarms or []:
            a.reset()
        return obs, info

    def _update_alarms(self, energy: np.ndarray) -> np.ndarray | None:
        if self.alarms is None:
            return None
        fired = np.zeros(self.num_envs, bool)
        for i, a in enumerate(self.alarms):
            t, o = (None if np.isnan(v) else float(v)
                    for v in (self._transition[i], self._observer[i]))  # fmt: skip
            was = a.fired
            fired[i] = a.update(float(energy[i]), t, o)
            if self.metrics is not None:
                self.metrics.observe_transition(t, fired[i] and not was, observer=o)
        return fired

    def _after_step(self, prev: np.ndarray, executed, obs, terminated, truncated) -> None:
        """Score the transitions; restart the streams of sub-envs that start an episode."""
        done = np.asarray(terminated) | np.asarray(truncated)
        # next-step autoreset: a sub-env done last step returns its reset observation now;
        # same-step: a sub-env done now already returns the next episode's first observation
        fresh = done if self._same_step else self._done
        self._done = done
        if self.alarms is None or self.guard.transition is None:
            return
        x = np.asarray(prev, np.float32).reshape(self.num_envs, -1)
        y = np.asarray(obs, np.float32).reshape(self.num_envs, -1)
        ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1) & ~fresh
        self._transition[:] = np.nan
        self._observer[:] = np.nan
        est = np.full_like(x, np.nan) if self._estimate is None else self._estimate
        new_est = np.full_like(x, np.nan)  # streams without a transition start again
        if ok.any():
            one, obs_score, nxt = self.guard.transition.step_batch(est[ok], x[ok], executed[ok],
                                                                   y[ok])  # fmt: skip
            self._transition[ok] = one
            if obs_score is not None:
                self._observer[ok], new_est[ok] = obs_score, nxt
        self._estimate = new_est
        for i in np.flatnonzero(fresh):
            self.alarms[i].reset()

    def step(self, actions):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        requested = np.asarray(actions, dtype=np.int64)
        b = self.guard.decide_batch(self._obs)
        if self.metrics is not None:
            fb = b.fallback_used if self.on_ood == "fallback" else np.zeros(len(b), bool)
            self.metrics.observe(b.reason, b.energy, fb)
        executed = requested.copy()
        ood = ~b.in_distribution
        if self.on_ood == "noop":
            executed[ood] = self.noop_action
        else:
            executed[ood] = b.action[ood]
        fired = self._update_alarms(b.energy)
        transition_in, observer_in = self._transition.copy(), self._observer.copy()
        if fired is not None and self.on_alarm == "fallback":
            executed[fired] = self.guard.fallback_action
        prev = self._obs
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._obs = obs
        self._after_step(prev, executed, obs, terminated, truncated)
        info = dict(info)
        info["uaq"] = {
            "energy": b.energy,
            "threshold": b.threshold,
            "in_distribution": b.in_distribution,
            "requested_action": requested,
            "executed_action": executed,
            "reason": b.reason,
            "transition_score": transition_in,
            "observer_score": observer_in,
            "alarm": fired,
        }
        return obs, reward, terminated, truncated, info
