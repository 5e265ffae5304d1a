"""Step-rate benchmark of FlexLink-v0 against Gymnasium's own envs, measured in the same run.

    python -m flexlink_gym.bench [--seconds 0.5] [--repeats 5]

Rows:

- single env, all through `gym.make` (so with the same TimeLimit/OrderEnforcing/checker
  wrappers): FlexLink-v0 against CartPole-v1 and Pendulum-v1; env-steps/s;
- vector env at N = 1, 64, 1024: FlexLink-v0's native `FlexLinkVectorEnv` (through
  `gym.make_vec`) against Gymnasium's `CartPoleVectorEnv`; env-steps/s = N × vector steps/s.

Every env is driven by pre-drawn uniform random actions (a random policy, as in early
training), cycled, and resets when an episode ends. Each figure is the best of `--repeats`
timed windows of about `--seconds` each (the machine is shared and noisy). Targets (DESIGN §5):
single ≥ 0.5 × CartPole-v1; vector at N = 1024 ≥ 0.25 × CartPoleVectorEnv.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)

TARGET_SINGLE = 0.5  # FlexLink-v0 / CartPole-v1
TARGET_VECTOR = 0.25  # FlexLinkVectorEnv / CartPoleVectorEnv at N = 1024
SIZES = (1, 64, 1024)


def _actions(space: gym.Space, count: int, seed: int = 0) -> list:
    space.seed(seed)
    return [space.sample() for _ in range(count)]


def single_rate(env: gym.Env, seconds: float, repeats: int) -> float:
    """Best env-steps/s of a single env over `repeats` windows."""
    env.reset(seed=0)
    actions = _actions(env.action_space, 1000)
    best, k = 0.0, 0
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while True:
            for _ in range(500):
                _, _, terminated, truncated, _ = env.step(actions[k % 1000])
                k += 1
                if terminated or truncated:
                    env.reset()
            steps += 500
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        best = max(best, steps / elapsed)
    env.close()
    return best


def vector_rate(envs: gym.vector.VectorEnv, seconds: float, repeats: int) -> float:
    """Best env-steps/s (num_envs × steps/s) of a vector env (it autoresets by itself)."""
    envs.reset(seed=0)
    actions = _actions(envs.action_space, 64)
    best, k = 0.0, 0
    chunk = max(5, 5000 // envs.num_envs)
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while True:
            for _ in range(chunk):
                envs.step(actions[k % 64])
                k += 1
            steps += chunk
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        best = max(best, steps * envs.num_envs / elapsed)
    envs.close()
    return best


def run(seconds: float = 0.5, repeats: int = 5) -> dict:
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    # warm-up: numba kernels load from the cache (or compile) outside the timed windows
    single_rate(gym.make("FlexLink-v0"), 0.05, 1)
    vector_rate(gym.make_vec("FlexLink-v0", num_envs=1024), 0.05, 1)
    out = {"single": {}, "vector": {}}
    for env_id in ("FlexLink-v0", "CartPole-v1", "Pendulum-v1"):
        out["single"][env_id] = single_rate(gym.make(env_id), seconds, repeats)
    for n in SIZES:
        out["vector"][n] = {
            "FlexLink-v0": vector_rate(gym.make_vec("FlexLink-v0", num_envs=n), seconds, repeats),
            "CartPoleVectorEnv": vector_rate(CartPoleVectorEnv(num_envs=n), seconds, repeats),
        }
    return out


def table(result: dict) -> str:
    s = result["single"]
    flex = s["FlexLink-v0"]
    lines = [
        "| env | N | env-steps/s | reference | reference env-steps/s | ratio | target |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for ref in ("CartPole-v1", "Pendulum-v1"):
        target = f">= {TARGET_SINGLE}" if ref == "CartPole-v1" else ""
        lines.append(f"| FlexLink-v0 (make) | 1 | {flex:,.0f} | {ref} (make) | {s[ref]:,.0f} | "
                     f"{flex / s[ref]:.2f} | {target} |")
    for n, row in result["vector"].items():
        target = f">= {TARGET_VECTOR}" if n == 1024 else ""
        lines.append(f"| FlexLinkVectorEnv | {n} | {row['FlexLink-v0']:,.0f} | CartPoleVectorEnv | "
                     f"{row['CartPoleVectorEnv']:,.0f} | {row['FlexLink-v0'] / row['CartPoleVectorEnv']:.2f} | {target} |")
    single_ok = flex / s["CartPole-v1"] >= TARGET_SINGLE
    big = result["vector"][max(result["vector"])]
    vector_ok = big["FlexLink-v0"] / big["CartPoleVectorEnv"] >= TARGET_VECTOR
    lines.append("")
    lines.append(f"single-env target {'met' if single_ok else 'MISSED'}; "
                 f"vector N={max(result['vector'])} target {'met' if vector_ok else 'MISSED'}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m flexlink_gym.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.5, help="length of one timed window [s] (> 0)")
    parser.add_argument("--repeats", type=int, default=5, help="timed windows per figure; the best is kept (>= 1)")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds={args.seconds!r} is invalid: expected a number > 0")
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats!r} is invalid: expected an integer >= 1")
    print(table(run(args.seconds, args.repeats)))


if __name__ == "__main__":
    main()
