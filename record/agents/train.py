"""Train the base policy: Stable-Baselines3 DQN with the paper's hyper-parameters (Table 4).

Training writes into one output directory::

    OUT/model.zip                 final model (SB3 DQN zip)
    OUT/train_log.csv             one row per finished episode: timestep, return, length, crashed
    OUT/learning_curve.png        rolling return and crash rate against timesteps
    OUT/train_config.json         the TrainConfig used and the numeric fingerprint
    OUT/checkpoints/              periodic checkpoint (record.agents.checkpoint): model and
                                  optimiser state, replay buffer (numpy), latest.json

An output directory that already holds a model or a checkpoint is refused unless ``resume``
continues its run or ``force`` trains anew over it. A full training (100,000 timesteps, one
environment) took 1 h 34 min on this project's 2 shared CPU cores (:data:`FULL_TRAINING_TIME`).

``--resume`` continues from the latest checkpoint: the model, its optimiser, the replay buffer
and the timestep counter are restored and the CSV is cut back to the checkpoint's timestep (a
row torn by a kill is dropped). Nothing is unpickled: the checkpoint's files are verified
against the digests recorded when they were saved and read as tensors and arrays only
(:mod:`record.agents.checkpoint`). A resume with another configuration than the checkpoint's
(:func:`run_identity`: environment, seed, environments, ...) is refused, so
``train_config.json`` always describes the run. ``--force`` first deletes the previous run's
model, log, curve and checkpoint, then writes the new configuration. The environments restart
with fresh episodes, so a resumed run is not bit-identical to an uninterrupted one (documented
in record/data/models/README.md).
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from record.agents import checkpoint
from record.sim.envs import fast_sim_installed, resolve_env
from scps import numerics
from scps.errors import FieldError, ScpsError
from scps.outputs import atomic_output, claim_exclusive, open_work_file, write_text

#: The paper's Table 4 (the SB3 defaults the authors used for everything else).
DQN_HYPERPARAMETERS: dict[str, Any] = {
    "learning_rate": 5e-4,
    "buffer_size": 15_000,
    "learning_starts": 200,
    "batch_size": 32,
    "gamma": 0.8,
    "train_freq": 1,
    "gradient_steps": 1,
    "target_update_interval": 50,
}
NET_ARCH = [256, 256]
#: wall time of the shipped model's training (record/data/models/README.md), for --help
FULL_TRAINING_TIME = "1 h 34 min for 100,000 timesteps with --n-envs 1 on 2 shared CPU cores"
LOG_FIELDS = ("timestep", "episode", "return", "length", "crashed")
#: the file in ``--out`` a training run holds locked while it runs (removed when it ends)
LOCK_NAME = ".scps-train.lock"
#: the most training environments in one batch simulator (one process: a few KB each)
MAX_N_ENVS = 4096
#: the most highway-env training subprocesses (about 330 MB each): four per core, as
#: ``scps record --workers``
MAX_SUBPROCESS_ENVS = 4 * (os.cpu_count() or 1)
#: TrainConfig fields that may change between a run and its resume (they do not change what is
#: trained); every other field is the run's identity (:func:`run_identity`)
RESUMABLE_CHANGES = ("out", "timesteps", "resume", "force", "torch_threads", "checkpoint_every")
#: what --force deletes before the new run writes its configuration
RUN_FILES = ("model.zip", "train_log.csv", "learning_curve.png", "train_config.json")


#: the largest training seed: numpy and SB3 seed with 32-bit unsigned integers
MAX_TRAIN_SEED = 2**32 - 1
#: the most torch threads training uses: four per core
MAX_TORCH_THREADS = 4 * (os.cpu_count() or 1)


@dataclass(frozen=True)
class TrainConfig:
    """Options of ``scps train``.

    Attributes:
        out: output directory (model, log, curve, checkpoints).
        timesteps: total environment steps.
        seed: random seed.
        n_envs: parallel environments.
        env: training environment (``in-distribution``, ``zero-shot`` or a JSON file).
        checkpoint_every: steps between checkpoints.
        resume: continue the run in ``out`` from its last checkpoint.
        force: train anew even though ``out`` holds a model or a checkpoint (overwriting them).
        torch_threads: torch CPU threads.
        learning_starts: steps before the first update.
    """

    out: Path = Path("runs/train")
    timesteps: int = 100_000
    seed: int = 0
    n_envs: int = 1
    env: str = "in-distribution"
    checkpoint_every: int = 5_000
    resume: bool = False
    force: bool = False
    torch_threads: int = 1
    learning_starts: int = DQN_HYPERPARAMETERS["learning_starts"]

    def validate(self) -> None:
        """Raise :class:`~scps.errors.FieldError` naming the first bad field (an
        :class:`~record.sim.envs.EnvSpecError` for a bad environment)."""
        for name in ("timesteps", "n_envs", "checkpoint_every", "torch_threads"):
            if getattr(self, name) <= 0:
                raise FieldError(name, f"must be > 0, got {getattr(self, name)}")
        if not 0 <= self.seed <= MAX_TRAIN_SEED:
            raise FieldError("seed", f"must be in 0..{MAX_TRAIN_SEED} (numpy's seed range), "
                             f"got {self.seed}")
        if self.torch_threads > MAX_TORCH_THREADS:
            raise FieldError("torch_threads", f"must be in 1..{MAX_TORCH_THREADS} (four per "
                             f"core), got {self.torch_threads}")
        from record.sim.envs import resolve_env

        resolve_env(self.env)  # a bad environment fails before any output exists
        if self.n_envs > MAX_N_ENVS:
            raise FieldError("n_envs", f"must be in 1..{MAX_N_ENVS}, got {self.n_envs}")

    def check_output(self) -> None:
        """Refuse an ``out`` that holds a model or a checkpoint, unless ``resume`` continues
        its run (from the checkpoint) or ``force`` overwrites it.

        Raises:
            FieldError: naming ``out`` and the fields that would allow it.
        """
        if self.force:
            return
        model, held = self.out / "model.zip", checkpoint.existing(self.out / "checkpoints")
        if self.resume and held is not None:
            return
        if self.resume and model.exists():
            raise FieldError("out", f": {model} exists but no checkpoint to resume from; "
                             "{force} trains anew over it", refs=("force",))
        for found in (model, held):
            if found is not None and found.exists():
                raise FieldError("out", f": {found} exists; {{resume}} continues its run from the "
                                 "checkpoint, {force} trains anew over it", refs=("resume", "force"))


def _training_env(env_config: dict[str, Any], fast_sim: bool) -> Any:
    """One highway-env training environment; ``fast_sim``: the caller's fastsim state, which
    environment subprocesses (``--n-envs`` > 1) copy (in the caller's process it is already so)."""
    from record.sim.envs import make_env

    if fast_sim:
        from record.sim import fastsim

        fastsim.install()
    return make_env(env_config)


def _make_vec_env(config: TrainConfig, sim: str = "auto") -> Any:
    """The training environments: all ``n_envs`` in one batch simulator
    (:class:`record.sim.vecenv.BatchHighwayVecEnv`, one process) where :func:`uses_batch`, else
    highway-env (one environment in this process, or ``n_envs`` subprocesses). Both give the
    same transitions for the same seed, so the same training (``tests/test_train.py``)."""
    from functools import partial

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    from record.runner.work import uses_batch
    from record.sim.envs import ENV_ID
    from record.sim.vecenv import BatchHighwayVecEnv

    _, env_config = resolve_env(config.env)
    if uses_batch(config.env, sim):
        # as make_vec_env seeds: the action space of the first environment, the resets
        batch = BatchHighwayVecEnv(config.n_envs, config=env_config, env_id=ENV_ID)
        batch.action_space.seed(config.seed)
        batch.seed(config.seed)
        return VecMonitor(batch)
    vec_cls = SubprocVecEnv if config.n_envs > 1 else DummyVecEnv
    factory = partial(_training_env, env_config, fast_sim_installed())
    with numerics.workers_inherit():  # SubprocVecEnv workers start with this process's numerics
        return make_vec_env(factory, n_envs=config.n_envs, seed=config.seed, vec_env_cls=vec_cls)


def _new_model(config: TrainConfig, env: Any) -> Any:
    from stable_baselines3 import DQN

    params = {**DQN_HYPERPARAMETERS, "learning_starts": config.learning_starts}
    # one gradient step per collected transition, whatever the number of environments
    params["gradient_steps"] = DQN_HYPERPARAMETERS["gradient_steps"] * config.n_envs
    return DQN(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": NET_ARCH},
        seed=config.seed,
        verbose=0,
        device="cpu",
        **params,
    )


def run_identity(config: TrainConfig) -> dict[str, Any]:
    """What defines a training run: every TrainConfig field but :data:`RESUMABLE_CHANGES`, and
    the environment configuration by content (a JSON file edited between runs is another
    environment)."""
    identity = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()
                if k not in RESUMABLE_CHANGES}
    identity["env_config"] = json.loads(json.dumps(resolve_env(config.env)[1], sort_keys=True,
                                                   default=str))
    return identity


