"""The task-set policy: PPO choosing a response set from what the detector makes of an
observation (seed 000, Sec. III-A, isolated learning; Sec. IV, adaptation).

Seed 000's values (policy LR 0.000407, value LR 6.662e-5, one hidden layer of 64, clip 0.202,
gamma 0.911, lambda 0.889, entropy and value coefficients 0.0418, 500 episodes) are
`PPOConfig`'s defaults, shared with the ABA learner. Chosen here: 32 observations an episode,
4 update epochs over each episode in minibatches of 32.

The actor is observation -> tanh(64) -> one logit per slot; slots that hold no task are
masked out. A task learned by transfer gets a free slot whose output row (weights and bias)
starts as a copy of its parent's: the new action is chosen where the parent's was, until
feedback tells them apart. `feedback` is the online step: one transition, advantage
reward - V(s), the same clipped loss.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import cast

import numpy as np
import torch
from torch import nn

from capa.core.errors import CapaError, InputError
from capa.rl.learners.ppo import PPOConfig
from capa.rl.nn import ppo
from capa.rl.nn.threads import torch_threads
from capa.rl.taskset.env import HRITaskSelect


@dataclass(frozen=True)
class TaskSetConfig(PPOConfig):
    episodes: int = 500  # seed 000
    episode_length: int = 32  # observations per episode
    minibatch: int = 32
    max_tasks: int = 64  # action slots; tasks beyond it need a policy with more
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.episodes, self.episode_length, self.minibatch, self.max_tasks, self.update_epochs) < 1:
            raise InputError("policy episodes, episode length, minibatch, max tasks and update epochs must be positive")


class TaskSetPolicy(nn.Module):
    def __init__(self, obs_dim: int, max_tasks: int, hidden: int = 64) -> None:
        super().__init__()
        self.actor = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, max_tasks))
        self.critic = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def distribution(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.distributions.Categorical:
        logits = self.actor(obs).masked_fill(~mask, -1e9)
        return torch.distributions.Categorical(logits=logits)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    @torch.no_grad()
    def copy_slot(self, parent: int, slot: int) -> None:
        """Initialise action `slot` from action `parent` (a task learned by transfer)."""
        out = cast(nn.Linear, self.actor[-1])
        out.weight[slot] = out.weight[parent]
        out.bias[slot] = out.bias[parent]

    @torch.no_grad()
    def greedy(self, obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
        # The most probable action is the largest masked logit: no distribution needs building
        # (a Categorical costs more than the network on one observation).
        logits = self.actor(torch.from_numpy(obs)).masked_fill(~torch.from_numpy(mask.astype(bool)), -1e9)
        return logits.argmax(-1).numpy()


class Trainer:
    """PPO (`capa.rl.nn.ppo`) over `HRITaskSelect` episodes; the optimisers persist for online feedback."""

    def __init__(self, policy: TaskSetPolicy, config: TaskSetConfig) -> None:
        self.policy, self.config = policy, config
        self.optimisers = ppo.Optimisers(
            policy.actor.parameters(), policy.critic.parameters(), config.policy_lr, config.value_lr
        )
        self.gen = torch.Generator().manual_seed(config.seed)

    def update(
        self,
        obs: torch.Tensor,
        mask: torch.Tensor,
        actions: torch.Tensor,
        old_logp: torch.Tensor,
        advantages: torch.Tensor,
        returns: torch.Tensor,
    ) -> None:
        c = self.config
        loss = ppo.clipped_loss(
            self.policy.distribution(obs, mask),
            actions,
            old_logp,
            advantages,
            self.policy.value(obs),
            returns,
            clip=c.clip,
            ent_coef=c.ent_coef,
            vf_coef=c.vf_coef,
        )
        self.optimisers.step(loss)

    def episode(self, env: HRITaskSelect, seed: int | None = None) -> tuple[float, float]:
        """Collect one episode, then `update_epochs` passes of minibatch updates over it.
        Returns the episode's return and share of right sets."""
        c = self.config
        obs, info = env.reset(seed=seed)
        mask = torch.from_numpy(info["action_mask"].astype(bool))
        rows, actions, rewards = [], [], []
        done = False
        with torch.no_grad():
            while not done:
                s = torch.from_numpy(obs)
                probs = torch.softmax(self.policy.actor(s).masked_fill(~mask, -1e9), dim=-1)
                action = int(torch.multinomial(probs, 1, generator=self.gen))
                obs, reward, done, _, info = env.step(action)
                rows.append(s)
                actions.append(action)
                rewards.append(reward)
            n = len(rewards)
            obs_t, act_t = torch.stack(rows), torch.tensor(actions)
            # Log-probabilities and values of the whole episode in one pass each.
            logp_t = self.policy.distribution(obs_t, mask.expand(n, -1)).log_prob(act_t)
            val_t = self.policy.value(obs_t)
        rew_t = torch.tensor(rewards, dtype=torch.float32)
        # The episode terminates: nothing is bootstrapped past its end.
        next_values = torch.cat([val_t[1:], torch.zeros(1)])
        ends = torch.zeros(n)
        ends[-1] = 1.0
        advantages = ppo.gae(rew_t, val_t, next_values, torch.zeros(n), ends, c.gamma, c.gae_lambda)
        returns = advantages + val_t
        masks = mask.expand(n, -1)
        for _ in range(c.update_epochs):
            order = torch.randperm(n, generator=self.gen)
            for start in range(0, n, c.minibatch):
                mb = order[start : start + c.minibatch]
                self.update(obs_t[mb], masks[mb], act_t[mb], logp_t[mb], ppo.normalised(advantages[mb]), returns[mb])
        return float(rew_t.sum()), float((rew_t > 0).float().mean())

    def feedback(self, obs: np.ndarray, mask: np.ndarray, action: int, reward: float) -> None:
        """One online update from one observation's environmental feedback."""
        s = torch.from_numpy(obs)[None]
        m = torch.from_numpy(mask.astype(bool))[None]
        a = torch.tensor([action])
        with torch.no_grad():
            old_logp = self.policy.distribution(s, m).log_prob(a)
            advantage = torch.tensor([reward]) - self.policy.value(s)
        self.update(s, m, a, old_logp, advantage, torch.tensor([reward], dtype=torch.float32))


