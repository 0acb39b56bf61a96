"""Recurrent PPO as one jitted update per iteration (PureJaxRL-style), flax + optax.

The environment is any pair of pure batched functions
    reset(key, ctx) -> (env_state, obs)      # ctx: env data passed as an argument (may be None)
    step(env_state, action, key) -> (env_state, obs, reward, done[, counts])  # resets finished envs
where the optional `counts` is a dict of [B] numbers PPO sums over the rollout into its metrics
(e.g. how many envs the simulator had to reset after a NaN), so PPO knows nothing of MuJoCo,
base policies or files. The residual env (frx.rl.residual_env)
folds the frozen base policy into `step`; PPO only ever sees the residual action.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jp
import optax

from frx.rl.gae import gae
from frx.rl.networks import ActorCritic, is_actor_param


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 128
    rollout_len: int = 64
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    lr: float = 3e-4
    max_grad_norm: float = 0.5


class Env(NamedTuple):
    reset: Callable[[jax.Array, Any], tuple[Any, Any]]
    step: Callable[[Any, jax.Array, jax.Array], tuple[Any, Any, jax.Array, jax.Array]]


class TrainState(NamedTuple):
    params: Any
    env_state: Any
    obs: Any
    carry: Any
    start: jax.Array  # [B] the next step begins an episode (LSTM carry is zeroed there)
    key: jax.Array
    ep_return: jax.Array  # [B] running return of the current episode


class Transition(NamedTuple):
    obs: Any
    start: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array


def gaussian_logp(x, mean, log_std):
    return jp.sum(-0.5 * ((x - mean) / jp.exp(log_std)) ** 2 - log_std - 0.5 * jp.log(2 * jp.pi), -1)


def gaussian_entropy(log_std):
    return jp.sum(log_std + 0.5 * jp.log(2 * jp.pi * jp.e), -1)


def ppo_loss(params, net: ActorCritic, carry, batch: Transition, adv, ret, cfg: PPOConfig,
             critic_only: jax.Array):
    """Clipped PPO loss; in the critic-only warm-up just the value loss (traced flag)."""
    mean, log_std, value, _ = net.apply(params, carry, batch.obs, batch.start)
    v_loss = 0.5 * jp.mean((value - ret) ** 2)
    logp = gaussian_logp(batch.action, mean, log_std)
    ratio = jp.exp(logp - batch.logp)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jp.mean(jp.minimum(ratio * adv, jp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
    ent = jp.mean(gaussian_entropy(log_std))
    loss = jp.where(critic_only, cfg.vf_coef * v_loss, pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent)
    return loss, {"v_loss": v_loss, "pg_loss": pg, "entropy": ent,
                  "approx_kl": jp.mean(batch.logp - logp)}


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def freeze_actor(updates, critic_only: jax.Array):
    """The actor must come out of the warm-up bit for bit unchanged: its updates are dropped."""
    return jax.tree_util.tree_map_with_path(
        lambda p, u: jp.where(critic_only, jp.zeros_like(u), u) if is_actor_param(p) else u, updates)


def _strong(tree):
    """Drop weak types so the state a step returns has exactly the avals it was given
    (otherwise the second call of `update` silently recompiles the whole program)."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jp.asarray(x).dtype), tree)


def _expand(tree):
    return jax.tree.map(lambda x: x[None], tree)


def _squeeze(tree):
    return jax.tree.map(lambda x: x[0], tree)


@functools.cache
def _one_group(env: Env) -> Env:
    """An ungrouped env as a grouped one with G = 1 (a leading axis of 1 on everything it takes
    and gives), so ungrouped and grouped PPO are one code path."""
    def reset(keys, ctx):
        return _expand(env.reset(keys[0], ctx))

    def step(state, action, keys):
        return _expand(env.step(_squeeze(state), action[0], keys[0]))

    return Env(reset, step)


@functools.cache
def _jit_reset(env: Env):
    return jax.jit(env.reset)


def _split(keys: jax.Array, n: int) -> list[jax.Array]:
    """`jax.random.split(key, n)` for each group's key: n arrays of [G, ...]."""
    return list(jp.moveaxis(jax.vmap(lambda k: jax.random.split(k, n))(keys), 1, 0))


def shard(ts: TrainState, num_envs: int, devices: list | None = None, axis: int = 0) -> TrainState:
    """Envs (state, observations, LSTM carries) split over the devices, parameters replicated:
    the jitted update then runs data-parallel, its batch-mean losses (and so the gradients)
    reduced across devices by XLA. `axis` is the env axis: 1 for a grouped state ([G, B, ...])."""
    from frx import parallel

    envs = lambda x: parallel.shard_envs(x, num_envs, axis=axis, devices=devices)  # noqa: E731
    return ts._replace(params=parallel.replicate(ts.params, devices), env_state=envs(ts.env_state),
                       obs=envs(ts.obs), carry=envs(ts.carry), start=envs(ts.start),
                       key=parallel.replicate(ts.key, devices), ep_return=envs(ts.ep_return))


