#!/usr/bin/env python3
"""Python baseline for `sos bench sim --python`: random-policy steps per second of Minigrid, the
library the authors' domains are built on, on one core, observations and resets included, timed
the way `sos bench sim` times ours.

Installs minigrid into bench/.venv on first use (not a test dependency). Prints one JSON line:
{"minigrid_steps_per_s": ..., "env": ..., "minigrid_version": ...}.
Usage: bench/minigrid_steps.py [--env MiniGrid-Empty-8x8-v0] [--seconds 2]
"""
import argparse, json, time

from bench_venv import ensure


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="MiniGrid-Empty-8x8-v0")
    p.add_argument("--seconds", type=float, default=2.0)
    a = p.parse_args()
    ensure("minigrid", "minigrid", "bench/minigrid_steps.py")
    import gymnasium as gym
    import minigrid

    env = gym.make(a.env)
    env.reset(seed=0)
    actions = env.action_space
    actions.seed(0)
    # Warm-up, then as many steps as fit in the time, resetting at every episode's end.
    for _ in range(1000):
        _, _, term, trunc, _ = env.step(actions.sample())
        if term or trunc:
            env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < a.seconds:
        for _ in range(1000):
            _, _, term, trunc, _ = env.step(actions.sample())
            if term or trunc:
                env.reset()
        steps += 1000
    rate = steps / (time.perf_counter() - start)
    print(json.dumps({"minigrid_steps_per_s": rate, "env": a.env, "minigrid_version": minigrid.__version__}))


if __name__ == "__main__":
    main()