def grow(trainer: Trainer, slots: int) -> Trainer:
    """The same policy with `slots` actions (more than now), what it learned kept exactly.

    The observation has PER_TASK features per slot, then the decision one-hot; the new slots'
    features enter both first layers with zero weights (so every existing output is unchanged up to
    float rounding), the one-hot's weights move with it, and the new output rows start at zero
    (a task placed there by transfer gets its parent's row, `copy_slot`). Adam's moments grow
    the same way, zeros for the new entries, so online learning continues where it was."""
    from capa.rl.taskset.env import PER_TASK, feature_size

    old, c = trainer.policy, trainer.config
    before = cast(nn.Linear, old.actor[-1]).out_features
    if slots <= before:
        raise CapaError(f"a policy grows, it does not shrink ({before} -> {slots} actions)")
    config = replace(c, max_tasks=slots)
    new = TaskSetPolicy(feature_size(slots), slots, c.hidden)
    keep = PER_TASK * before  # per-slot features of the old slots; the one-hot follows them

    def widen(w: torch.Tensor) -> torch.Tensor:  # (hidden, old obs) -> (hidden, new obs)
        out = torch.zeros(w.shape[0], feature_size(slots), dtype=w.dtype)
        out[:, :keep], out[:, PER_TASK * slots :] = w[:, :keep], w[:, keep:]
        return out

    def taller(w: torch.Tensor) -> torch.Tensor:  # (old slots, ...) -> (new slots, ...)
        out = torch.zeros((slots, *w.shape[1:]), dtype=w.dtype)
        out[:before] = w
        return out

    reshape = {"actor.0.weight": widen, "critic.0.weight": widen, "actor.2.weight": taller, "actor.2.bias": taller}
    state = {k: reshape.get(k, lambda w: w)(v) for k, v in old.state_dict().items()}
    new.load_state_dict(state)
    grown = Trainer(new, config)
    grown.gen.set_state(trainer.gen.get_state())
    for opt_old, opt_new, prefix in (
        (trainer.optimisers.policy, grown.optimisers.policy, "actor"),
        (trainer.optimisers.value, grown.optimisers.value, "critic"),
    ):
        names = [k for k in old.state_dict() if k.startswith(prefix)]
        saved = opt_old.state_dict()
        for index, name in enumerate(names):
            moments = saved["state"].get(index)
            if moments is None:
                continue
            for key in ("exp_avg", "exp_avg_sq"):
                if key in moments:
                    moments[key] = reshape.get(name, lambda w: w)(moments[key])
        opt_new.load_state_dict(saved)
    return grown


def train(
    env: HRITaskSelect,
    config: TaskSetConfig,
    progress: Callable[[int], None] = lambda episode: None,
    on_episode: Callable[[dict], None] = lambda point: None,
) -> tuple[TaskSetPolicy, Trainer, list[dict]]:
    """Isolated learning: `config.episodes` PPO episodes; the curve has each one's return
    and share of right response sets (`on_episode` sees each point as it is made)."""
    torch.manual_seed(config.seed)
    policy = TaskSetPolicy(env.observation_space.shape[0], int(env.action_space.n), config.hidden)
    trainer = Trainer(policy, config)
    curve = []
    with torch_threads():
        for episode in range(config.episodes):
            ret, right = trainer.episode(env, seed=config.seed * 100_003 + episode)
            curve.append({"episode": episode, "return": ret, "accuracy": right})
            on_episode(curve[-1])
            progress(episode + 1)
    return policy, trainer, curve


def to_bytes(policy: TaskSetPolicy, config: TaskSetConfig, obs_dim: int, trainer: Trainer | None = None) -> bytes:
    """Weights, settings and - once it learns online - the optimisers' state, so a resumed
    deployment continues exactly as an uninterrupted one would."""
    saved = {"state": policy.state_dict(), "obs_dim": obs_dim, "config": asdict(config)}
    if trainer is not None:
        saved["optim"] = {
            "actor": trainer.optimisers.policy.state_dict(),
            "critic": trainer.optimisers.value.state_dict(),
        }
    buffer = io.BytesIO()
    torch.save(saved, buffer)
    return buffer.getvalue()


def from_bytes(blob: bytes) -> tuple[TaskSetPolicy, TaskSetConfig, dict | None]:
    """The stored policy (and optimiser state, if any); a clear error, and the way out, when
    it cannot be read."""
    try:
        saved = torch.load(io.BytesIO(blob), weights_only=True)
        config = TaskSetConfig(**saved["config"])
        policy = TaskSetPolicy(int(saved["obs_dim"]), config.max_tasks, config.hidden)
        policy.load_state_dict(saved["state"])
    except Exception as exc:  # noqa: BLE001 - any failure to read it means the same to the user
        raise CapaError(
            f"the stored task-set policy cannot be read ({type(exc).__name__}); "
            "train it again with `capa kb build --retrain-policy`"
        ) from None
    return policy, config, saved.get("optim")


def restore(trainer: Trainer, optim: dict | None) -> None:
    if optim:
        trainer.optimisers.policy.load_state_dict(optim["actor"])
        trainer.optimisers.value.load_state_dict(optim["critic"])
