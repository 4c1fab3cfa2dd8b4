"""Calibrating and evaluating a model artifact on ID and OOD states (the CLI's library side)."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from uaq_monitor.artifact import ModelArtifact
from uaq_monitor.errors import CalibrationError, ConfigError, require
from uaq_monitor.evaluation.shift_eval import false_alarm_check
from uaq_monitor.runtime.alarm import LAGGED, budget_groups, resolving_episodes
from uaq_monitor.runtime.calibration import (
    Calibration,
    accepts,
    calibrate_scores,
    observation_bounds,
)
from uaq_monitor.runtime.metrics import auroc, detection_metrics, fpr_at_tpr
from uaq_monitor.runtime.scoring import greedy_policy, score_states
from uaq_monitor.runtime.transition import DYNAMICS_KINDS


def load_states(path: str | Path) -> np.ndarray:
    """States from ``.npy`` or ``.npz`` (the array named 'states', or the only array)."""
    p = Path(path)
    try:
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "states" in z.files:
                    return z["states"]
                if len(z.files) == 1:
                    return z[z.files[0]]
                raise CalibrationError(f"{p} holds {z.files}; name the array 'states'")
        return np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"cannot read states from {p}: {exc}") from exc


#: Fewer calibration episodes than this get a warning: the states of one episode are
#: correlated, so the order-statistic guarantee (which assumes exchangeable states) is
#: optimistic when a few episodes supply all of them.
FEW_EPISODES = 10


def few_episodes_warning(episodes: int) -> str | None:
    """A one-line warning for calibrations on fewer than :data:`FEW_EPISODES` episodes."""
    if episodes >= FEW_EPISODES:
        return None
    return (
        f"warning: states of {episodes} episode(s) are correlated, so the TPR guarantee "
        f"above is optimistic; calibrate on --episodes {FEW_EPISODES * 2} or more"
    )


def check_env_fits(artifact: ModelArtifact, env_id: str) -> None:
    """Raise :class:`CalibrationError` naming the model, its shapes and the env where the
    env's observations or actions are not the model's."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    try:
        obs = tuple(int(d) for d in (env.observation_space.shape or ()))
        n = getattr(env.action_space, "n", None)
    finally:
        env.close()
    if obs != tuple(artifact.obs_shape) or (n is not None and int(n) != artifact.n_actions):
        raise CalibrationError(
            f"the model {artifact.name} takes observations of shape {list(artifact.obs_shape)} "
            f"and has {artifact.n_actions} actions; {env_id} gives {list(obs)} and "
            f"{'no discrete' if n is None else int(n)} actions: a model trained on another env"
        )


def rollout_states(
    artifact: ModelArtifact, env_id: str, episodes: int, seed: int
) -> tuple[np.ndarray, dict]:
    """States visited by the model's greedy policy, and a record of how they were made."""
    from uaq_monitor.envs.rollouts import rollout

    if episodes < 1:
        raise CalibrationError(f"--episodes must be at least 1, got {episodes}")
    check_env_fits(artifact, env_id)
    r = rollout(greedy_policy(artifact), env_id, episodes, seed)
    return r.states, {
        "env_id": env_id,
        "episodes": episodes,
        "seeds": r.seeds,
        "mean_return": r.mean_return,
        "lengths": r.lengths,
    }


