"""``python -m ni4c_envs.demo``: make every registered plant, roll out zero and random inputs.

Prints, per plant, the state and action sizes, the equilibrium check ``|f(x_eq, u_eq)|`` and how
long the open loop stays inside X from seeded starts in the training region.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import ni4c_envs


def open_loop_survival(env_id: str, episodes: int, seed: int) -> tuple[float, float]:
    """Mean episode length (steps) under zero and under uniform random input."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    lengths = {"zero": [], "random": []}
    for mode in lengths:
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            steps, done = 0, False
            while not done:
                u = (
                    np.zeros(env.action_space.shape)
                    if mode == "zero"
                    else rng.uniform(env.action_space.low, env.action_space.high)
                )
                _, _, terminated, truncated, _ = env.step(u.astype(np.float32))
                done = terminated or truncated
                steps += 1
            lengths[mode].append(steps)
    return float(np.mean(lengths["zero"])), float(np.mean(lengths["random"]))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(
        f"{'env':24s} {'nx':>3s} {'nu':>3s} {'|f(x_eq,u_eq)|':>15s} "
        f"{'steps u=0':>10s} {'steps rand':>10s}"
    )
    for env_id in ni4c_envs.ENV_IDS:
        system = gym.make(env_id).unwrapped.system
        residual = np.abs(system.dynamics(system.x_eq, system.u_eq)).max()
        zero, rand = open_loop_survival(env_id, args.episodes, args.seed)
        print(
            f"{env_id:24s} {system.state_dim:3d} {system.action_dim:3d} {residual:15.2e} "
            f"{zero:10.1f} {rand:10.1f}"
        )


if __name__ == "__main__":
    main()
