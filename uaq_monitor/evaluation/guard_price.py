"""The price of guarding: what the guard costs the agent where nothing is wrong.

Nominal episodes are played twice from the same seed: by the agent alone (the guarded step in
shadow mode, ``on_ood='report'``, ``on_alarm='report'``: nothing executed differs, every score
and alarm is recorded) and under the guarded step of a deployment (its ``on_ood`` /
``on_alarm``). Reported: both mean returns and their ratio, and the shift alarm's realised
false alarms per 1,000 nominal steps in each run (a latched alarm counts once per episode;
every alarm on a nominal episode is a false one).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from uaq_monitor.runtime.guard import Guard


def price_of_guarding(
    guard: Guard,
    make_env: Callable[[], Any],
    seeds: list[int],
    *,
    on_ood: str = "report",
    on_alarm: str | None = None,
    noop_action: int | None = None,
    alone: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Play ``seeds`` nominal episodes of ``make_env()`` alone and guarded (see the module).

    Returns ``alone`` and ``guarded``: each ``returns`` (per episode), ``mean_return``,
    ``steps``, ``alarms`` (episodes whose alarm fired) and ``false_alarms_per_1000``; and
    ``return_ratio`` (guarded / alone mean return) and the modes. ``alone``: a previous
    result's ``alone`` for the same guard, env and seeds, reused instead of played again.
    """
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.runtime.stream import GuardStream

    runs = {
        "alone": GuardStream(guard, on_ood="report", on_alarm="report"),
        "guarded": GuardStream(guard, on_ood=on_ood, on_alarm=on_alarm, noop_action=noop_action),
    }
    out: dict[str, Any] = {"on_ood": on_ood, "on_alarm": runs["guarded"].on_alarm,
                           "episodes": len(seeds), "seeds": [seeds[0], seeds[-1]]}  # fmt: skip
    if alone is not None:
        out["alone"] = alone
        del runs["alone"]
    for name, stream in runs.items():
        env = make_env()
        try:
            # the records are what is read (a Pong game's frame stacks are 70 MB)
            eps = [guarded_episode(stream, env, s, keep_observations=False) for s in seeds]
        finally:
            env.close()
        steps = sum(ep.length for ep in eps)
        alarms = sum(ep.first_alarm() is not None for ep in eps)
        returns = [ep.ret for ep in eps]
        out[name] = {
            "returns": returns,
            "mean_return": float(np.mean(returns)),
            "steps": int(steps),
            "alarms": int(alarms),
            "false_alarms_per_1000": 1000.0 * alarms / steps if steps else float("nan"),
        }
    alone = out["alone"]["mean_return"]
    out["return_ratio"] = out["guarded"]["mean_return"] / alone if alone else float("nan")
    return out