#: Nominal episodes of the alarm calibration start at seed + ALARM_SEED_OFFSET, those of the
#: dynamics fit at seed + FIT_SEED_OFFSET, the fresh check's at seed + CHECK_SEED_OFFSET:
#: apart from the threshold's episodes and from each other.
ALARM_SEED_OFFSET = 10_000
FIT_SEED_OFFSET = 20_000
CHECK_SEED_OFFSET = 30_000
#: ... and those of the contact tail count's cells (where the observation has contact flags:
#: :func:`~uaq_monitor.train.dynamics.fit_contact_tail`) at seed + TAIL_SEED_OFFSET: the
#: first TAIL_QUANTILE_EPISODES set each cell's nominal range, the next
#: TAIL_SELECTION_EPISODES choose the cells that count (greedy, as deployed). On LunarLander
#: 200 + 300 caught gravity x1.5, wind and a weak engine as 200 + 500 did; 100 + 300 kept
#: half the cells and lost wind (a prototype on the worlds agent).
TAIL_SEED_OFFSET = 40_000
TAIL_QUANTILE_EPISODES = 200
TAIL_SELECTION_EPISODES = 300
#: Share of random actions in the dynamics fit's episodes (coverage of the transitions).
FIT_EPSILON = 0.1
#: The dynamics fit's nominal episodes: at least FIT_EPISODES, and more until they hold
#: FIT_TRANSITIONS transitions (at most MAX_FIT_EPISODES): a world of short episodes gets
#: as many transitions as one of long ones. On fifty 80-step Acrobot episodes the end of
#: the swing-up, where each episode stops, was too thin to model, and the residuals there
#: set the alarm's thresholds (``benchmarks/worlds.py``, docs/results/worlds-Acrobot-v1.md).
FIT_EPISODES = 50
FIT_TRANSITIONS = 20_000
MAX_FIT_EPISODES = 2_000
#: On frames, the inverse-dynamics fit's (:mod:`uaq_monitor.train.inverse`): at least
#: FRAME_FIT_TRANSITIONS transitions of the agent's play with FRAME_FIT_EPSILON of its
#: actions random (each action's effect seen in the agent's own states; the probe of
#: ``benchmarks/atari_inverse.py`` on Pong: 40,263 transitions, half random).
FRAME_FIT_TRANSITIONS = 40_000
FRAME_FIT_EPSILON = 0.5
#: The alarm's nominal episodes when their number follows from the asked rate: at least
#: MIN_ALARM_EPISODES, and enough that each group of its parts can set its thresholds below
#: its largest nominal sums (:func:`~uaq_monitor.runtime.alarm.resolving_episodes`), at
#: most MAX_ALARM_EPISODES (a warning says when that binds).
MIN_ALARM_EPISODES = 100
MAX_ALARM_EPISODES = 3000
#: Nominal episodes played side by side by :func:`play_nominal` (one batched Guard and
#: transition call a step for all of them).
PLAY_WIDTH = 32


def alarm_episodes_needed(rate_per_1000: float, mean_length: float, part_names=("energy",),
                          confidence: float | None = None) -> int:  # fmt: skip
    """Nominal episodes that resolve ``rate_per_1000`` false alarms per 1,000 steps on
    episodes of ``mean_length`` steps for an alarm of these parts, uncapped: the most that
    any of its budget groups (:func:`~uaq_monitor.runtime.alarm.budget_groups`) needs, at
    its ``confidence`` (:func:`~uaq_monitor.runtime.alarm.allowed_episodes`)."""
    p = rate_per_1000 * mean_length / 1000.0
    return max(MIN_ALARM_EPISODES, *(resolving_episodes(p * share, len(group), confidence)
                                     for group, share in budget_groups(part_names)))  # fmt: skip


def alarm_rule_text(confidence: float | None) -> str:
    """How an alarm calibrated with ``confidence`` holds its rate, in words (``uaq
    calibrate``'s line, the benchmarks' headers)."""
    return ("on average over calibrations" if confidence is None
            else f"with confidence {confidence}")  # fmt: skip


def dynamics_path(calibration_path: str | Path) -> Path:
    """Where the dynamics model fit for a calibration file is written: beside it, named after
    it (``cal.json`` -> ``cal.dynamics.onnx``), so that two calibrations in one folder keep
    their own."""
    p = Path(calibration_path)
    return p.with_name(p.stem + ".dynamics.onnx")


#: The ``--dynamics`` choices: the vector models' kinds
#: (:data:`~uaq_monitor.runtime.transition.DYNAMICS_KINDS`), ``inverse`` (frames:
#: :mod:`uaq_monitor.train.inverse`) and ``none`` (no model); ``auto`` picks by the
#: observation (vectors: the three vector kinds' choice; frames: inverse).
DYNAMICS_CHOICES = (*DYNAMICS_KINDS, "inverse", "none")
#: The choices that fit frame observations.
FRAME_DYNAMICS = ("auto", "inverse", "none")


def _check_dynamics_kind(kind: str, frames: bool) -> None:
    if kind not in DYNAMICS_CHOICES:
        raise CalibrationError(f"--dynamics is one of {', '.join(DYNAMICS_CHOICES)}; got "
                               f"{kind!r}")  # fmt: skip
    if frames and kind not in FRAME_DYNAMICS:
        raise CalibrationError(f"--dynamics {kind} is a model of vector observations; on "
                               f"frames: {', '.join(FRAME_DYNAMICS)}")  # fmt: skip
    if not frames and kind == "inverse":
        raise CalibrationError("--dynamics inverse is a model of frame observations; on "
                               f"vectors: {', '.join(DYNAMICS_KINDS)} or none")  # fmt: skip