def init(key: jax.Array, env: Env, net: ActorCritic, cfg: PPOConfig, ctx: Any = None,
         groups: int | None = None) -> TrainState:
    """A fresh training state. Grouped (`groups` = G): `key` is [G, 2], one per group, `env` is a
    grouped env and every leaf of the state gets a leading group axis; group g starts exactly
    as an ungrouped run from key[g] would."""
    if groups is None:
        return _squeeze(init(key[None], _one_group(env), net, cfg, ctx, groups=1))
    k_env, k_net, k_next = _split(key, 3)
    env_state, obs = _jit_reset(env)(k_env, ctx)
    carry = jax.tree.map(lambda x: jp.broadcast_to(x, (groups,) + x.shape), net.initial_carry(cfg.num_envs))
    start = jp.ones((groups, cfg.num_envs), bool)
    params = jax.vmap(lambda k, c, o, s: net.init(k, c, jax.tree.map(lambda x: x[None], o), s[None]))(
        k_net, carry, obs, start)
    return _strong(TrainState(params, env_state, obs, carry, start, k_next,
                              jp.zeros((groups, cfg.num_envs))))


def make_update(env: Env, net: ActorCritic, cfg: PPOConfig, groups: int | None = None,
                split: bool = False):
    """One PPO iteration: rollout, GAE, epochs x minibatches, as one jitted program.

    `update(ts, opt_state, critic_only)`: in the critic-only warm-up the env executes the base
    action only (residual = 0), only the value loss is used and the actor is not updated. The
    flag is traced, so warm-up and joint training share one compiled program; grouped, it may be
    one per group ([G] bool), so runs at different points of their schedules (resumed from
    checkpoints of different iterations) still train in one program.

    Grouped (`groups` = G): G independent PPO runs (own parameters, optimiser state, keys and
    losses) in one program. The env is grouped: `reset(keys [G], ctx)`, `step(state, action
    [G, B, A], keys [G])` with observations, rewards and dones [G, B], so it can step all G x B
    envs as one batch (the point: one big simulator batch instead of G small ones). Group g
    computes what an ungrouped run from the same key computes. Metrics are [G].
    Returns (update, optimizer); the caller owns the optimizer state (`optimizer.init`, vmapped
    over groups when grouped). `split` (grouped only): a `SplitUpdate`, two programs timed apart."""
    tx = make_optimizer(cfg)
    if split:
        if groups is None:
            raise ValueError("make_update(split=True) takes a grouped env (groups=G)")
        return SplitUpdate(env, net, cfg, tx), tx
    if groups is None:
        grouped = _grouped_update(_one_group(env), net, cfg, tx)

        def update(ts, opt_state, critic_only):
            ts, opt_state, metrics = grouped(_expand(ts), _expand(opt_state), critic_only)
            return _squeeze(ts), _squeeze(opt_state), _squeeze(metrics)

        return jax.jit(update), tx
    return jax.jit(_grouped_update(env, net, cfg, tx)), tx


def per_group(flag, groups: int) -> jax.Array:
    """A bool flag, one for all groups or one per group, as [G]."""
    return jp.broadcast_to(jp.asarray(flag, bool), (groups,))