def _log_row(row: dict[str, str | None]) -> bool:
    """Whether a CSV row is whole (every field present and of its type)."""
    try:
        int(row["timestep"] or ""), int(row["episode"] or ""), float(row["return"] or "")
        int(row["length"] or ""), int(row["crashed"] or "")
    except (TypeError, ValueError):
        return False
    return None not in row and all(row.get(name) is not None for name in LOG_FIELDS)


def _truncate_log(path: Path, timestep: int) -> int:
    """Drop log rows written after ``timestep`` and a last row a kill tore (no line end, or
    fields missing); return how many episodes remain."""
    if not path.exists():
        return 0
    text = path.read_text(encoding="utf-8", errors="replace")
    if text and not text.endswith("\n"):
        text = text[:text.rfind("\n") + 1]  # the torn last line
    rows = []
    for row in csv.DictReader(text.splitlines()):
        if not _log_row(row):
            break
        if int(row["timestep"] or 0) <= timestep:
            rows.append(row)
    with atomic_output(path, follow=False) as temporary, \
            temporary.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return len(rows)


def _make_callback(config: TrainConfig, episodes_done: int, start_step: int,
                   identity: dict[str, Any]) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    log_path = config.out / "train_log.csv"
    ckpt_dir = config.out / "checkpoints"

    class TrainingMonitor(BaseCallback):
        """Episode CSV, progress bar and periodic checkpoints, in one hook."""

        def _on_training_start(self) -> None:
            new_file = not log_path.exists()
            self._handle = os.fdopen(open_work_file(log_path, os.O_WRONLY | os.O_APPEND
                                                    | os.O_CREAT), "a", newline="")
            self._writer = csv.DictWriter(self._handle, fieldnames=LOG_FIELDS)
            if new_file:
                self._writer.writeheader()
            self._episodes = episodes_done
            self._returns = [0.0] * config.n_envs
            self._lengths = [0] * config.n_envs
            self._bar = tqdm(total=config.timesteps, initial=start_step, unit="step",
                             desc="train", dynamic_ncols=True)
            self._last_ckpt = start_step

        def _on_step(self) -> bool:
            rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
            for i in range(len(dones)):
                self._returns[i] += float(rewards[i])
                self._lengths[i] += 1
                if dones[i]:
                    self._log_episode(i, bool(infos[i].get("crashed", False)))
            self._bar.update(len(dones))
            if self.num_timesteps - self._last_ckpt >= config.checkpoint_every:
                self._checkpoint()
            return True

        def _log_episode(self, i: int, crashed: bool) -> None:
            self._episodes += 1
            self._writer.writerow({"timestep": self.num_timesteps, "episode": self._episodes,
                                   "return": f"{self._returns[i]:.6f}",
                                   "length": self._lengths[i], "crashed": int(crashed)})
            self._handle.flush()
            self._returns[i], self._lengths[i] = 0.0, 0
            self._bar.set_postfix(episodes=self._episodes)

        def _checkpoint(self) -> None:
            checkpoint.save(self.model, ckpt_dir, identity)
            self._last_ckpt = self.num_timesteps

        def _on_training_end(self) -> None:
            self._bar.close()
            self._handle.close()

    return TrainingMonitor()


