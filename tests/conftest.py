"""Shared fixtures: a tiny untrained DQN, a tiny PPO and short environments, so record tests run in
seconds."""

from __future__ import annotations

import ast
import functools
import json
import sys
from pathlib import Path

import pytest
from hypothesis import settings

from scps import numerics

# shared machines are noisy: no per-example deadline; CI runs a fixed, derandomised sample
settings.register_profile("scps", deadline=None, derandomize=True, print_blob=True)
settings.load_profile("scps")

SHORT_ENV = {"duration": 4, "vehicles_count": 8}

# ----------------------------------------------------------------------------- test tiers
#: the calls of the subprocess module that start a process
PROCESS_CALLS = frozenset({"run", "Popen", "call", "check_call", "check_output"})


@functools.cache
def _module_functions(path: Path) -> dict[str, ast.FunctionDef]:
    """Module-level function name -> its definition, of one test file."""
    tree = ast.parse(path.read_text())
    return {node.name: node for node in tree.body if isinstance(node, ast.FunctionDef)}


def starts_a_process(name: str, functions: dict[str, ast.FunctionDef]) -> bool:
    """Whether module-level function ``name`` calls ``subprocess.<PROCESS_CALLS>``, itself or
    through the module's other functions it calls or takes as fixtures."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        node = functions.get(todo.pop())
        if node is None or node.name in seen:
            continue
        seen.add(node.name)
        todo += [a.arg for a in node.args.args]  # fixtures defined in the same module
        for call in (n for n in ast.walk(node) if isinstance(n, ast.Call)):
            target = call.func
            if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) \
                    and target.value.id == "subprocess" and target.attr in PROCESS_CALLS:
                return True
            if isinstance(target, ast.Name):
                todo.append(target.id)
    return False


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test that starts a process (the end-to-end tests of the ``scps``
    command, scripts, servers, wheels): ``python -m pytest -m "not slow"`` is the quick loop."""
    for item in items:
        function = getattr(item, "function", None)
        if function is None or item.get_closest_marker("slow"):
            continue
        if starts_a_process(function.__name__, _module_functions(Path(item.path))):
            item.add_marker(pytest.mark.slow)


def pytest_configure(config: pytest.Config) -> None:
    """The exact comparisons with committed logs hold in portable numerics (scps/numerics.py),
    which a process gets only at start-up: run the whole session again under them (here, where
    pytest has given the terminal back; ``SCPS_PORTABLE=0``: not, and those tests skip).
    Subprocesses and worker processes inherit them."""
    numerics.restart_process(sys.orig_argv[1:])


@pytest.fixture(autouse=True)
def _own_working_folder(tmp_path_factory: pytest.TempPathFactory,
                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test (and every command it runs) starts in its own empty working folder, so default
    paths such as ``runs/record`` never see or touch the checkout, whatever it contains; and
    ``SCPS_DEBUG`` (tracebacks instead of one error line) is never inherited from the shell."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
    monkeypatch.delenv("SCPS_DEBUG", raising=False)


@pytest.fixture(scope="session")
def short_env(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A JSON env file: the in-distribution road with 4 s episodes and 8 vehicles."""
    path = tmp_path_factory.mktemp("env") / "short.json"
    path.write_text(json.dumps(SHORT_ENV))
    return path


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory, short_env: Path) -> Path:
    """An untrained SB3 DQN zip (net_arch [16]) for the highway observation/action spaces."""
    import torch
    from stable_baselines3 import DQN

    from record.sim.envs import make_env, resolve_env

    torch.manual_seed(0)
    env = make_env(resolve_env(str(short_env))[1])
    model = DQN("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    path = tmp_path_factory.mktemp("model") / "tiny_dqn.zip"
    model.save(path)
    env.close()
    return path


@pytest.fixture(scope="session")
def recorded_log(tmp_path_factory: pytest.TempPathFactory, tiny_model: Path,
                 short_env: Path) -> Path:
    """A 3-episode adaptive log recorded with the tiny model."""
    from record.runner.config import RunConfig, Task
    from record.runner.run import record_task

    path = tmp_path_factory.mktemp("logs") / "adaptive.mcap"
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=3)
    record_task(Task(config, 0, path))
    return path


def _train_tiny(algorithm: type, env_spec: Path, path: Path, **kwargs: object) -> Path:
    """Train ``algorithm`` (SB3 / sb3-contrib) for 64 steps on ``env_spec`` and save it."""
    import torch

    from record.sim.envs import make_env, resolve_env

    torch.manual_seed(0)
    env = make_env(resolve_env(str(env_spec))[1])
    model = algorithm("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0,
                      device="cpu", policy_kwargs={"net_arch": [16]}, **kwargs)
    model.learn(total_timesteps=64)
    model.save(path)
    env.close()
    return path


@pytest.fixture(scope="session")
def tiny_ppo(tmp_path_factory: pytest.TempPathFactory, short_env: Path) -> Path:
    """A PPO zip (net_arch [16], Tanh) trained for 64 steps on the short environment."""
    from stable_baselines3 import PPO

    return _train_tiny(PPO, short_env, tmp_path_factory.mktemp("model") / "tiny_ppo.zip")


@pytest.fixture
def portable_numerics() -> None:
    """Skip a test that compares with a log recorded in portable numerics when this session
    runs without them (``SCPS_PORTABLE=0``): the last bits would then depend on this CPU."""
    if not numerics.in_effect():
        pytest.skip("compares with a log recorded in portable numerics; this session runs "
                    "with this CPU's own (SCPS_PORTABLE=0)")
