"""``scps train``: train the base DQN with the paper's hyper-parameters."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "train the base DQN (paper's Table 4) with checkpoints and --resume"
#: printed below the options of ``scps train --help``
EPILOG = ("A full training takes long: the shipped model (record/data/models/README.md) took {time}. "
          "An --out that holds a model or a checkpoint is refused unless --resume or --force; "
          "so is one another run is training into.")


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``scps train``."""
    from record.agents.train import FULL_TRAINING_TIME, TrainConfig

    d = TrainConfig()
    parser.epilog = EPILOG.format(time=FULL_TRAINING_TIME)
    parser.add_argument("--out", type=Path, default=d.out, help=f"output directory ({d.out})")
    parser.add_argument("--timesteps", type=int, default=d.timesteps,
                        help=f"total environment steps ({d.timesteps})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed ({d.seed})")
    parser.add_argument("--n-envs", type=int, default=d.n_envs,
                        help="parallel environments: all in one batch simulator (--sim batch / "
                        "auto), or highway-env subprocesses when > 1; gradient steps per "
                        f"update scale with it to keep one update per transition ({d.n_envs})")
    parser.add_argument("--env", default=d.env, help=f"training environment ({d.env})")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every,
                        help=f"steps between checkpoints ({d.checkpoint_every})")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint")
    parser.add_argument("--force", action="store_true",
                        help="train anew even though --out holds a model or a checkpoint "
                        "(overwrites them)")
    parser.add_argument("--learning-starts", type=int, default=d.learning_starts,
                        help=f"steps before the first update ({d.learning_starts}, the paper's)")
    parser.add_argument("--sim", choices=("auto", "batch", "highway-env"), default="auto",
                        help="simulator: record.sim.batchsim where it supports the environment, "
                        "else highway-env (auto); the training is identical either way")
    parser.add_argument("--torch-threads", type=int, default=d.torch_threads,
                        help=f"torch CPU threads ({d.torch_threads})")


def run(args: argparse.Namespace) -> int:
    """Run ``scps train``."""
    import time

    from record.agents.train import TrainConfig, train
    from record.sim import fastsim
    from record.sim.envs import fast_sim_enabled

    config = TrainConfig(out=args.out, timesteps=args.timesteps, seed=args.seed,
                         n_envs=args.n_envs, env=args.env, checkpoint_every=args.checkpoint_every,
                         resume=args.resume, force=args.force, torch_threads=args.torch_threads,
                         learning_starts=args.learning_starts)
    start = time.perf_counter()
    with fastsim.patched(fast_sim_enabled()):
        model_path = train(config, sim=args.sim)
    print(f"model written to {model_path} ({time.perf_counter() - start:.0f} s)")
    return 0
