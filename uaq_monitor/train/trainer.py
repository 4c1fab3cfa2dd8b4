"""One DQN trainer for DQN, QR-DQN and the bootstrapped ensemble, with eq. 7's regulariser.

The loop follows Stable-Baselines3's step counting, which the paper used (Table 3):

* every env step increments ``step``; the first ``learning_starts`` steps take uniform random
  actions, later steps are epsilon-greedy, epsilon decaying linearly from
  ``exploration_initial_eps`` to ``exploration_final_eps`` over ``exploration_fraction`` of
  ``total_steps``;
* every ``target_update_interval`` env steps the online weights are copied to the target;
* every ``train_freq`` env steps, once ``step > learning_starts``, ``gradient_steps`` gradient
  steps are taken on batches of ``batch_size`` uniformly sampled transitions.

Each gradient step minimises (eq. 7)

    td_loss(batch) + reg_weight * mean_{s~ in U} max(logsumexp_a Q(s~, a) - e_out, 0)^2

with a fresh batch of OOD training states U drawn from the configured source; with
``reg_weight == 0`` no OOD batch is drawn and the step is vanilla DQN / QR-DQN.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from uaq_monitor.envs import make_env
from uaq_monitor.envs.rollouts import (
    EVAL_SEED_OFFSET,
    SELECT_SEED_OFFSET,
    RolloutResult,
    rollout,
)
from uaq_monitor.errors import ConfigError
from uaq_monitor.train.config import TrainConfig
from uaq_monitor.train.heads import make_head
from uaq_monitor.train.losses import energy, unknown_aware_loss
from uaq_monitor.train.networks import (
    build_q_network,
    greedy_policy,
    input_dtype,
    is_image_space,
    numpy_actor,
    ood_score,
    q_from_output,
    to_input,
)
from uaq_monitor.train.ood import make_ood_source
from uaq_monitor.train.replay import ReplayBatch, ReplayBuffer


def linear_epsilon(config: TrainConfig, step: int) -> float:
    """SB3's linear schedule: epsilon after ``step`` env steps."""
    end = config.exploration_fraction * config.total_steps
    if end <= 0 or step >= end:
        return config.exploration_final_eps
    frac = step / end
    start = config.exploration_initial_eps
    return start + frac * (config.exploration_final_eps - start)


@dataclass
class TrainResult:
    """What a run produced. ``evaluation.states`` are the in-distribution evaluation states."""

    config: TrainConfig
    q_net: torch.nn.Module
    evaluation: RolloutResult
    wall_time_s: float
    train_time_s: float
    n_updates: int
    log: list[dict] = field(default_factory=list)
    out_dir: Path | None = None

    @property
    def steps_per_second(self) -> float:
        """Environment steps per second of the training loop (evaluation excluded)."""
        return self.config.total_steps / self.train_time_s

    @property
    def eval_return(self) -> float:
        return self.evaluation.mean_return

    def scores(self, states: np.ndarray) -> np.ndarray:
        return ood_score(self.q_net, states)