def _fit_vector_dynamics(artifact: ModelArtifact, env_id: str, *, seed: int, out: Path,
                         notes: list[str], fit_episodes: int, kind: str,
                         fit_transitions: int | None) -> Path:  # fmt: skip
    """Fit the dynamics model of a vector world (and its contact tail count where the
    observation has contact flags) on nominal episodes with :data:`FIT_EPSILON` random
    actions; write it to :func:`dynamics_path` of ``out``."""
    from uaq_monitor.envs.rollouts import rollout
    from uaq_monitor.runtime.transition import model_choice_text
    from uaq_monitor.train.dynamics import (
        export_dynamics,
        fit_contact_tail,
        fit_dynamics,
        flag_dims,
    )

    fit = rollout(greedy_policy(artifact), env_id, fit_episodes, seed + FIT_SEED_OFFSET,
                  FIT_EPSILON, min_steps=fit_transitions or FIT_TRANSITIONS,
                  max_episodes=MAX_FIT_EPISODES)  # fmt: skip
    model, record = fit_dynamics(fit.states, fit.actions, fit.next_states,
                                 artifact.n_actions, seed=seed, kind=kind)  # fmt: skip
    flags = flag_dims(fit.states, fit.next_states)
    if flags:
        n_q = TAIL_QUANTILE_EPISODES
        runs = episode_runs(rollout(greedy_policy(artifact), env_id,
                                    n_q + TAIL_SELECTION_EPISODES,
                                    seed + TAIL_SEED_OFFSET))  # fmt: skip
        model.tail, record["tail"] = fit_contact_tail(
            fit.states, fit.actions, fit.next_states, artifact.n_actions, runs[:n_q],
            runs[n_q:], flags=flags)  # fmt: skip
        t = record["tail"]
        notes.append(f"contact tail count: flags {t['flags']}, {t['cells']} cells "
                     f"(ranges from {n_q} nominal episodes, {t['cells_widened']} "
                     f"widened past stretches in {len(runs) - n_q} more)")  # fmt: skip
    path = dynamics_path(out)
    export_dynamics(model, path, env_id=env_id, fit=record)
    notes.append(f"wrote {path} (dynamics model: {model_choice_text(record)}; "
                 f"{record['n_transitions']} nominal transitions of {len(fit.lengths)} "
                 f"episodes, observer gain {record['observer_gain']})")  # fmt: skip
    return path


def _fit_inverse(artifact: ModelArtifact, env_id: str, *, seed: int, out: Path,
                 notes: list[str], fit_episodes: int, kind: str,
                 fit_transitions: int | None) -> Path:  # fmt: skip
    """Fit the inverse-dynamics model of a frame world (:mod:`uaq_monitor.train.inverse`) on
    the agent's play with :data:`FRAME_FIT_EPSILON` of its actions random, at least
    ``fit_transitions`` transitions (default :data:`FRAME_FIT_TRANSITIONS`); write it to
    :func:`dynamics_path` of ``out``."""
    from uaq_monitor.envs.rollouts import rollout
    from uaq_monitor.train import inverse

    shape = inverse.frame_shape(artifact.obs_shape)  # refused before the rollout if unfit
    fit = rollout(greedy_policy(artifact), env_id, 1, seed + FIT_SEED_OFFSET,
                  FRAME_FIT_EPSILON, min_steps=fit_transitions or FRAME_FIT_TRANSITIONS,
                  max_episodes=MAX_FIT_EPISODES, keep=inverse.last_frames)  # fmt: skip
    model, record = inverse.fit_inverse(fit.states, fit.actions, fit.next_states, shape,
                                        artifact.n_actions, seed=seed)  # fmt: skip
    path = dynamics_path(out)
    inverse.export_inverse(model, path, env_id=env_id, fit=record)
    notes.append(f"wrote {path} ({inverse.fit_text(record)}; {record['n_transitions']} "
                 f"transitions of {len(fit.lengths)} episodes with "
                 f"{FRAME_FIT_EPSILON:.0%} random actions)")  # fmt: skip
    return path


def _per_episode(values: np.ndarray, lengths: list[int]) -> list[np.ndarray]:
    return np.split(np.asarray(values, float), np.cumsum(lengths)[:-1])


