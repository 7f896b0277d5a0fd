"""Train MaskablePPO on 64 batched highway environments, learning only among the actions the
SCPS supervisor permits (docs/vector-envs.md).

Run::

    python docs/example_train_batched.py --timesteps 200000 --out runs/maskable_ppo.zip
    python docs/example_train_batched.py --timesteps 4096        # a quick look (seconds)

All 64 environments step in one record.sim.batchsim.BatchHighway in this process (exactly
highway-env's highway-fast-v0 with the paper's in-distribution config); every step the
supervisor assesses the 64 states in one batched call and MaskablePPO samples only permissible
actions. The saved zip is an ordinary MaskablePPO zip: ``scps record --model`` runs it under any
supervisor. The suite runs this script briefly (tests/test_vector_example.py).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sb3_contrib import MaskablePPO
from stable_baselines3.common.vec_env import VecMonitor

from record.sim.envs import IN_DISTRIBUTION
from record.sim.vecenv import BatchHighwayVecEnv
from scps import Supervisor


def main(argv: list[str] | None = None) -> Path:
    """Train, save and return the model's path."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timesteps", type=int, default=200_000)
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--profile", default="cautious")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/maskable_ppo.zip"))
    args = parser.parse_args(argv)

    env = VecMonitor(BatchHighwayVecEnv(args.n_envs, config=IN_DISTRIBUTION,
                                        supervisor=Supervisor(args.profile)))
    model = MaskablePPO("MlpPolicy", env, n_steps=32, batch_size=256, seed=args.seed,
                        device="cpu", policy_kwargs={"net_arch": [256, 256]}, verbose=1)
    model.learn(total_timesteps=args.timesteps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    print(f"MaskablePPO ({model.num_timesteps} steps on {args.n_envs} batched environments) "
          f"saved to {args.out}")
    return args.out


if __name__ == "__main__":
    main()