def _grouped_parts(env: Env, net: ActorCritic, cfg: PPOConfig, tx: optax.GradientTransformation):
    """(collect, improve): an iteration's rollout (+ GAE) and its learning, which `update` runs
    in sequence."""
    apply = jax.vmap(lambda p, c, o, s: net.apply(p, c, jax.tree.map(lambda x: x[None], o), s[None]))

    def policy_step(critic_only, ts: TrainState, _):  # critic_only: [G]
        key, k_act, k_env = _split(ts.key, 3)
        with jax.named_scope("residual_policy"):  # frx.profiling's names for this work and the env's
            mean, log_std, value, carry = apply(ts.params, ts.carry, ts.obs, ts.start)
            mean, log_std, value = mean[:, 0], log_std[:, 0], value[:, 0]
            noise = jax.vmap(lambda k, m: jax.random.normal(k, m.shape))(k_act, mean)
            action = mean + jp.exp(log_std) * noise
            action = jp.where(critic_only[:, None, None], jp.zeros_like(action), action)
            logp = gaussian_logp(action, mean, log_std)
        with jax.named_scope("env_step"):
            env_state, obs, reward, done, *counts = env.step(ts.env_state, action, k_env)
        ep_ret = ts.ep_return + reward
        tr = Transition(ts.obs, ts.start, action, logp, value, reward, done)
        stats = (done, jp.where(done, ep_ret, 0.0),
                 {k: jp.sum(v, axis=1) for k, v in (counts or [{}])[0].items()})
        ts = ts._replace(env_state=env_state, obs=obs, carry=carry, start=done, key=key,
                         ep_return=jp.where(done, 0.0, ep_ret))
        return ts, (tr, stats)

    def learn(params, opt_state, traj: Transition, adv, ret, carry0, key, critic_only):
        """Epochs x minibatches of one group ([T, B] rollouts)."""
        def epoch(carry, key):
            params, opt_state = carry
            perm = jax.random.permutation(key, cfg.num_envs).reshape(cfg.minibatches, -1)

            def minibatch(carry, idx):
                params, opt_state = carry
                take = lambda x: jp.take(x, idx, axis=1)  # noqa: E731  [T, B, ...] -> [T, mb]
                c0 = jax.tree.map(lambda x: x[idx], carry0)
                grads, info = jax.grad(ppo_loss, has_aux=True)(
                    params, net, c0, jax.tree.map(take, traj), take(adv), take(ret), cfg, critic_only)
                updates, opt_state = tx.update(grads, opt_state, params)
                updates = freeze_actor(updates, critic_only)
                return (optax.apply_updates(params, updates), opt_state), info

            (params, opt_state), info = jax.lax.scan(minibatch, (params, opt_state), perm)
            return (params, opt_state), info

        key, k_ep = jax.random.split(key)
        with jax.named_scope("learn"):  # frx.profiling's name for this work
            (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state),
                                                     jax.random.split(k_ep, cfg.epochs))
        finite = jp.all(jp.stack([jp.all(jp.isfinite(x)) for x in jax.tree.leaves(params)]
                                 + [jp.all(jp.isfinite(v)) for v in info.values()]))
        return params, opt_state, key, {k: jp.mean(v) for k, v in info.items()}, finite

    def collect(ts: TrainState, critic_only):
        """The rollout of the iteration from `ts`: (state after it, trajectory, advantages,
        returns, (dones, episode returns, counts))."""
        critic_only = per_group(critic_only, ts.start.shape[0])
        ts, (traj, stats) = jax.lax.scan(
            lambda t, x: policy_step(critic_only, t, x), ts, None, length=cfg.rollout_len)
        with jax.named_scope("gae"):
            _, _, last_value, _ = apply(ts.params, ts.carry, ts.obs, ts.start)
            # GAE is elementwise over envs: [T, G, B] at once.
            adv, ret = gae(traj.reward, traj.value, traj.done, last_value[:, 0], cfg.gamma, cfg.lam)
        return ts, traj, adv, ret, stats

    def improve(ts_in: TrainState, opt_state, rolled, critic_only) -> tuple[TrainState, Any, dict]:
        """Epochs x minibatches on `collect(ts_in)`'s rollout."""
        critic_only = per_group(critic_only, ts_in.start.shape[0])
        ts, traj, adv, ret, (dones, returns, counts) = rolled
        params, opt_state, key, metrics, finite = jax.vmap(learn, in_axes=(0, 0, 1, 1, 1, 0, 0, 0))(
            ts.params, opt_state, traj, adv, ret, ts_in.carry, ts.key, critic_only)
        n_done = jp.sum(dones, axis=(0, 2))
        metrics.update(episodes=n_done, mean_return=jp.sum(returns, axis=(0, 2)) / jp.maximum(n_done, 1),
                       mean_reward=jp.mean(traj.reward, axis=(0, 2)),
                       **{k: jp.sum(v, axis=0) for k, v in counts.items()})
        # A non-finite loss or parameter ends training at the stage level (the caller keeps its
        # last good checkpoint); the flag costs one reduction per iteration.
        metrics["finite"] = finite
        out = ts._replace(params=params, key=key)
        out = jax.tree.map(lambda new, old: jax.lax.convert_element_type(new, old.dtype), out, ts_in)
        return out, opt_state, metrics

    return collect, improve


def _grouped_update(env: Env, net: ActorCritic, cfg: PPOConfig, tx: optax.GradientTransformation):
    collect, improve = _grouped_parts(env, net, cfg, tx)

    def update(ts: TrainState, opt_state, critic_only) -> tuple[TrainState, Any, dict]:
        return improve(ts, opt_state, collect(ts, critic_only), critic_only)

    return update


class SplitUpdate:
    """A grouped iteration as two programs, the rollout and the learning, with the seconds each
    took in the last call (`seconds`: (rollout, learning)): the same computation as the one
    program `make_update` gives, at the cost of one host sync per iteration, so every training
    run records where its time goes (issue 17)."""

    def __init__(self, env: Env, net: ActorCritic, cfg: PPOConfig, tx: optax.GradientTransformation):
        collect, improve = _grouped_parts(env, net, cfg, tx)
        self.collect, self.improve = jax.jit(collect), jax.jit(improve)
        self.seconds = (0.0, 0.0)

    def __call__(self, ts: TrainState, opt_state, critic_only):
        t0 = time.perf_counter()
        rolled = jax.block_until_ready(self.collect(ts, critic_only))
        t1 = time.perf_counter()
        out = jax.block_until_ready(self.improve(ts, opt_state, rolled, critic_only))
        self.seconds = (t1 - t0, time.perf_counter() - t1)
        return out
