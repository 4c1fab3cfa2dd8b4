"""Detection results of a trained agent: its score on ID evaluation states vs test OOD states.

In-distribution states are the states the greedy policy visits in the evaluation episodes; the
OOD states are a named test set from :mod:`uaq_monitor.envs.ood_states`. Scores are higher for
in-distribution states (energy, or the ensemble's negative variance).
"""

from __future__ import annotations

from typing import Any

from uaq_monitor.envs.ood_states import DEFAULT_TEST_OOD, draw_ood_states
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