def plot_learning_curve(log_path: Path, png_path: Path, window: int = 50) -> None:
    """Plot rolling episode return and crash rate against timesteps into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    log = pd.read_csv(log_path)
    fig, (ax_ret, ax_crash) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    roll = log.rolling(window, min_periods=1)
    ax_ret.plot(log["timestep"], log["return"], alpha=0.2, color="C0", lw=0.5)
    ax_ret.plot(log["timestep"], roll["return"].mean(), color="C0")
    ax_ret.set_ylabel("episode return")
    ax_crash.plot(log["timestep"], roll["crashed"].mean(), color="C3")
    ax_crash.set_ylabel(f"crash rate ({window}-episode mean)")
    ax_crash.set_xlabel("timestep")
    fig.suptitle("DQN training, in-distribution highway")
    fig.tight_layout()
    with atomic_output(png_path) as temporary:
        fig.savefig(temporary, dpi=120, format="png")
    plt.close(fig)


def train(config: TrainConfig, *, sim: str = "auto") -> Path:
    """Train (or resume) a DQN and return the path of the final model zip.

    ``sim`` chooses the simulator as ``scps record --sim`` does (the same training either way).

    highway-env runs as the caller has it: ``scps train`` wraps this in
    ``record.sim.fastsim.patched()``; library callers may too (the batch simulator needs no patch).

    Raises:
        FieldError: a bad field; an ``out`` holding a model or a checkpoint without ``resume``
            or ``force`` (:meth:`TrainConfig.check_output`), or another run training into it.
    """
    config.validate()
    _check_subprocesses(config, sim)
    config.check_output()
    config.out.mkdir(parents=True, exist_ok=True)
    with _claimed(config.out):
        config.check_output()  # again: a run that finished before we held the lock
        return _train(config, sim)


def _check_subprocesses(config: TrainConfig, sim: str) -> None:
    """Refuse more highway-env subprocesses than :data:`MAX_SUBPROCESS_ENVS` (before any output).

    Raises:
        FieldError: naming ``n_envs`` and the bound.
    """
    from record.runner.run import uses_batch

    if config.n_envs > MAX_SUBPROCESS_ENVS and not uses_batch(config.env, sim):
        raise FieldError("n_envs", f"must be at most {MAX_SUBPROCESS_ENVS} with highway-env "
                         f"(four subprocesses per core, each about 330 MB; the batch simulator "
                         f"takes up to {MAX_N_ENVS}), got {config.n_envs}")


def _remove_previous_run(out: Path) -> None:
    """Delete what an earlier run wrote into ``out`` (``--force``): its model, log, curve,
    configuration and checkpoint."""
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    checkpoint.remove_all(out / "checkpoints")


@contextmanager
def _claimed(out: Path) -> Iterator[None]:
    """Hold ``out``'s training lock (:data:`LOCK_NAME`) for the block: a second training run
    into the same directory fails at once. The lock dies with the process, so a killed run's
    directory can be trained into (``resume``) again.

    Raises:
        FieldError: another process holds it.
    """
    try:
        held = claim_exclusive(out / LOCK_NAME)
    except ScpsError:
        raise FieldError("out", f": another training run is writing to {out}; wait for it to "
                         "finish or choose another output directory") from None
    try:
        yield
    finally:
        (out / LOCK_NAME).unlink(missing_ok=True)
        held.close()


def _check_same_numerics(path: Path, fingerprint: dict[str, str]) -> None:
    """Refuse to resume a run trained under other numerics (:mod:`scps.numerics`): it would mix
    them; a run recorded before fingerprints existed has none and is refused too."""
    try:
        recorded = json.loads(path.read_text()).get("numerics") or {}
    except (OSError, ValueError, AttributeError):
        return  # no readable config: nothing was trained to resume (a fresh start)
    other = numerics.differences({str(k): str(v) for k, v in recorded.items()}, fingerprint)
    if other:
        raise ScpsError(f"{path.parent} was trained under other numerics ({'; '.join(other)}, "
                        "there vs here); resuming would mix them: train anew with --force, or "
                        "resume where it was trained")


def _train(config: TrainConfig, sim: str) -> Path:
    import torch

    torch.set_num_threads(config.torch_threads)
    ckpt_dir = config.out / "checkpoints"
    log_path = config.out / "train_log.csv"
    identity = run_identity(config)
    fingerprint = numerics.fingerprint()
    resuming = config.resume and checkpoint.existing(ckpt_dir) is not None
    try:
        if resuming:  # refused before anything is written: another run, changed files
            _check_same_numerics(config.out / "train_config.json", fingerprint)
            checkpoint.check(ckpt_dir, identity)
        elif config.force:  # the previous run goes before the new configuration is written
            _remove_previous_run(config.out)
    except ScpsError as err:
        raise FieldError("out", f": {err}", refs=("force",)) from None
    write_text(config.out / "train_config.json",
               json.dumps({**{k: str(v) if isinstance(v, Path) else v
                              for k, v in asdict(config).items()}, "numerics": fingerprint},
                          indent=2) + "\n", follow=False)
    env = _make_vec_env(config, sim)
    model = _new_model(config, env)
    if resuming:
        try:
            start = checkpoint.restore(model, ckpt_dir, identity)
        except ScpsError as err:
            raise FieldError("out", f": {err}", refs=("force",)) from None
        episodes = _truncate_log(log_path, start)
    else:
        if config.resume:
            print(f"no checkpoint under {config.out}: starting from scratch")
        start, episodes = 0, 0
        log_path.unlink(missing_ok=True)
    remaining = config.timesteps - start
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=not config.resume or start == 0,
                    callback=_make_callback(config, episodes, start, identity))
    final = config.out / "model.zip"
    with atomic_output(final, follow=False) as temporary:
        model.save(temporary)
    env.close()
    if log_path.exists():
        plot_learning_curve(log_path, config.out / "learning_curve.png")
    return final