def calibrate_alarm(
    artifact: ModelArtifact,
    env_id: str,
    *,
    episodes: int | None,
    seed: int,
    rate_per_1000: float,
    out: str | Path,
    calibration: Calibration | None = None,
    transition_model: str | Path | None = None,
    fit_episodes: int = FIT_EPISODES,
    fit_transitions: int | None = None,
    dynamics: str = "auto",
    on_ood: str = "report",
    fallback_action: int | None = None,
    fallback_policy=None,
    noop_action: int | None = None,
    check_episodes: int = 100,
    parts: tuple[str, ...] | None = None,
    confidence: float | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Calibrate the episode-level shift alarm (:class:`~uaq_monitor.runtime.alarm.ShiftAlarm`)
    on nominal episodes of ``env_id`` for ``rate_per_1000`` false alarms per 1,000 steps,
    played the way deployment plays them: each step is the guarded step
    (:class:`~uaq_monitor.runtime.stream.GuardStream`) with ``calibration``'s threshold and
    bounds, the deployment's ``on_ood`` ('report': the policy's actions; 'fallback' / 'noop'
    ... as the wrappers) and its fallback; the scores the alarm is calibrated on are the
    stream's own. Until the alarm fires its own setting does not change what is executed, so
    the rate holds for the deployment that uses this ``on_ood``.

    ``episodes``: how many nominal episodes; None: as many as the rate needs
    (:func:`nominal_stream_alarm`). Then
    ``check_episodes`` fresh nominal episodes (other seeds) are played with the calibrated
    alarm: the realised false alarms per 1,000 steps, with a 95% interval, go into the
    record's ``check`` (0: no check). ``parts``: only these of the alarm's parts
    (:data:`~uaq_monitor.runtime.alarm.PARTS`; default: all the scores support).
    ``confidence``: None, the rate holds on average over calibrations (a conformal rank); a
    probability, it holds for this calibration with that probability
    (:func:`~uaq_monitor.runtime.alarm.allowed_episodes`: higher thresholds, and more
    episodes where ``episodes`` is None); recorded as the record's ``confidence``.

    The transition parts need a dynamics model: ``transition_model`` (an ONNX file from
    :mod:`uaq_monitor.train.dynamics` or :mod:`uaq_monitor.train.inverse`), else one is fit
    (extra ``train``; ``dynamics``: :data:`DYNAMICS_CHOICES`) and written to
    :func:`dynamics_path` of ``out`` (the calibration file): on vectors a dynamics model on
    ``fit_episodes`` nominal episodes with 10% random actions, more where they hold fewer
    than ``fit_transitions`` (default :data:`FIT_TRANSITIONS`) transitions; on frames the
    inverse-dynamics model on the agent's play with half its actions random (at least
    ``fit_transitions``, default :data:`FRAME_FIT_TRANSITIONS`). Without
    either (``dynamics='none'``, torch missing, or frames the model cannot read) the alarm
    watches the energy, and on frames the frames' change score
    (:func:`~uaq_monitor.runtime.transition.frame_change`, which a frame stream has with a
    model too); a note says so.

    Returns the calibration's ``alarm`` record and notes for the user.
    """
    from uaq_monitor.envs import make_env
    from uaq_monitor.errors import DependencyNotInstalled
    from uaq_monitor.runtime.guard import Guard
    from uaq_monitor.runtime.transition import TransitionMonitor

    if episodes is not None and episodes < 2:
        raise CalibrationError(f"the alarm needs at least 2 nominal episodes, got {episodes}")
    if not rate_per_1000 > 0:
        raise CalibrationError(f"--alarm-rate must be > 0, got {rate_per_1000}")
    if check_episodes < 0:
        raise CalibrationError(f"--check-episodes must be >= 0, got {check_episodes}")
    if fit_transitions is not None and fit_transitions < 1:
        raise CalibrationError(f"--fit-transitions must be at least 1, got {fit_transitions}")
    if confidence is not None and not 0.0 < confidence < 1.0:
        raise CalibrationError(f"--alarm-confidence must be in (0, 1), got {confidence}")
    if calibration is None:
        raise CalibrationError("the alarm is calibrated after the threshold: give calibration=")
    notes: list[str] = []
    out = Path(out)
    monitor = None
    frames = artifact.frames
    _check_dynamics_kind(dynamics, frames)
    if transition_model is None and dynamics == "none":
        notes.append(
            "note: no dynamics model (--dynamics none): the alarm watches the energy"
            + (" and how far the frames move (the change score)" if frames else "")
        )
    elif transition_model is None:
        try:
            fit_model = _fit_inverse if frames else _fit_vector_dynamics
            transition_model = fit_model(artifact, env_id, seed=seed, out=out, notes=notes,
                                         fit_episodes=fit_episodes, kind=dynamics,
                                         fit_transitions=fit_transitions)  # fmt: skip
        except DependencyNotInstalled as exc:
            notes.append(
                f"note: the alarm watches the energy"
                f"{' and the change score' if frames else ''} only ({exc})"
            )
        except ConfigError as exc:
            if dynamics != "auto" or not frames:
                raise CalibrationError(f"the dynamics model: {exc}") from exc
            notes.append(f"note: {exc}: the alarm watches the energy and how far the frames "
                         "move (the change score)")  # fmt: skip
    if transition_model is not None:
        monitor = TransitionMonitor.load(transition_model)
    has_fallback = fallback_action is not None or fallback_policy is not None
    guard = Guard(artifact, calibration.threshold,
                  calibration=dataclasses.replace(calibration, alarm=None),
                  on_ood="fallback" if has_fallback else "abstain",
                  fallback_action=fallback_action, fallback_policy=fallback_policy)  # fmt: skip
    guard.transition = monitor
    first = seed + ALARM_SEED_OFFSET
    alarm, played = nominal_stream_alarm(guard, lambda: make_env(env_id), first, rate_per_1000,
                                         episodes=episodes, on_ood=on_ood,
                                         noop_action=noop_action, notes=notes,
                                         parts=parts, confidence=confidence)  # fmt: skip
    n_played = len(played)
    tm = None
    if monitor is not None:
        path = Path(transition_model).resolve()
        # relative to the calibration file where it lies beside it, else absolute
        inside = path.is_relative_to(out.resolve().parent)
        tm = {"file": str(path.relative_to(out.resolve().parent) if inside else path),
              "sha256": monitor.sha256}  # fmt: skip
    deployment = {"on_ood": on_ood, "fallback_action": fallback_action,
                  "noop_action": noop_action,
                  "fallback_policy": None if fallback_policy is None else getattr(
                      fallback_policy, "__qualname__", repr(fallback_policy))}  # fmt: skip
    record = {"settings": alarm.to_dict(), "rate_per_1000": float(rate_per_1000),
              "confidence": confidence,
              "episodes": n_played, "seeds": [first, first + n_played - 1],
              "transition_model": tm, "deployment": deployment,
              "mean_return": float(np.mean([ep.ret for ep in played]))}  # fmt: skip
    if check_episodes:
        check_seeds = list(range(seed + CHECK_SEED_OFFSET, seed + CHECK_SEED_OFFSET
                                 + check_episodes))  # fmt: skip
        fresh = play_nominal(_with_alarm(guard, record), lambda: make_env(env_id),
                             check_seeds, on_ood=on_ood, noop_action=noop_action)  # fmt: skip
        record["check"] = false_alarm_check(fresh, rate_per_1000, check_seeds)
    return record, notes


def episode_runs(result) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A rollout's episodes as ``(obs, actions, next_obs)`` runs."""
    cuts = np.cumsum(result.lengths)[:-1]
    parts = (np.split(np.asarray(v), cuts) for v in
             (result.states, result.actions, result.next_states))  # fmt: skip
    return list(zip(*parts, strict=True))