class _Learner:
    """The gradient step of one run: the TD loss of its head plus eq. 7's regulariser."""

    def __init__(self, config: TrainConfig, q_net, target_net, ood_source) -> None:
        self.c = config
        self.q_net = q_net
        self.target_net = target_net
        self.ood_source = ood_source
        self.head = make_head(config.q_kind, config.td_loss)
        self.device = torch.device(config.device)
        self.params = [p for p in q_net.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(
            self.params, lr=config.learning_rate, eps=config.adam_eps, fused=True
        )
        # Per-step losses, read once per log row (a .item() per step would sync every step).
        self.losses: list[tuple[torch.Tensor, torch.Tensor | None]] = []  # (td, reg)
        self._last_out: tuple[torch.Tensor, torch.Tensor | None] | None = None

    def _targets(self, b: ReplayBatch, next_a: torch.Tensor | None = None) -> torch.Tensor:
        """TD targets of batch ``b`` from the target network (no grad): [B] (DQN), [B, N]
        (QR-DQN) or [B, K] (ensemble). ``next_a`` is double DQN's next action from the online
        network (``_online_next``); None = the target network's own argmax."""
        with torch.no_grad():
            return self.head.targets(self.target_net(b.next_obs), b, self.c.gamma, next_a)

    def _online_next(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Double DQN's next actions from the online network ([B]; the ensemble [B, K])."""
        with torch.no_grad():
            return self.head.next_actions(self.q_net(next_obs))

    def train_phase(self, buffer: ReplayBuffer, rng: np.random.Generator) -> None:
        """``gradient_steps`` gradient steps on fresh batches.

        The target network does not change inside a phase (it is copied on env steps), so the
        phase's batches and OOD states are drawn at once and, without double DQN, the TD
        targets are computed for blocks of steps: the same numbers as step by step, with fewer
        small calls. Blocks of ~1024 rows keep the activations in cache.
        """
        c = self.c
        bs, n = c.batch_size, c.gradient_steps
        phase = buffer.sample(bs * n, rng)
        ood_all = None
        if self.ood_source is not None and c.reg_weight > 0:
            ood_all = torch.from_numpy(self.ood_source(phase.obs.numpy(), rng))
        if phase.obs.dim() == 4:  # frames [B, C, H, W] in the networks' NHWC layout
            phase = phase._replace(obs=_nhwc(phase.obs), next_obs=_nhwc(phase.next_obs))
            ood_all = None if ood_all is None else _nhwc(ood_all)
        if self.device.type != "cpu":
            phase = ReplayBatch(*(None if t is None else t.to(self.device) for t in phase))
            ood_all = None if ood_all is None else ood_all.to(self.device)
        block = max(1, 1024 // bs)
        # the first n_ood of each step's OOD states (all of them by default: the same draws)
        n_ood = max(1, round(c.ood_fraction * bs))
        for start in range(0, n, block):
            stop = min(n, start + block)
            targets = None
            if not c.double_dqn:
                targets = self._targets(_rows(phase, start * bs, stop * bs))
            for i in range(start, stop):
                lo, hi = i * bs, (i + 1) * bs
                b = _rows(phase, lo, hi)
                if targets is None:
                    target = self._targets(b, self._online_next(b.next_obs))
                else:
                    target = targets[lo - start * bs : hi - start * bs]
                ood = None if ood_all is None else ood_all[lo : lo + n_ood]
                self._step(b, target, ood)

    def _step(self, b: ReplayBatch, target: torch.Tensor, ood: torch.Tensor | None) -> None:
        c = self.c
        if ood is not None:
            # One forward pass over ID and OOD states (no batch-norm, so this equals two).
            out_all = self.q_net(torch.cat([b.obs, ood]))
            out, out_ood = out_all[: b.obs.shape[0]], out_all[b.obs.shape[0] :]
        else:
            out, out_ood = self.q_net(b.obs), None
        td = self.head.td_loss(out, b, target)
        q_ood = None if out_ood is None else self.head.q_values(out_ood)
        loss, reg = unknown_aware_loss(td, q_ood, c.reg_weight, c.e_out)
        for p in self.params:
            p.grad = None
        loss.backward()
        if c.max_grad_norm is not None:
            clip_grad_norm(self.params, c.max_grad_norm)
        self.optimizer.step()
        self.losses.append((td.detach(), reg))
        self._last_out = (out.detach(), None if out_ood is None else out_ood.detach())

    def pop_stats(self) -> dict[str, float]:
        """Mean losses since the last call, and the mean energies of the last ID / OOD batch."""
        if not self.losses:
            return {}
        td = torch.stack([t for t, _ in self.losses]).mean().item()
        regs = [r.detach() for _, r in self.losses if r is not None]
        reg = torch.stack(regs).mean().item() if regs else 0.0
        self.losses.clear()
        out, out_ood = self._last_out
        e_id = energy(q_from_output(out)).mean().item()
        e_ood = float("nan") if out_ood is None else energy(q_from_output(out_ood)).mean().item()
        return {"td_loss": td, "reg_loss": reg, "energy_id": e_id, "energy_ood": e_ood}


def clip_grad_norm(params: list[torch.Tensor], max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_`` for CPU float32 parameters (the same operations, in
    the same order), without its per-call grouping of tensors by device and dtype."""
    grads = [p.grad for p in params if p.grad is not None]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


def _nhwc(frames: torch.Tensor) -> torch.Tensor:
    return frames.contiguous(memory_format=torch.channels_last)


def _rows(batch: ReplayBatch, lo: int, hi: int) -> ReplayBatch:
    return ReplayBatch(*(None if t is None else t[lo:hi] for t in batch))


def _sync_target(target_net, q_net) -> None:
    with torch.no_grad():
        for t, s in zip(target_net.parameters(), q_net.parameters(), strict=True):
            t.copy_(s)


def train(
    config: TrainConfig,
    out_dir: str | Path | None = None,
    *,
    progress: bool = False,
    resume: bool = False,
) -> TrainResult:
    """Train one agent; write a checkpoint and ``metrics.jsonl`` to ``out_dir`` if given.

    With ``config.checkpoint_every`` the run's whole state is saved in ``out_dir/resume``
    every that many env steps (:mod:`uaq_monitor.train.resume`); ``resume=True`` continues
    from it when it is there (and starts afresh when it is not). The resume state is removed
    once the final checkpoint is written.

    While it runs, torch uses ``config.torch_threads`` threads and flushes denormals (Adam's
    second moments underflow into denormals, ~50x slower on x86); both process-wide settings
    are put back afterwards (flush-denormal to torch's default, off: torch has no getter).
    """
    config.validate()
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    torch.set_flush_denormal(True)
    try:
        return _train(config, out_dir, progress, resume)
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)


def check_spaces(env, env_id: str) -> None:
    """Raise :class:`ConfigError` unless ``env`` has what DQN needs: Discrete actions, Box
    observations."""
    import gymnasium as gym

    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ConfigError(
            f"{env_id} has a {env.action_space} action space; DQN needs a Discrete one"
        )
    if not isinstance(env.observation_space, gym.spaces.Box):
        raise ConfigError(f"{env_id} has a {env.observation_space} observation space; need a Box")


def _train(
    config: TrainConfig, out_dir: str | Path | None, progress: bool, resume: bool
) -> TrainResult:

    from uaq_monitor.train import resume as state

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)

    env = make_env(config.env_id, training=True)
    try:
        check_spaces(env, config.env_id)
    except ConfigError:
        env.close()
        raise
    space = env.observation_space
    obs_shape, obs_dtype = tuple(space.shape), input_dtype(space.dtype)
    n_actions = int(env.action_space.n)
    image = is_image_space(obs_shape, obs_dtype)
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)

    device = torch.device(config.device)
    q_net = build_q_network(config, obs_shape, obs_dtype, n_actions)
    if config.init_weights is not None:
        from safetensors.torch import load_file

        q_net.load_state_dict(load_file(config.init_weights), strict=True)
    q_net.to(device)
    if image:  # oneDNN's convolutions are ~25% faster on NHWC (measured: atari_speed.py)
        q_net.to(memory_format=torch.channels_last)
    target_net = copy.deepcopy(q_net)
    for p in target_net.parameters():
        p.requires_grad_(False)
    ood_source = None
    if config.reg_weight > 0:
        ood_source = make_ood_source(
            config.ood_source,
            env_id=config.env_id,
            obs_shape=obs_shape,
            low=low,
            high=high,
            std=config.ood_std,
            alpha=config.noise_alpha,
            noise=config.noise_kind,
            location=config.noise_location,
            image=image,
        )
    learner = _Learner(config, q_net, target_net, ood_source)
    ensemble = config.q_kind == "ensemble"
    buffer = ReplayBuffer(
        config.buffer_size,
        obs_shape,
        obs_dtype,
        n_heads=config.n_heads if ensemble else 0,
        bootstrap_prob=config.bootstrap_prob,
    )

    out_path = Path(out_dir) if out_dir is not None else None
    run_config = {k: v for k, v in config.to_dict().items() if k not in config.MECHANICS}
    counters = state.Counters()
    log: list[dict] = []
    if resume and out_path is not None and state.has_state(out_path):
        counters = state.load_state(
            out_path,
            config=run_config,
            defaults=TrainConfig().to_dict(),
            q_net=q_net,
            target_net=target_net,
            optimizer=learner.optimizer,
            buffer=buffer,
            rng=rng,
        )
        log = [row for row in _read_log(out_path) if row["step"] <= counters.step]
    log_file = None
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)
        log_file = open(out_path / "metrics.jsonl", "w", encoding="utf-8")  # noqa: SIM115
        log_file.writelines(json.dumps(row) + "\n" for row in log)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=config.total_steps,
            unit="step",
            desc=f"{config.algo} {config.env_id}",
            dynamic_ncols=True,
        )

    recent_returns: deque[float] = deque(counters.recent_returns, maxlen=20)
    episodes, n_updates = counters.episodes, counters.n_updates
    dirty = counters.dirty  # online weights changed since the last target copy
    start = counters.step
    if start == 0:
        head = int(rng.integers(config.n_heads)) if ensemble else 0
        obs, _ = env.reset(seed=config.seed)
    else:  # a resumed run: a new episode (the emulator's state is not saved)
        head = counters.head
        obs, _ = env.reset(seed=config.seed + start)
    ep_return = 0.0
    actor = numpy_actor(q_net) if device.type == "cpu" else None
    t0 = time.perf_counter() - counters.train_time_s
    last_log_t, last_log_step, bar_step = time.perf_counter(), start, start
    if bar is not None:
        bar.update(start)
    pick = _Selection(config)
    try:
        for step in range(start + 1, config.total_steps + 1):
            if step <= config.learning_starts or rng.random() < linear_epsilon(config, step - 1):
                action = int(rng.integers(n_actions))
            elif actor is not None:
                action = actor(obs)
            else:
                with torch.inference_mode():
                    raw = q_net(to_input(obs).unsqueeze(0).to(device))
                    q = raw[:, head] if ensemble else q_from_output(raw)
                    action = int(q.argmax(dim=1))
            next_obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            buffer.add(obs, action, float(reward), next_obs, terminated, done, rng)
            ep_return += float(reward)
            if done:
                recent_returns.append(ep_return)
                episodes += 1
                ep_return = 0.0
                obs, _ = env.reset()
                if ensemble:
                    head = int(rng.integers(config.n_heads))
            else:
                obs = next_obs

            if step % config.target_update_interval == 0 and dirty:
                _sync_target(target_net, q_net)
                dirty = False
            if step % config.train_freq == 0 and step > config.learning_starts:
                learner.train_phase(buffer, rng)
                n_updates += config.gradient_steps
                dirty = True

            selected = pick.maybe(step, q_net)
            if step % config.log_interval == 0 or step == config.total_steps:
                now = time.perf_counter()
                row = {
                    **({} if selected is None else {"select_return": selected}),
                    "step": step,
                    "episodes": episodes,
                    "recent_return": float(np.mean(recent_returns)) if recent_returns else None,
                    "epsilon": linear_epsilon(config, step),
                    "n_updates": n_updates,
                    "steps_per_s": (step - last_log_step) / max(now - last_log_t, 1e-9),
                    "wall_s": now - t0,
                    **learner.pop_stats(),
                }
                last_log_t, last_log_step = now, step
                log.append(row)
                if log_file is not None:
                    log_file.write(json.dumps(row) + "\n")
                if bar is not None:
                    bar.update(step - bar_step)
                    bar_step = step
                    bar.set_postfix(_postfix(row), refresh=False)
            if (
                out_path is not None
                and config.checkpoint_every
                and (step % config.checkpoint_every == 0 and step < config.total_steps)
            ):
                log_file.flush()
                state.save_state(
                    out_path,
                    config=run_config,
                    counters=state.Counters(
                        step, episodes, n_updates, dirty, head, time.perf_counter() - t0,
                        tuple(recent_returns),
                    ),
                    q_net=q_net,
                    target_net=target_net,
                    optimizer=learner.optimizer,
                    buffer=buffer,
                    rng=rng,
                )  # fmt: skip
        train_time = time.perf_counter() - t0
    finally:
        env.close()
        if bar is not None:
            bar.close()
        if log_file is not None:
            log_file.close()

    q_net.cpu().eval()
    config = pick.keep_best(q_net)
    evaluation = rollout(
        greedy_policy(q_net),
        config.env_id,
        config.eval_episodes,
        seed=EVAL_SEED_OFFSET + config.seed,
    )
    result = TrainResult(
        config=config,
        q_net=q_net,
        evaluation=evaluation,
        wall_time_s=time.perf_counter() - t0,
        train_time_s=train_time,
        n_updates=n_updates,
        log=log,
        out_dir=out_path,
    )
    if out_path is not None:
        from uaq_monitor.train.checkpoint import save_checkpoint

        save_checkpoint(result, out_path, space=space, n_actions=n_actions)
        state.discard_state(out_path)
    return result


class _Selection:
    """``TrainConfig.select_every``: the online network's greedy return every that many steps
    (after ``learning_starts``), and a copy of the best weights; :meth:`keep_best` loads them
    at the end (the last weights are evaluated too) and returns the config with the pick in
    its ``extra``."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.best: float | None = None
        self.best_step = 0
        self.best_state: dict | None = None
        self.last_step = 0

    def score(self, q_net) -> float:
        c = self.config
        on_cpu = next(q_net.parameters()).device.type == "cpu"
        net = q_net if on_cpu else copy.deepcopy(q_net).cpu()
        was_training = net.training
        net.eval()
        try:
            return rollout(greedy_policy(net), c.env_id, c.select_episodes,
                           seed=SELECT_SEED_OFFSET + c.seed).mean_return  # fmt: skip
        finally:
            net.train(was_training)

    def maybe(self, step: int, q_net) -> float | None:
        c = self.config
        if not c.select_every or step % c.select_every or step <= c.learning_starts:
            return None
        ret = self.score(q_net)
        self.last_step = step
        if self.best is None or ret > self.best:
            self.best, self.best_step = ret, step
            self.best_state = copy.deepcopy(q_net.state_dict())
        return ret

    def keep_best(self, q_net) -> TrainConfig:
        c = self.config
        if self.best_state is None:
            return c
        if self.last_step != c.total_steps:  # the last weights compete too
            last = self.score(q_net)
            if last > self.best:
                self.best, self.best_step = last, c.total_steps
        if self.best_step != c.total_steps:
            q_net.load_state_dict(self.best_state)
        extra = {**c.extra, "selected_step": self.best_step,
                 "selected_return": self.best, "select_episodes": c.select_episodes}  # fmt: skip
        return dataclasses.replace(c, extra=extra)


def _read_log(out_dir: Path) -> list[dict]:
    path = out_dir / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line]


def _postfix(row: dict) -> dict[str, str]:
    def f(key: str, fmt: str) -> str:
        v = row.get(key)
        return "-" if v is None or v != v else format(v, fmt)

    # the return of the exploring policy (epsilon-greedy): the greedy one is the report's
    return {
        "train_ret": f("recent_return", ".1f"),
        "eps": f("epsilon", ".2f"),
        "td": f("td_loss", ".3g"),
        "E_id": f("energy_id", ".2f"),
        "E_ood": f("energy_ood", ".2f"),
    }
