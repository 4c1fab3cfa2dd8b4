"""Detection results of a trained agent: its score on ID evaluation states vs test OOD states.

In-distribution states are the states the greedy policy visits in the evaluation episodes; the
OOD states are a named test set from :mod:`uaq_monitor.envs.ood_states`. Scores are higher for
in-distribution states (energy, or the ensemble's negative variance).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uaq_monitor.envs.ood_states import DEFAULT_TEST_OOD, draw_ood_states, sensor_fault_states
from uaq_monitor.runtime.metrics import detection_metrics

#: Test OOD states per run.
N_TEST_OOD = 10_000
#: Test OOD states of run seed s are drawn with seed OOD_SEED_OFFSET + s.
OOD_SEED_OFFSET = 20_000


def evaluate_detection(
    result, ood_set: str | None = None, n_ood: int = N_TEST_OOD
) -> dict[str, Any]:
    """FPR95 / AUROC / AUPR of a :class:`~uaq_monitor.train.trainer.TrainResult`, plus return."""
    cfg = result.config
    name = ood_set or DEFAULT_TEST_OOD.get(cfg.env_id)
    if name is None:
        raise ValueError(f"no default test OOD set for {cfg.env_id}; name one")
    ood = draw_ood_states(name, n_ood, OOD_SEED_OFFSET + cfg.seed)
    m = detection_metrics(result.scores(result.evaluation.states), result.scores(ood))
    return {
        "algo": cfg.algo,
        "env_id": cfg.env_id,
        "seed": cfg.seed,
        "total_steps": cfg.total_steps,
        "ood_set": name,
        "ood_seed": OOD_SEED_OFFSET + cfg.seed,
        **m.to_dict(),
        "eval_return": result.eval_return,
        "eval_return_std": result.evaluation.std_return,
        "steps_per_second": result.steps_per_second,
        "train_time_s": result.train_time_s,
    }


#: States per sensor-fault set in a report.
N_SENSOR_FAULT = 5_000


def sensor_fault_report(
    score, id_states: np.ndarray, seed: int, threshold: float | None = None
) -> list[dict[str, Any]]:
    """FPR95 / AUROC of ``score`` (states [n, d] -> scores [n], higher = ID) on the generic
    sensor-fault sets of :func:`~uaq_monitor.envs.ood_states.sensor_fault_states` built
    from ``id_states`` (and the FPR at ``threshold`` if given); [] for non-vector
    observations."""
    from uaq_monitor.runtime.calibration import accepts

    if np.asarray(id_states).ndim != 2 or len(id_states) == 0:
        return []
    id_scores = score(id_states)
    rows = []
    for name, ood in sensor_fault_states(id_states, N_SENSOR_FAULT, seed).items():
        ood_scores = score(ood)
        row = {"ood_set": name, **detection_metrics(id_scores, ood_scores).to_dict()}
        if threshold is not None:
            row["fpr_at_threshold"] = float(np.mean(accepts(ood_scores, threshold)))
        rows.append(row)
    return rows


def detection_aurocs(artifact, id_states: np.ndarray, env_id: str, seed: int) -> dict[str, float]:
    """The AUROC of ``artifact``'s score on ``id_states`` against the env's test OOD set (where
    it has one, :data:`DEFAULT_TEST_OOD`) and each generic sensor fault
    (:func:`sensor_fault_report`): set name -> AUROC."""
    from uaq_monitor.runtime.scoring import score_states

    def score(states):
        return score_states(artifact, states)

    out = {}
    name = DEFAULT_TEST_OOD.get(env_id)
    if name is not None:
        ood = draw_ood_states(name, N_TEST_OOD, OOD_SEED_OFFSET + seed)
        out[name] = detection_metrics(score(id_states), score(ood)).auroc
    for row in sensor_fault_report(score, id_states, OOD_SEED_OFFSET + seed):
        out[row["ood_set"]] = row["auroc"]
    return out


def random_policy_return(env_id: str, n_actions: int, episodes: int, seed: int) -> float:
    """Mean return of uniformly random actions over the same episode seeds."""
    from uaq_monitor.envs.rollouts import rollout

    rng = np.random.default_rng(seed)
    return rollout(
        lambda o: rng.integers(n_actions, size=len(o)), env_id, episodes, seed
    ).mean_return


def not_learned_warning(
    env_id: str, n_actions: int, mean_return: float, episodes: int, seed: int
) -> str | None:
    """A one-line warning when ``mean_return`` is no better than a random policy's on the
    same seeds: detection numbers of an agent that has not learned say little. None when the
    return reaches the env's registered ``reward_threshold`` (solved)."""
    from gymnasium.envs.registration import registry

    spec = registry.get(env_id)
    solved = getattr(spec, "reward_threshold", None)
    if solved is not None and mean_return >= solved:
        return None
    rand = random_policy_return(env_id, n_actions, episodes, seed)
    if mean_return > rand:
        return None
    return (
        f"warning: the agent's return {mean_return:.1f} is no better than a random policy's "
        f"{rand:.1f} on the same {episodes} episodes: it has not learned, and the detection "
        "numbers describe an untrained network"
    )