def verdict(cal: Calibration, tpr: float) -> list[str]:
    """What ``uaq calibrate`` concludes, in words, a line each: whether the held-out TPR
    meets ``tpr`` or lies within its 95% Clopper-Pearson interval (sampling noise of that
    many held-out states), and, with an OOD set, whether its detection is inverted or weak
    (then ``uaq finetune``)."""
    from scipy.stats import binomtest

    out = []
    if cal.heldout and cal.heldout.get("n"):
        n, got = int(cal.heldout["n"]), float(cal.heldout["realised_tpr"])
        ci = binomtest(round(got * n), n).proportion_ci(0.95)
        if got >= tpr:
            out.append(f"verdict: the threshold holds: held-out TPR {got:.4f} >= {tpr}")
        elif ci.high >= tpr:
            out.append(f"verdict: the threshold holds within sampling noise: held-out TPR "
                       f"{got:.4f} on {n} states, 95% interval {ci.low:.4f} to {ci.high:.4f} "
                       f"includes {tpr}")  # fmt: skip
        else:
            out.append(f"verdict: the held-out TPR {got:.4f} is below {tpr} beyond its 95% "
                       f"interval ({ci.low:.4f} to {ci.high:.4f}): the held-out states are not "
                       "like the calibration's; calibrate on more episodes")  # fmt: skip
    if cal.ood:
        auroc = float(cal.ood["auroc"])
        if auroc < 0.5:
            out.append(f"verdict: AUROC {auroc:.4f} is below 0.5: the score ranks these OOD "
                       "states as more in-distribution than the ID states (inverted); consider "
                       "`uaq finetune` (trains the energy margin into the agent)")  # fmt: skip
        elif auroc < WEAK_AUROC:
            out.append(f"verdict: detection of {cal.ood['source']} is weak (AUROC {auroc:.4f}"
                       f" < {WEAK_AUROC}); consider `uaq finetune` (trains the energy margin "
                       "into the agent)")  # fmt: skip
    return out


