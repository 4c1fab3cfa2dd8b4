"""Shift scenarios for any world: one registry per env, one wrapper for all of them.

A :class:`Scenario` is data: what it changes from the onset on, as up to three hooks (the
physics, switched on once; the observation, each step; the action, each step). The registry
:data:`SCENARIOS` maps an env id to its scenarios; :func:`make_shifted` builds the env with one
switched on at step ``onset`` (CartPole's keep their :class:`~uaq_monitor.envs.shifts.
ShiftedCartPole`, whose numbers the published tables hold).

Sensor faults follow Danesh & Fern 2021 (``modanesh/anomalous_rl_envs``, ``gym/anomalous_gym/
envs/*mod_env.py``) with their per-env parameters: a third of the sensors (at least one),
chosen per episode, read ``x + N(m, s^2)`` (*sensor-noise*), 0 (*sensor-shutdown*), ``c x``
(*sensor-calibration*) or ``x + t / r`` (*sensor-drift*, t the episode's step count); their
actuator fault (*actuator*, their "L2R wind"). The physics changes are each world's own.
``info["shift_active"]`` says whether the scenario is on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from uaq_monitor.envs import episode_rng, wrapper_rng


@dataclass(frozen=True)
class Scenario:
    """One shift: ``physics(base, rng) -> restore`` runs once at the onset (``base`` is the
    unwrapped env; ``restore``, a callable, undoes it at the next reset); ``observe(obs,
    ctx) -> obs`` and ``act(action, ctx) -> (action, undo)`` run at each step from the onset
    on (``undo``: None, or a callable run after the env's step)."""

    name: str
    kind: str
    doc: str
    physics: Callable[[Any, np.random.Generator], Callable[[], None]] | None = None
    observe: Callable[[np.ndarray, dict], np.ndarray] | None = None
    act: Callable[[int, dict], tuple[int, Callable | None]] | None = None


def _sensor_faults(noise: tuple[float, float], calibration: float, drift: float):
    """Danesh & Fern's four sensor faults with one env's parameters."""

    def on_sensors(f):
        def observe(obs, ctx):
            obs = np.array(obs, np.float32)
            s = ctx["sensors"]
            obs[s] = f(obs[s], ctx)
            return obs

        return observe

    m, sd = noise
    return (
        Scenario("sensor-noise", "sensor", f"a third of the sensors read x + N({m}, {sd}^2)",
                 observe=on_sensors(lambda x, c: x + c["rng"].normal(m, sd, x.shape))),
        Scenario("sensor-shutdown", "sensor", "a third of the sensors read 0",
                 observe=on_sensors(lambda x, c: np.zeros_like(x))),
        Scenario("sensor-calibration", "sensor", f"a third of the sensors read {calibration} x",
                 observe=on_sensors(lambda x, c: x * calibration)),
        Scenario("sensor-drift", "sensor", f"a third of the sensors read x + t / {drift:g}",
                 observe=on_sensors(lambda x, c: x + c["t"] / drift)),
    )  # fmt: skip


def _set_attrs(base, values: dict[str, Any]) -> Callable[[], None]:
    """Set attributes of ``base``; returns the callable that puts the old values back."""
    old = {k: getattr(base, k) for k in values}
    for k, v in values.items():
        setattr(base, k, v)

    def restore() -> None:
        for k, v in old.items():
            setattr(base, k, v)

    return restore


def _scale(**factors: float):
    """A physics change: each attribute of the unwrapped env times its factor."""
    return lambda base, rng: _set_attrs(base, {k: getattr(base, k) * f
                                               for k, f in factors.items()})  # fmt: skip


def _set(**values: Any):
    return lambda base, rng: _set_attrs(base, values)


def _replace(actions: dict[int, int], p: float):
    """An actuator fault: action a becomes ``actions[a]`` with probability p."""

    def act(action, ctx):
        a = int(action)
        if a in actions and ctx["rng"].random() < p:
            return actions[a], None
        return a, None

    return act


def _acrobot_l2r(action, ctx):
    # Danesh & Fern's Acrobot wind: with probability 3/4 the torque is one unit higher
    base = ctx["base"]
    if ctx["rng"].random() >= 0.75:
        return int(action), None
    torques = list(base.AVAIL_TORQUE)
    base.AVAIL_TORQUE = [t + 1.0 for t in torques]

    def undo():
        base.AVAIL_TORQUE = torques

    return int(action), undo


def _lunar_gravity(factor: float):
    def physics(base, rng):
        g = tuple(base.world.gravity)
        base.world.gravity = (g[0], g[1] * factor)

        def restore():
            base.world.gravity = g

        return restore

    return physics


def _lunar_wind(base, rng):
    # LunarLander-v3's own wind and turbulence, switched on mid-episode (reset normally
    # draws the wind's phase)
    restore = _set_attrs(base, {"enable_wind": True, "wind_power": 15.0,
                                "turbulence_power": 1.5})  # fmt: skip
    base.wind_idx = int(rng.integers(-9999, 9999))
    base.torque_idx = int(rng.integers(-9999, 9999))
    return restore


def _stuck_legs(obs, ctx):
    obs = np.array(obs, np.float32)
    obs[6:8] = 1.0  # both leg-contact sensors read "touching" while flying
    return obs


def _sensors(base, dim: int, rng: np.random.Generator) -> np.ndarray:
    k = max(1, dim // 3)
    return np.sort(rng.choice(dim, size=k, replace=False))


#: The registry: env id -> its scenarios, by name. CartPole's are the names of
#: :class:`~uaq_monitor.envs.shifts.ShiftedCartPole` (built by it).
SCENARIOS: dict[str, dict[str, Scenario]] = {
    "Acrobot-v1": {
        s.name: s
        for s in (
            *_sensor_faults(noise=(2.0, 2.0), calibration=10.0, drift=200.0),
            Scenario("actuator", "actuator", "the torque is one unit higher w.p. 3/4 "
                     "(Danesh & Fern's wind)", act=_acrobot_l2r),
            Scenario("link2-mass-x2", "physics", "the second link's mass x2",
                     physics=_scale(LINK_MASS_2=2.0)),
            Scenario("link1-length-x1.5", "physics", "the first link's length x1.5",
                     physics=_scale(LINK_LENGTH_1=1.5)),
            Scenario("torque-noise", "physics", "uniform torque noise of +-0.5 each step",
                     physics=_set(torque_noise_max=0.5)),
        )
    },
    "LunarLander-v3": {
        s.name: s
        for s in (
            *_sensor_faults(noise=(0.0, 1.0), calibration=3.0, drift=10_000.0),
            Scenario("actuator", "actuator", "a side engine fires no thrust w.p. 1/2 "
                     "(Danesh & Fern's wind)", act=_replace({1: 0, 3: 0}, 0.5)),
            Scenario("main-engine-weak", "actuator", "the main engine fails w.p. 1/2",
                     act=_replace({2: 0}, 0.5)),
            Scenario("gravity-x1.5", "physics", "gravity x1.5", physics=_lunar_gravity(1.5)),
            Scenario("wind", "physics", "LunarLander's wind (power 15) and turbulence (1.5)",
                     physics=_lunar_wind),
            Scenario("stuck-legs", "sensor", "both leg-contact sensors stuck at 1",
                     observe=_stuck_legs),
        )
    },
}  # fmt: skip
SCENARIOS["LunarLander-v2"] = SCENARIOS["LunarLander-v3"]


def scenario_names(env_id: str) -> tuple[str, ...]:
    """The scenarios registered for ``env_id`` ('none', the nominal row, first)."""
    from uaq_monitor.envs.shifts import MORE_SCENARIOS
    from uaq_monitor.envs.shifts import SCENARIOS as CARTPOLE

    if env_id.startswith("CartPole-"):
        return ("none", *CARTPOLE, *MORE_SCENARIOS)
    if env_id not in SCENARIOS:
        raise ValueError(f"no shift scenarios for {env_id!r}; registered: "
                         f"{sorted(['CartPole-v1', *SCENARIOS])}")  # fmt: skip
    return ("none", *SCENARIOS[env_id])


class ShiftedEnv(gym.Wrapper):
    """``env`` with ``scenario`` (of :data:`SCENARIOS` for its id) switched on at env step
    ``onset`` (0-based count of steps; 0: from the reset); ``'none'``: unchanged."""

    def __init__(self, env: gym.Env, scenario: str, onset: int, seed: int = 0) -> None:
        env_id = env.spec.id if env.spec is not None else ""
        names = scenario_names(env_id)
        if scenario not in names:
            raise ValueError(f"unknown scenario {scenario!r} for {env_id}; known: {names}")
        if onset < 0:
            raise ValueError(f"onset must be >= 0, got {onset}")
        super().__init__(env)
        self.scenario = None if scenario == "none" else SCENARIOS[env_id][scenario]
        self.onset = int(onset)
        self.rng = wrapper_rng(seed, "ShiftedEnv")
        self.t = 0
        self._restore: Callable[[], None] | None = None
        self._ctx: dict[str, Any] = {}

    @property
    def active(self) -> bool:
        return self.scenario is not None and self.t >= self.onset

    def _switch_on(self) -> None:
        if self.scenario is not None and self.scenario.physics is not None:
            self._restore = self.scenario.physics(self.env.unwrapped, self.rng)

    def _observe(self, obs):
        if not self.active or self.scenario.observe is None:
            return obs
        self._ctx["t"] = self.t
        return self.scenario.observe(obs, self._ctx)

    def reset(self, *, seed=None, options=None):
        base = self.env.unwrapped
        if self._restore is not None:
            self._restore()
            self._restore = None
        self.t = 0
        self.rng = episode_rng(self.rng, seed, "ShiftedEnv")
        obs, info = self.env.reset(seed=seed, options=options)
        dim = int(np.prod(self.observation_space.shape))
        self._ctx = {"rng": self.rng, "base": base, "sensors": _sensors(base, dim, self.rng)}
        if self.onset == 0:
            self._switch_on()
        return self._observe(obs), {**info, "shift_active": self.active}

    def step(self, action):
        undo = None
        if self.active and self.scenario.act is not None:
            action, undo = self.scenario.act(action, self._ctx)
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        finally:
            if undo is not None:
                undo()
        self.t += 1
        if self.t == self.onset:
            self._switch_on()
        return (
            self._observe(obs),
            reward,
            terminated,
            truncated,
            {**info, "shift_active": self.active},
        )


def make_shifted(env_id: str, scenario: str, onset: int, seed: int = 0) -> gym.Env:
    """``env_id`` with ``scenario`` from step ``onset`` on: :class:`ShiftedEnv`, or
    CartPole's :class:`~uaq_monitor.envs.shifts.ShiftedCartPole`."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    if env_id.startswith("CartPole-"):
        from uaq_monitor.envs.shifts import ShiftedCartPole

        return ShiftedCartPole(env, scenario, onset, seed)
    return ShiftedEnv(env, scenario, onset, seed)
