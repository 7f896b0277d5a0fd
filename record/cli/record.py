"""``scps record``: drive highway-env with an agent under the SCPS supervisor, log to MCAP."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

HELP = "record supervised rollouts of an agent to MCAP logs (one file per configuration x experiment)"
DEFAULT_OUT = Path("runs/record")
#: the most experiments per configuration (one log each)
MAX_EXPERIMENTS = 1000
#: RunConfig fields set by a flag of another name (scps.cli reports their errors under the flag)
FIELD_FLAGS = {"base_seed": "--seed", "filter": "--no-filter"}


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``scps record``."""
    from record.agents.policy import OUTPUTS
    from record.runner.config import BACKENDS, SIM_CHOICES, RunConfig
    from record.sim.envs import NAMED_ENVS
    from scps.settings import METHODS

    d = RunConfig()
    add = parser.add_argument
    add("--env", default=d.env, help=f"{' | '.join(NAMED_ENVS)} | FILE.json of highway-env "
        f"overrides, keys as in docs/semantics.md ({d.env})")
    add("--method", default=d.method, help=f"{' | '.join(METHODS)} ({d.method})")
    add("--profile", default=d.profile, help=f"profile name or TOML path ({d.profile})")
    add("--delta", type=float, default=d.delta, help=f"KL budget of adaptive ({d.delta})")
    add("--beta", type=float, default=d.beta, help=f"temperature of fixed ({d.beta})")
    add("--no-filter", action="store_true", help="no permissible-action filter (Table 5 ablation)")
    add("--model", type=Path, default=None, help="SB3 zip: DQN, QR-DQN, PPO, A2C or MaskablePPO "
        "with an MLP policy (the shipped DQN; not with --policy)")
    add("--policy", default=d.policy, metavar="MODULE:FUNCTION",
        help="your own policy function obs -> q_values | probs instead of --model (imports and "
        "runs that module)")
    add("--policy-output", default=d.policy_output, choices=OUTPUTS,
        help=f"what --policy returns ({d.policy_output})")
    add("--episodes", type=int, default=d.episodes, help=f"episodes per experiment ({d.episodes})")
    add("--experiments", type=int, default=1, help="experiments per configuration (1)")
    add("--seed", type=int, default=d.base_seed,
        help=f"base seed; episode seed = (seed*10 + experiment)*1000 + episode ({d.base_seed})")
    add("--workers", type=int, default=os.cpu_count() or 1,
        help="processes simulating episodes (all cores)")
    add("--out", type=Path, default=DEFAULT_OUT,
        help=f"output directory, or X.mcap with one experiment ({DEFAULT_OUT})")
    add("--sample", action="store_true", help="draw the action from the final distribution")
    add("--temperature", type=float, default=d.temperature,
        help=f"softmax temperature of the base policy ({d.temperature})")
    add("--grid", default=None,
        help="'paper' (Tables 2, 3, 5 and the Fig. 3 sweep) or a grid TOML file")
    add("--backend", choices=BACKENDS, default=BACKENDS[0],
        help="local: processes on this machine (default); ray: Ray tasks, on a local instance "
        "with --workers CPUs or on --ray-address (needs pip install 'scps[ray]')")
    add("--ray-address", default=None, metavar="ADDR",
        help="Ray cluster to run on with --backend ray, e.g. ray://head:10001 or auto "
        "(default: start a local instance)")
    add("--sim", choices=SIM_CHOICES, default=SIM_CHOICES[0],
        help="simulator: the bit-exact batch simulator (record.sim.batchsim) where it supports the "
        "environment, else highway-env (auto); logs are byte-identical either way")
    add("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``scps record``."""
    from record.runner.config import RunConfig, Task, task_path
    from record.runner.grid import resolve_grid
    from record.runner.run import run_tasks, summary_table
    from record.sim import fastsim
    from record.sim.envs import fast_sim_enabled
    from scps.errors import ScpsError

    if args.policy and args.model is not None:
        raise ScpsError("--model and --policy both name the agent; give one of them")
    base = RunConfig(env=args.env, method=args.method, profile=args.profile, delta=args.delta,
                     beta=args.beta, filter=not args.no_filter,
                     model=RunConfig.model if args.model is None else args.model,
                     episodes=args.episodes, base_seed=args.seed, temperature=args.temperature,
                     sample=args.sample, policy=args.policy, policy_output=args.policy_output)
    configs = resolve_grid(args.grid, base) if args.grid else [base]
    if not 1 <= args.experiments <= MAX_EXPERIMENTS:
        raise ScpsError(f"--experiments must be in 1..{MAX_EXPERIMENTS}, got {args.experiments}")
    single_file = args.out.suffix == ".mcap"
    if single_file and (len(configs) > 1 or args.experiments > 1):
        raise ScpsError("--out X.mcap takes one configuration and one experiment; "
                        "give a directory instead")
    tasks = [Task(c, k, args.out if single_file else task_path(args.out, c, k))
             for c in configs for k in range(args.experiments)]
    if args.ray_address and args.backend != "ray":
        raise ScpsError("--ray-address needs --backend ray")
    with fastsim.patched(fast_sim_enabled()):
        summaries = run_tasks(tasks, workers=args.workers, progress=not args.no_progress,
                              backend=args.backend, ray_address=args.ray_address,
                              sim=args.sim)
    print(summary_table(summaries))
    written = [s.task.path for s in summaries if not s.skipped]
    skipped = sum(s.skipped for s in summaries)
    print(f"{len(written)} log(s) written under {args.out}" +
          (f", {skipped} already complete and skipped" if skipped else ""))
    return 0
