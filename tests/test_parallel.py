"""Envs sharded over several devices (CPU host devices here) compute what one device computes:
PPO rollouts + update (data-parallel gradients), and (opt-in, slow) the MJX task's batched step.

JAX fixes its device count at start-up, so the checks run in a child process with 4 host devices
and compare 1 device against meshes of 2 and 4."""

import os
import subprocess
import sys
import textwrap

CHILD = textwrap.dedent('''
    import functools, json, sys, time
    t0 = time.time()
    import jax, jax.numpy as jp, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    sys.path.insert(0, sys.argv[2])
    from frx import parallel
    from frx.rl import ppo
    from frx.rl.networks import ActorCritic, MLPTorso
    from test_ppo import _reach_env

    assert jax.device_count() == 4, jax.devices()
    out = {}
    # test_ppo's problem on a smaller net and batch than its tests use: three layouts compile
    # here (test_ppo's own config was measured to cost ~20 s more in this child than it saves).
    cfg = ppo.PPOConfig(num_envs=8, rollout_len=8, epochs=2, minibatches=2, lr=1e-3)
    env = _reach_env(cfg.num_envs)
    net = ActorCritic(2, torso=functools.partial(MLPTorso, (32,)), lstm_sizes=(32,), mlp_sizes=(32,))
    update, tx = ppo.make_update(env, net, cfg)
    ts0 = ppo.init(jax.random.PRNGKey(0), env, net, cfg)
    opt0 = tx.init(ts0.params)

    def run(ts, opt):
        for critic_only in (True, False, False):
            ts, opt, m = update(ts, opt, critic_only)
        return ts, m

    ref, m_ref = run(ts0, opt0)
    for n in (2, 4):
        devs = jax.devices()[:n]
        ts, m = run(ppo.shard(ts0, cfg.num_envs, devs), parallel.replicate(opt0, devs))
        # The envs really were split: each device holds its num_envs / n of them (a replicated
        # batch also spans n devices, so the device count alone would not tell).
        assert len(ts.obs.sharding.device_set) == n, ts.obs.sharding
        assert {sh.data.shape[0] for sh in ts.obs.addressable_shards} == {cfg.num_envs // n}, ts.obs.sharding
        err = lambda a, b: max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
                               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
        out[f"ppo_{n}"] = {"params": err(ts.params, ref.params), "env": err(ts.env_state, ref.env_state),
                           "return": abs(float(m["mean_return"]) - float(m_ref["mean_return"]))}

    # A checkpoint written from 4 devices must restore in a 1-device process (the parent).
    from frx import checkpoints
    checkpoints.save(sys.argv[4], {"obs": ts.obs, "params": ts.params})
    np.save(sys.argv[4] + ".obs.npy", np.asarray(ts.obs))
    print("ppo part", time.time() - t0, file=sys.stderr)
    if sys.argv[3] != "1":
        print(json.dumps(out))
        sys.exit(0)
    from frx.sim.render import CameraConfig
    from frx.sim.wrench_task import TaskConfig, WrenchTask
    task = WrenchTask(TaskConfig(horizons=(60, 80, 80)), CameraConfig(height=16, width=16))
    step = jax.jit(task.batched.step_batch)
    s0 = task.batched.reset(jax.random.split(jax.random.PRNGKey(3), 4))
    act = jax.random.uniform(jax.random.PRNGKey(4), (4, 7), minval=-0.3, maxval=0.3)

    def roll(s):
        for _ in range(3):
            s = step(s, act)
        return s

    # The MJX step compiles for ~1 min per layout on a CPU: one sharded layout (4 devices).
    ref = roll(s0)
    for n in (4,):
        s = roll(parallel.shard_envs(s0, 4, devices=jax.devices()[:n]))
        assert len(s.data.qpos.sharding.device_set) == n
        out[f"mjx_{n}"] = {"qpos": float(np.abs(np.asarray(s.data.qpos) - np.asarray(ref.data.qpos)).max()),
                           "qvel": float(np.abs(np.asarray(s.data.qvel) - np.asarray(ref.data.qvel)).max())}
    print("total", time.time() - t0, file=sys.stderr)
    print(json.dumps(out))
''')


def test_sharded_envs_match_one_device(tmp_path):
    import json

    import numpy as np

    tests_dir = os.path.dirname(os.path.abspath(__file__))
    cache = os.environ.get("FRX_JAX_CACHE", os.path.expanduser("~/.cache/frx-jax"))
    flags = os.environ.get("XLA_FLAGS", "")  # conftest's compile-time flags, plus 4 host devices
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4".strip(),
               PYTHONPATH=os.path.dirname(tests_dir))
    # The MJX part compiles the task's step twice on 4 host devices (~2.5 min on a 2-core CPU):
    # opt-in with FRX_TEST_MJX_SHARDING=1 (measured result in NOTES.md); the PPO part always runs.
    mjx = os.environ.get("FRX_TEST_MJX_SHARDING", "0")
    ckpt = str(tmp_path / "sharded_ckpt")
    r = subprocess.run([sys.executable, "-c", CHILD, cache, tests_dir, mjx, ckpt], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for n in (2, 4):
        # Same keys, same program; only the order of cross-device float reductions differs.
        assert out[f"ppo_{n}"]["params"] < 1e-5 and out[f"ppo_{n}"]["env"] < 1e-5, out
        assert out[f"ppo_{n}"]["return"] < 1e-5, out
    import orbax.checkpoint as ocp

    c = ocp.StandardCheckpointer()
    try:
        restored = c.restore(ckpt)
    finally:
        c.close()
    assert np.array_equal(np.asarray(restored["obs"]), np.load(ckpt + ".obs.npy"))
    if mjx == "1":
        assert out["mjx_4"]["qpos"] < 1e-6 and out["mjx_4"]["qvel"] < 1e-4, out