def play_nominal(guard, make_env, seeds: list[int], *, on_ood: str = "report",
                 noop_action: int | None = None) -> list:  # fmt: skip
    """Nominal episodes of ``make_env()`` (one per seed) played by ``guard``'s guarded step
    with the deployment's ``on_ood`` and the alarm only reported (``GuardedEpisode``s),
    :data:`PLAY_WIDTH` side by side (the vector env's guarded step: the same rule as one
    stream's, row by row). The episodes keep their observations on vectors only: what the
    calibration reads is the records, and frame stacks are large (28 KB a step on Atari)."""
    from uaq_monitor.envs.rollouts import guarded_episodes
    from uaq_monitor.runtime.stream import GuardStreams

    try:
        streams = GuardStreams(guard, max(min(PLAY_WIDTH, len(seeds)), 1), on_ood=on_ood,
                               on_alarm="report", noop_action=noop_action)  # fmt: skip
    except ConfigError as exc:
        raise CalibrationError(f"the deployment to calibrate for: {exc}") from exc
    return guarded_episodes(streams, make_env, seeds, keep_observations=not guard.artifact.frames)


def _with_alarm(guard, record: dict | None):
    """A copy of ``guard`` whose calibration carries the alarm ``record`` (None: no alarm),
    its stream alarm built afresh from it."""
    g = copy.copy(guard)
    if guard.calibration is not None:
        g.calibration = dataclasses.replace(guard.calibration, alarm=record)
    g.__dict__.pop("_stream_alarm", None)
    return g


def calibrate_stream_alarm(
    guard, make_env, seeds: list[int], rate_per_1000: float, *, on_ood: str = "report",
    noop_action: int | None = None, k: float = 0.5, notes: list[str] | None = None,
    parts: tuple[str, ...] | None = None, confidence: float | None = None,
):  # fmt: skip
    """The shift alarm of ``guard`` (its threshold, bounds and dynamics model; any alarm it
    has is ignored) calibrated for ``rate_per_1000`` on nominal episodes of ``make_env()``
    (one per seed) played by the guarded step with the deployment's ``on_ood``. The scores
    are the stream's own, so the alarm watches exactly what it was calibrated on. Returns
    the :class:`~uaq_monitor.runtime.alarm.ShiftAlarm` and the played episodes."""
    played = play_nominal(_with_alarm(guard, None), make_env, seeds, on_ood=on_ood,
                          noop_action=noop_action)  # fmt: skip
    return alarm_from_episodes(played, guard.transition, rate_per_1000, k, notes,
                               parts, confidence), played  # fmt: skip


def nominal_stream_alarm(
    guard, make_env, first_seed: int, rate_per_1000: float, *, episodes: int | None = None,
    on_ood: str = "report", noop_action: int | None = None, k: float = 0.5,
    notes: list[str] | None = None, parts: tuple[str, ...] | None = None,
    confidence: float | None = None,
):  # fmt: skip
    """:func:`calibrate_stream_alarm` on nominal episodes of seeds ``first_seed``, ...:
    ``episodes`` of them, or (None) as many as the rate needs for the alarm's parts
    (:func:`alarm_episodes_needed` on the mean length of the first
    :data:`MIN_ALARM_EPISODES`, at most :data:`MAX_ALARM_EPISODES`, with a warning in
    ``notes`` when that cap binds). Returns the alarm and the played episodes."""
    notes = [] if notes is None else notes
    pilot = list(range(first_seed, first_seed + (episodes or MIN_ALARM_EPISODES)))
    pilot_notes: list[str] = []
    alarm, played = calibrate_stream_alarm(guard, make_env, pilot, rate_per_1000,
                                           on_ood=on_ood, noop_action=noop_action, k=k,
                                           notes=pilot_notes, parts=parts,
                                           confidence=confidence)  # fmt: skip
    if episodes is None:
        mean_len = float(np.mean([ep.length for ep in played]))
        needed = alarm_episodes_needed(rate_per_1000, mean_len, alarm.part_names, confidence)
        want = min(needed, MAX_ALARM_EPISODES)
        if want > len(played):
            more = list(range(first_seed + len(played), first_seed + want))
            played += play_nominal(_with_alarm(guard, None), make_env, more, on_ood=on_ood,
                                   noop_action=noop_action)  # fmt: skip
            pilot_notes = []
            alarm = alarm_from_episodes(played, guard.transition, rate_per_1000, k,
                                        pilot_notes, parts, confidence)  # fmt: skip
        if needed > MAX_ALARM_EPISODES:
            notes.append(
                f"warning: {rate_per_1000} false alarms per 1,000 steps on {mean_len:.0f}-step "
                f"episodes needs {needed} nominal episodes to resolve; calibrated on "
                f"{MAX_ALARM_EPISODES}; ask for a larger --alarm-rate or give "
                f"--alarm-episodes {needed}"
            )
    notes.extend(pilot_notes)
    return alarm, played


