"""Rollout throughput: jitted, vmapped JAX systems vs gymnasium's Python step loop, same MLP policy.

Prints environment steps per second of both and their ratio. Only steps actually taken count (the JAX scan runs
to the horizon with finished episodes masked, and that masked work is not counted).
Run: `make bench` or `.venv/bin/python benchmarks/rollout_throughput.py [--episodes 1024]`.
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

import barrax
from barrax.evaluate import rollout
from barrax.nn import MLP
from barrax.policies import Deterministic


def balancing_mlp(key) -> MLP:
    """A 4-64-64-2 tanh MLP whose first unit computes a stabilising feedback, so episodes last long."""
    mlp = MLP(4, 2, (64, 64), "tanh", key=key)
    w0 = mlp.layers[0].weight.at[0].set(jnp.asarray([0.1, 0.5, 10.0, 2.0]))
    w1 = mlp.layers[1].weight.at[:, 0].set(0.0).at[0, 0].set(3.0)
    w2 = jnp.zeros_like(mlp.layers[2].weight).at[1, 0].set(1.0)
    mlp = eqx.tree_at(lambda m: m.layers[0].weight, mlp, w0)
    mlp = eqx.tree_at(lambda m: m.layers[1].weight, mlp, w1)
    return eqx.tree_at(lambda m: (m.layers[2].weight, m.layers[2].bias), mlp, (w2, jnp.zeros(2)))


class Argmax(eqx.Module):
    mlp: MLP

    def __call__(self, obs):
        return jnp.argmax(self.mlp(obs)).astype(jnp.int32)


def numpy_policy(mlp: MLP):
    ws = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in mlp.layers]

    def act(obs):
        x = obs
        for w, b in ws[:-1]:
            x = np.tanh(w @ x + b)
        w, b = ws[-1]
        return int(np.argmax(w @ x + b))

    return act


class Torque(eqx.Module):
    """Pendulum policy: torque = 2 tanh(MLP(obs))."""

    mlp: MLP

    def __call__(self, obs):
        return 2.0 * jnp.tanh(self.mlp(obs))


def numpy_torque(mlp: MLP):
    ws = [(np.asarray(layer.weight), np.asarray(layer.bias)) for layer in mlp.layers]

    def act(obs):  # gymnasium's Pendulum observation is (cos, sin, theta_dot); ours is (theta, theta_dot)
        x = np.array([np.arctan2(obs[1], obs[0]), obs[2]], np.float32)
        for w, b in ws[:-1]:
            x = np.tanh(w @ x + b)
        w, b = ws[-1]
        return (2.0 * np.tanh(w @ x + b)).astype(np.float32)

    return act


def jax_steps_per_second(env, policy, episodes: int, repeats: int = 3) -> tuple[float, float]:
    jax.block_until_ready(rollout(env, policy, jax.random.key(0), episodes))  # compile
    best, mean_len = 0.0, 0.0
    for r in range(repeats):
        start = time.perf_counter()
        eps = jax.block_until_ready(rollout(env, policy, jax.random.key(r + 1), episodes))
        elapsed = time.perf_counter() - start
        best = max(best, float(eps.length.sum()) / elapsed)
        mean_len = float(eps.length.mean())
    return best, mean_len


def gym_steps_per_second(env, act, episodes: int, init=None) -> tuple[float, float]:
    steps, start = 0, time.perf_counter()
    for e in range(episodes):
        obs, _ = env.reset(seed=e)
        if init is not None:
            obs = init(env)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(act(obs))
            steps += 1
            done = terminated or truncated
    return steps / (time.perf_counter() - start), steps / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1024)
    parser.add_argument("--gym-episodes", type=int, default=40)
    args = parser.parse_args()
    cartpole, pendulum = barrax.make("cartpole-balance"), barrax.make("pendulum-upright")

    def pendulum_start(env):  # the task's fixed start (0.3, -0.9), as barrax's pendulum-upright
        env.unwrapped.state = np.array([0.3, -0.9])
        return env.unwrapped._get_obs()

    def pendulum_unsafe(obs):
        return abs(np.arctan2(obs[1], obs[0])) > 1.5

    balancing, random_cp = balancing_mlp(jax.random.key(0)), MLP(4, 2, (64, 64), "tanh", key=jax.random.key(1))
    random_pd = MLP(2, 1, (64, 64), "tanh", key=jax.random.key(2))
    pendulum_gym = barrax.envs.SafetyWrapper(gymnasium.make("Pendulum-v1", max_episode_steps=200), pendulum_unsafe)
    cases = [
        ("CartPole, balancing MLP", cartpole, Argmax(balancing), gymnasium.make("CartPole-v1"), numpy_policy(balancing), None),
        ("CartPole, random MLP", cartpole, Argmax(random_cp), gymnasium.make("CartPole-v1"), numpy_policy(random_cp), None),
        ("Pendulum, random MLP", pendulum, Torque(random_pd), pendulum_gym, numpy_torque(random_pd), pendulum_start),
    ]
    for name, env, policy, gym_env, act, init in cases:
        jax_sps, jax_len = jax_steps_per_second(env, Deterministic(policy), args.episodes)
        gym_sps, gym_len = gym_steps_per_second(gym_env, act, args.gym_episodes, init)
        print(
            f"{name:24s} JAX, {args.episodes} parallel episodes: {jax_sps:11,.0f} steps/s (mean length {jax_len:5.1f}) | "
            f"gymnasium loop: {gym_sps:8,.0f} steps/s (mean length {gym_len:5.1f}) | ratio {jax_sps / gym_sps:6.1f}x"
        )


if __name__ == "__main__":
    main()
