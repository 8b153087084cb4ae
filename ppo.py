"""A small PPO (Schulman et al. 2017) with a value head, for any gymnasium Box-action env.

Read top to bottom: `PPOConfig` (hyperparameters, defaults from the authors' OpenAI
baselines ppo1 setting, github.com/openai/baselines, which the paper's authors' code forks), `Agent` (policy, value function and the
normalisers they depend on, savable as one file), `gae` (generalised advantage
estimation), and `PPO.learn` (rollout of several env copies in lockstep with batched
torch inference, then clipped-objective updates).

This file knows nothing about relay networks. Relay's hand-over and bonus come in through
one optional callable, `step_hook(next_obs) -> (terminate, bonus)`, applied to every
lockstep batch of raw next observations: `terminate` ends those episodes (a true
termination: no bootstrap), `bonus` is added to their reward (paper Eq. 4 uses it for
alpha * g(s_tf)). Truncation by a time limit is not termination: the return is
bootstrapped with V at the cut.

Units: rewards are divided by a running std of the discounted return while training
(as CleanRL/SB3 do), but `Agent.value` always answers in the units of the true return.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn


class NonFiniteError(FloatingPointError):
    """Raised when an observation, value or loss is NaN or infinite."""


@dataclass
class PPOConfig:
    n_envs: int = 8  # env copies stepped in lockstep
    n_steps: int = 256  # steps per env per update (n_envs * n_steps = 2048 samples)
    epochs: int = 10  # passes over each batch
    minibatch: int = 64  # samples per Adam step
    lr: float = 3e-4  # Adam learning rate, linearly annealed to 0 over `learn`'s budget
    anneal_lr: bool = True
    gamma: float = 0.99  # discount
    lam: float = 0.95  # GAE lambda
    clip: float = 0.2  # PPO ratio clip
    ent_coef: float = 0.0  # entropy bonus
    vf_coef: float = 0.5  # value loss weight
    max_grad_norm: float = 0.5  # gradient clipping
    hidden: tuple[int, ...] = (64, 64)  # tanh MLP sizes, same for policy and value nets
    init_log_std: float = 0.0  # state-independent log std of the Gaussian policy at start
    norm_obs: bool = True  # running mean/std observation normalisation
    norm_reward: bool = True  # divide rewards by a running std of the discounted return
    obs_clip: float = 10.0  # clip normalised observations to +-obs_clip


class RunningMeanStd(nn.Module):
    """Running mean and variance (Chan et al. parallel update), kept as buffers so they save."""

    def __init__(self, shape: Sequence[int] = ()):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: np.ndarray):
        # numpy views of the buffers: per-step updates stay cheap (torch ops on tiny arrays are not)
        mean, var, count = self.mean.numpy(), self.var.numpy(), self.count.numpy()
        b_mean, b_var, b = x.mean(0), x.var(0), x.shape[0]
        delta, tot = b_mean - mean, count + b
        var[...] = (var * count + b_var * b + delta ** 2 * count * b / tot) / tot
        mean += delta * b / tot
        count += b


def mlp(sizes: Sequence[int], out_scale: float) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_scale if last else np.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin] if last else [lin, nn.Tanh()]
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """Gaussian policy pi(a|s) = N(mu(s), diag(exp(log_std))^2) and value function V(s).

    Takes raw observations; normalisation is inside, so a saved agent is self-contained.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64, 64), init_log_std: float = 0.0,
                 obs_clip: float = 10.0):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden, self.obs_clip = obs_dim, act_dim, tuple(hidden), obs_clip
        self.pi = mlp([obs_dim, *hidden, act_dim], 0.01)
        self.v = mlp([obs_dim, *hidden, 1], 1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.obs_rms = RunningMeanStd((obs_dim,))
        self.register_buffer("ret_std", torch.tensor(1.0))  # V net predicts return / ret_std

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) raw -> (B, obs_dim) normalised, clipped."""
        z = (obs - self.obs_rms.mean.float()) / torch.sqrt(self.obs_rms.var.float() + 1e-8)
        return z.clamp(-self.obs_clip, self.obs_clip)

    def act(self, obs, deterministic: bool = True, generator: torch.Generator | None = None) -> np.ndarray:
        """Actions (B, act_dim) for raw observations (B, obs_dim); the mean if deterministic."""
        with torch.no_grad():
            mean = self.pi(self.normalize(torch.as_tensor(obs, dtype=torch.float32)))
            if not deterministic:
                mean = mean + torch.exp(self.log_std) * torch.randn(mean.shape, generator=generator)
        return mean.numpy()

    def value(self, obs) -> torch.Tensor:
        """V(s) in true return units for raw observations (B, obs_dim) -> (B,); differentiable."""
        return self.v(self.normalize(torch.as_tensor(obs, dtype=torch.float32))).squeeze(-1) * self.ret_std

    def config(self) -> dict:
        return dict(obs_dim=self.obs_dim, act_dim=self.act_dim, hidden=self.hidden, obs_clip=self.obs_clip)

    def save(self, path) -> None:
        torch.save({"config": self.config(), "state_dict": self.state_dict()}, path)

    @classmethod
    def load(cls, path) -> "Agent":
        """Load an agent saved by `save`; raises ValueError on a file that is not one."""
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            agent = cls(**ckpt["config"])
            agent.load_state_dict(ckpt["state_dict"])
        except Exception as e:  # torch raises many kinds on a truncated or foreign file
            raise ValueError(f"{path}: not a readable agent checkpoint ({type(e).__name__}: {e})") from None
        return agent


def gae(rewards, values, next_values, dones, gamma: float, lam: float):
    """Generalised advantage estimation over a (T, N) batch (Schulman et al. 2016, Eq. 16).

    rewards, values, dones: (T, N); next_values (T, N) is V(s_{t+1}) of the step's own next
    state. dones[t] = 1 where step t ended its episode by termination *or* truncation;
    truncation's bootstrap has already been folded into rewards[t] by the caller.
        delta_t = r_t + gamma * V(s_{t+1}) * (1 - done_t) - V(s_t)
        A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1}
    Returns (advantages, returns = advantages + values), both (T, N).
    """
    not_done = 1.0 - dones
    deltas = rewards + gamma * next_values * not_done - values
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1], dtype=rewards.dtype)
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * lam * not_done[t] * last
        adv[t] = last
    return adv, adv + values


def gaussian_log_prob(u: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log N(a; mean, diag(std^2)) summed over action dims, from u = (a - mean) / std: (B, A) -> (B,)."""
    return (-0.5 * u ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


def _check_finite(name: str, x):
    if not np.all(np.isfinite(x)):
        raise NonFiniteError(f"non-finite {name} (NaN or inf) during PPO training")


def clip_grad_norm(params: list, max_norm: float) -> None:
    """Scale all gradients by min(1, max_norm / (||g|| + 1e-6)), ||g|| the norm of them all
    concatenated: torch's clip_grad_norm_ with the same ops (same numbers), without its
    per-call grouping by device and dtype (~80 us of a ~1.1 ms minibatch step here)."""
    grads = [p.grad for p in params if p.grad is not None]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


StepHook = Callable[[np.ndarray], "tuple[np.ndarray, np.ndarray]"]


class PPO:
    """PPO on `n_envs` copies of an env stepped in lockstep.

    env_fns: one callable per copy, each returning a fresh gymnasium env with a Box action
    space. step_hook: see the module docstring. seed: seeds env resets and action noise.
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], config: PPOConfig = PPOConfig(),
                 agent: Agent | None = None, step_hook: StepHook | None = None, seed: int = 0):
        self.cfg, self.step_hook = config, step_hook
        self.envs = [f() for f in env_fns]
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"PPO needs a Box action space, got {space}")
        self.act_low, self.act_high = space.low, space.high
        obs_dim, act_dim = self.envs[0].observation_space.shape[0], space.shape[0]
        self.agent = agent or Agent(obs_dim, act_dim, config.hidden, config.init_log_std, config.obs_clip)
        self.params = list(self.agent.parameters())
        self.opt = torch.optim.Adam(self.params, lr=config.lr, eps=1e-5, fused=True)
        self.gen = torch.Generator().manual_seed(seed)
        self.obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(self.envs)]).astype(np.float32)
        self.ret_rms = RunningMeanStd(())
        self.disc_ret = np.zeros(len(self.envs))  # running discounted return, for reward scaling
        self.ep_ret, self.ep_len = np.zeros(len(self.envs)), np.zeros(len(self.envs), int)
        self.samples = 0

    def _values(self, obs: np.ndarray) -> np.ndarray:
        """V in the scaled units the value net is trained in, (B,)."""
        with torch.no_grad():
            return self.agent.v(self.agent.normalize(torch.as_tensor(obs))).squeeze(-1).numpy()

    def rollout(self):
        """Collect n_steps x n_envs transitions. Returns the batch and finished-episode stats."""
        cfg, agent, N = self.cfg, self.agent, len(self.envs)
        T = cfg.n_steps
        z_b = np.zeros((T, N, self.obs.shape[1]), np.float32)
        act_b = np.zeros((T, N, self.act_low.shape[0]), np.float32)
        logp_b, rew_b, done_b, val_b = (np.zeros((T, N), np.float32) for _ in range(4))
        finished = []  # (return, length, ended_by_hook) of episodes that ended
        std = torch.exp(agent.log_std.detach())
        for t in range(T):
            if cfg.norm_obs:
                agent.obs_rms.update(self.obs)
            with torch.no_grad():
                z = agent.normalize(torch.as_tensor(self.obs))
                mean, v = agent.pi(z), agent.v(z).squeeze(-1)
                noise = torch.randn(mean.shape, generator=self.gen)
                a = mean + std * noise
                logp = gaussian_log_prob(noise, agent.log_std.detach())
            a_np = a.numpy()
            clipped = np.clip(a_np, self.act_low, self.act_high)
            next_obs = np.empty_like(self.obs)
            rew, term, trunc = np.zeros(N), np.zeros(N, bool), np.zeros(N, bool)
            for i, env in enumerate(self.envs):
                next_obs[i], rew[i], term[i], trunc[i], _ = env.step(clipped[i])
            _check_finite("observation", next_obs)
            hooked = np.zeros(N, bool)
            if self.step_hook is not None:
                hooked, bonus = self.step_hook(next_obs)
                hooked = hooked & ~term  # an env failure ends the episode without the bonus
                rew = rew + np.where(hooked, bonus, 0.0)
                term = term | hooked
            trunc = trunc & ~term
            self.ep_ret += rew
            self.ep_len += 1
            # reward scaling by the std of the running discounted return
            self.disc_ret = self.disc_ret * cfg.gamma + rew
            if cfg.norm_reward:
                self.ret_rms.update(self.disc_ret)
                agent.ret_std.fill_(float(np.sqrt(self.ret_rms.var.item())) + 1e-8)
            scaled = rew / float(agent.ret_std)
            if trunc.any():  # a time-limit cut is not a death: bootstrap with gamma * V(s_T) (Pardo et al., ICML 2018)
                scaled[trunc] += cfg.gamma * self._values(next_obs[trunc])
            done = term | trunc
            z_b[t], act_b[t], logp_b[t], val_b[t] = z.numpy(), a_np, logp.numpy(), v.numpy()
            rew_b[t], done_b[t] = scaled, done
            for i in np.flatnonzero(done):
                finished.append((self.ep_ret[i], self.ep_len[i], bool(hooked[i]), bool(term[i])))
                self.ep_ret[i], self.ep_len[i], self.disc_ret[i] = 0.0, 0, 0.0
                next_obs[i] = self.envs[i].reset()[0]
            self.obs = next_obs
        # V(s_{t+1}) for GAE: the next step's value (where the episode went on), V of the last obs at the end
        nval_b = np.concatenate([val_b[1:], self._values(self.obs)[None]])
        self.samples += T * N
        return (z_b, act_b, logp_b, rew_b, done_b, val_b, nval_b), finished

    def update(self, batch, lr: float) -> dict:
        """PPO-clip epochs over one batch (Schulman et al. 2017, Eq. 7). Returns loss stats."""
        cfg, agent = self.cfg, self.agent
        z_b, act_b, logp_b, rew_b, done_b, val_b, nval_b = batch  # z: observations normalised as in the rollout
        adv, ret = gae(rew_b, val_b, nval_b, done_b, cfg.gamma, cfg.lam)
        _check_finite("advantage", adv)
        B = adv.size
        z = torch.as_tensor(z_b.reshape(B, -1))
        act = torch.as_tensor(act_b.reshape(B, -1))
        logp_old, adv_t, ret_t = (torch.as_tensor(x.reshape(B)) for x in (logp_b, adv, ret))
        for g in self.opt.param_groups:
            g["lr"] = lr
        stats = []
        for _ in range(cfg.epochs):
            perm = torch.randperm(B, generator=self.gen)
            # shuffle once per epoch, then take contiguous minibatches (one gather, not one per minibatch)
            zs, acts, logps, advs, rets = z[perm], act[perm], logp_old[perm], adv_t[perm], ret_t[perm]
            for mb in range(0, B, cfg.minibatch):
                sl = slice(mb, mb + cfg.minibatch)
                mean, v = agent.pi(zs[sl]), agent.v(zs[sl]).squeeze(-1)
                logp = gaussian_log_prob((acts[sl] - mean) / torch.exp(agent.log_std), agent.log_std)
                a = advs[sl]
                a = (a - a.mean()) / (a.std() + 1e-8)
                # L_clip = E[min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A)]
                ratio = torch.exp(logp - logps[sl])
                pg_loss = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
                v_loss = 0.5 * ((v - rets[sl]) ** 2).mean()
                loss = pg_loss + cfg.vf_coef * v_loss
                if cfg.ent_coef:  # the Gaussian's entropy is state-independent; off by default (a speed-up)
                    loss = loss - cfg.ent_coef * (agent.log_std + 0.5 * np.log(2 * np.pi * np.e)).sum()
                for p in self.params:  # = self.opt.zero_grad(), without its profiler hook (~30 us a step)
                    p.grad = None
                loss.backward()
                clip_grad_norm(self.params, cfg.max_grad_norm)
                self.opt.step()
                stats += [pg_loss.detach(), v_loss.detach()]
        pg, vl = torch.stack(stats).view(-1, 2).mean(0).tolist()
        if not np.isfinite(pg + vl):  # checked once per update: a NaN loss makes every later one NaN too
            raise NonFiniteError("non-finite loss (NaN or inf) during PPO training")
        return {"pg_loss": pg, "v_loss": vl}

    def learn(self, total_steps: int, callback: Callable[[dict], bool] | None = None) -> "PPO":
        """Train for about `total_steps` env steps (whole updates). After each update,
        `callback(info)` gets a dict (update, samples, mean_return, steps_per_s, ...) and may
        return True to stop early. Returns self."""
        per_update = self.cfg.n_envs * self.cfg.n_steps
        n_updates = max(1, -(-total_steps // per_update))
        recent: list = []
        for u in range(n_updates):
            t0 = time.perf_counter()
            lr = self.cfg.lr * (1 - u / n_updates) if self.cfg.anneal_lr else self.cfg.lr
            batch, finished = self.rollout()
            info = self.update(batch, lr)
            recent = (recent + finished)[-50:]
            info.update(update=u + 1, n_updates=n_updates, samples=self.samples,
                        steps_per_s=per_update / (time.perf_counter() - t0),
                        mean_return=float(np.mean([f[0] for f in recent])) if recent else float("nan"),
                        hook_end_rate=float(np.mean([f[2] for f in recent])) if recent else float("nan"),
                        end_rate=float(np.mean([f[3] for f in recent])) if recent else float("nan"))
            if callback is not None and callback(info):
                break
        return self

    def close(self):
        for e in self.envs:
            e.close()


def fit_value(agent: Agent, obs: np.ndarray, returns: np.ndarray, epochs: int = 20, minibatch: int = 256,
              lr: float = 1e-3, seed: int = 0) -> tuple[float, float]:
    """Regress V(obs) onto target returns (true return units), leaving the policy alone.

    obs (B, obs_dim) raw, returns (B,). Used by relay.py for the paper's "additional
    regression on the value function" after a node's training. Returns the mean squared
    error (in units of ret_std^2) before and after.
    """
    z = agent.normalize(torch.as_tensor(obs, dtype=torch.float32))
    target = torch.as_tensor(returns, dtype=torch.float32) / agent.ret_std
    opt = torch.optim.Adam(agent.v.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)

    def mse():
        with torch.no_grad():
            return float(((agent.v(z).squeeze(-1) - target) ** 2).mean())

    before = mse()
    for _ in range(epochs):
        perm = torch.randperm(len(target), generator=gen)
        for start in range(0, len(target), minibatch):
            idx = perm[start:start + minibatch]
            loss = ((agent.v(z[idx]).squeeze(-1) - target[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return before, mse()