def alarm_from_episodes(played, monitor, rate_per_1000: float, k: float = 0.5,
                        notes: list[str] | None = None,
                        parts: tuple[str, ...] | None = None,
                        confidence: float | None = None):  # fmt: skip
    """The :class:`~uaq_monitor.runtime.alarm.ShiftAlarm` of nominal episodes already played
    by a guarded step (``GuardedEpisode``s): the parts ``monitor`` (the dynamics model, or
    None) scores, at ``rate_per_1000``; a part left out is said in ``notes``."""
    from uaq_monitor.runtime.alarm import ShiftAlarm

    def present(field: str) -> list[np.ndarray]:
        # a missing score (a stream's first steps) leaves the part's sum alone: not a score
        return [np.array([v for r in ep.records if (v := getattr(r, field)) is not None],
                         float) for ep in played]  # fmt: skip

    episodes = {"energy": [ep.column("energy") for ep in played]}
    if monitor is not None:
        episodes["transition"] = present("transition_score")
        if monitor.observer_gain is not None:
            episodes["observer"] = present("observer_score")
        if monitor.has_tail:
            episodes["tail"] = present("tail_score")
    for field, names in LAGGED.items():
        for i, name in enumerate(names):
            cols = [np.array([w[i] for r in ep.records
                              if (w := getattr(r, field)) is not None and w[i] is not None],
                             float) for ep in played]  # fmt: skip
            if not any(len(c) for c in cols):
                continue  # a score the stream never gives (frames: no lag 2; no model): no part
            episodes[name] = cols
    return ShiftAlarm.calibrate(
        episodes, rate_per_1000, k, notes=notes, parts=parts, confidence=confidence
    )


#: Below this AUROC on the OOD set given, ``uaq calibrate`` calls the detection weak.
WEAK_AUROC = 0.9
#: How ``uaq calibrate`` picks the threshold rule.
METHODS = ("auto", "episode", "state")


def episode_labels(source: dict[str, Any]) -> np.ndarray | None:
    """The episode of each rolled-out state, from the rollout record's ``lengths``."""
    lengths = source.get("lengths")
    if not lengths:
        return None
    return np.repeat(np.arange(len(lengths)), lengths)


def calibrate_model(
    artifact: ModelArtifact,
    id_states: np.ndarray,
    *,
    source: dict[str, Any],
    tpr: float = 0.95,
    confidence: float = 0.95,
    heldout_fraction: float = 0.2,
    seed: int = 0,
    ood_states: np.ndarray | None = None,
    ood_label: str = "",
    method: str = "auto",
) -> Calibration:
    """Calibrate ``artifact`` on ``id_states``. ``method``: 'episode' (episodes are the
    exchangeable unit; needs the rollout's episode lengths in ``source``), 'state' (the
    order statistic over states), or 'auto' (episode where the lengths of at least
    :data:`~uaq_monitor.runtime.calibration.MIN_EPISODES` episodes are known)."""
    from uaq_monitor import __version__
    from uaq_monitor.runtime.calibration import MIN_EPISODES

    if method not in METHODS:
        raise CalibrationError(f"method must be one of {METHODS}, got {method!r}")
    labels = episode_labels(source)
    if method == "episode" and labels is None:
        raise CalibrationError("the episode method needs rolled-out episodes (--env), not states")
    if method == "state" or (method == "auto" and len(source.get("lengths") or []) < MIN_EPISODES):
        labels = None
    scores = score_states(artifact, id_states)

    def fit(episodes):
        return calibrate_scores(
            scores, model_sha256=artifact.sha256, tpr=tpr, confidence=confidence,
            heldout_fraction=heldout_fraction, seed=seed, score_output=artifact.score_output,
            model_name=artifact.name, source=source, package_version=__version__,
            episodes=episodes,
        )  # fmt: skip

    try:
        cal = fit(labels)
    except CalibrationError:
        if method != "auto" or labels is None:
            raise
        # 'auto': too few episodes to bound the TPR episode by episode -> the state-level
        # rule, recorded (and warned about by the CLI) as the weaker guarantee it is
        cal = fit(None)
        cal.source = {**cal.source, "episode_bound": "not attainable with these episodes"}
    cal.bounds = observation_bounds(id_states)
    if ood_states is not None:
        ood = score_states(artifact, ood_states)
        m = detection_metrics(scores, ood)
        cal.ood = {
            "source": ood_label,
            "n": int(ood.size),
            "fpr95": m.fpr95,
            "auroc": m.auroc,
            "fpr_at_threshold": float(np.mean(accepts(ood, cal.threshold))),
        }
    return cal


def evaluate_model(
    artifact: ModelArtifact,
    cal: Calibration,
    id_states: np.ndarray,
    ood_states: np.ndarray,
    *,
    episode_lengths: list[int] | None = None,
    reps: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """FPR95, AUROC, AUPR, and the TPR / FPR at the calibrated threshold.

    With ``episode_lengths`` (the ID states as consecutive episodes, as `rollout_states`
    gives them), also ``interval``: 95% percentile-bootstrap intervals of FPR95, AUROC and the
    TPR / FPR at the threshold, over ``reps`` resamples of whole ID episodes (states of one
    episode are not independent) and of the OOD states one by one.
    """
    cal.check_model(artifact.sha256, artifact.name)
    id_s, ood_s = score_states(artifact, id_states), score_states(artifact, ood_states)
    m = detection_metrics(id_s, ood_s)
    out = {
        "model": artifact.name,
        "model_sha256": artifact.sha256,
        **m.to_dict(),
        "threshold": cal.threshold,
        "tpr_at_threshold": float(np.mean(accepts(id_s, cal.threshold))),
        "fpr_at_threshold": float(np.mean(accepts(ood_s, cal.threshold))),
    }
    if episode_lengths is not None:
        out["interval"] = _episode_bootstrap(
            _per_episode(id_s, episode_lengths), ood_s, cal.threshold, reps, seed
        )
    return out


#: The quantities :func:`evaluate_model` gives an interval for.
INTERVAL_KEYS = ("fpr95", "auroc", "tpr_at_threshold", "fpr_at_threshold")


def _episode_bootstrap(
    episodes: list[np.ndarray], ood: np.ndarray, threshold: float, reps: int, seed: int
) -> dict[str, list[float]]:
    from scipy.stats import bootstrap

    if len(episodes) < 2:
        raise CalibrationError("an interval over episodes needs at least 2 episodes")

    def stat(ep_idx, ood_idx):
        ids = np.concatenate([episodes[i] for i in ep_idx.astype(int)])
        o = ood[ood_idx.astype(int)]
        return np.array([fpr_at_tpr(ids, o), auroc(ids, o), np.mean(accepts(ids, threshold)),
                         np.mean(accepts(o, threshold))])  # fmt: skip

    res = bootstrap(
        (np.arange(len(episodes), dtype=float), np.arange(ood.size, dtype=float)),
        stat,
        vectorized=False,
        n_resamples=reps,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    lo, hi = res.confidence_interval
    return {k: [float(a), float(b)] for k, a, b in zip(INTERVAL_KEYS, lo, hi, strict=True)}


def plot_calibration(
    id_scores: np.ndarray,
    threshold: float,
    out: str | Path,
    ood: dict[str, np.ndarray] | None = None,
    title: str = "",
) -> None:
    """Histograms of the ID scores (and of each OOD set in ``ood``) with the threshold: the
    whole range on the left (log counts), the ID band around the threshold on the right."""
    require("matplotlib", "train")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = {"in-distribution": np.asarray(id_scores, dtype=float)}
    sets.update({f"OOD: {k}": np.asarray(v, dtype=float) for k, v in (ood or {}).items()})
    sets = {k: v[np.isfinite(v)] for k, v in sets.items()}
    ids = sets["in-distribution"]
    band = max(float(ids.max()) - threshold, 1e-6)
    zoom = (threshold - 2.0 * band, float(ids.max()) + 0.25 * band)
    fig, (whole, near) = plt.subplots(1, 2, figsize=(11, 3.6))
    allv = np.concatenate(list(sets.values()))
    edges = np.linspace(allv.min(), allv.max(), 80)
    for name, v in sets.items():
        whole.hist(v, bins=edges, alpha=0.5, label=f"{name} ({v.size})", log=True)
        near.hist(v[(v >= zoom[0]) & (v <= zoom[1])], bins=np.linspace(*zoom, 60), alpha=0.5)
    for ax, label in ((whole, "all scores"), (near, "near the threshold")):
        ax.axvline(threshold, color="tab:red", ls="--", lw=1)
        ax.set_xlabel("score (higher = in-distribution)")
        ax.set_title(label, fontsize=10)
    whole.legend(fontsize=7)
    near.text(threshold, near.get_ylim()[1] * 0.95, f" threshold {threshold:.4g}",
              color="tab:red", fontsize=8, va="top")  # fmt: skip
    fig.suptitle(title or "Calibration")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
