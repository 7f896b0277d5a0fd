"""record.load_agent: every supported SB3 algorithm equals SB3's own forward; every bad model zip
(or one that does not fit the environment) is one error naming the file, before any output."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_policy_forward import sequential_linear

from record.agents import policy as policy_module
from record.agents.policy import FunctionAgent, ModelError, check_agent_env, load_agent, load_function

OBS = np.random.default_rng(0).uniform(-1, 1, size=(32, 5, 5)).astype(np.float32)
# ours is float64 numpy, SB3's float32 torch: they agree to float32 rounding
RTOL, ATOL = 1e-5, 1e-6


def run_cli(*args: str, cwd: Path | None = None, pythonpath: str = "") -> subprocess.CompletedProcess[str]:
    import os

    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join([pythonpath, env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "scps.cli", *args], capture_output=True,
                          text=True, timeout=300, env=env, cwd=cwd)


def _env(config: dict[str, Any] | None = None) -> Any:
    from record.sim.envs import IN_DISTRIBUTION, make_env

    return make_env({**IN_DISTRIBUTION, "duration": 4, "vehicles_count": 8, **(config or {})})


def _save(model: Any, path: Path) -> Path:
    model.save(path)
    return path


def _sb3_output(model: Any, obs: np.ndarray, algorithm: str) -> np.ndarray:
    import torch

    x = torch.as_tensor(obs)
    with torch.no_grad():
        if algorithm == "DQN":
            return model.q_net(x).numpy()
        if algorithm == "QR-DQN":
            return model.policy.quantile_net(x).mean(dim=1).numpy()
        return model.policy.get_distribution(x).distribution.probs.numpy()


@pytest.mark.parametrize(("name", "kwargs", "algorithm", "activation"), [
    ("DQN", {"net_arch": [8, 6], "activation_fn": "Tanh"}, "DQN", "Tanh"),
    ("DQN", {"net_arch": [], "activation_fn": "ReLU"}, "DQN", "ReLU"),
    ("DQN", {"net_arch": [7], "activation_fn": "LeakyReLU"}, "DQN", "LeakyReLU"),
    ("QRDQN", {"net_arch": [8], "n_quantiles": 7}, "QR-DQN", "ReLU"),
    ("PPO", {"net_arch": {"pi": [8, 4], "vf": [6]}}, "PPO", "Tanh"),
    ("PPO", {"net_arch": {"pi": [], "vf": [6]}, "activation_fn": "ELU"}, "PPO", "ELU"),
    ("A2C", {"net_arch": [8], "activation_fn": "SiLU"}, "A2C", "SiLU"),
    ("MaskablePPO", {"net_arch": [8], "activation_fn": "Sigmoid"}, "MaskablePPO", "Sigmoid"),
])
def test_every_algorithm_equals_sb3(name: str, kwargs: dict[str, Any], algorithm: str,
                                    activation: str, tmp_path: Path) -> None:
    import sb3_contrib
    import stable_baselines3
    import torch

    cls = getattr(stable_baselines3, name, None) or getattr(sb3_contrib, name)
    if "activation_fn" in kwargs:
        kwargs = {**kwargs, "activation_fn": getattr(torch.nn, kwargs["activation_fn"])}
    torch.manual_seed(1)
    model = cls("MlpPolicy", _env(), policy_kwargs=kwargs, seed=1, device="cpu")
    agent = load_agent(_save(model, tmp_path / "m.zip"))
    assert (agent.algorithm, agent.activation, agent.n_actions) == (algorithm, activation, 5)
    assert agent.output == ("q_values" if algorithm in ("DQN", "QR-DQN") else "probs")
    ours = agent(OBS)
    np.testing.assert_allclose(ours, _sb3_output(model, OBS, algorithm), rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(ours[3], agent(OBS[3]))  # one observation = a row of the batch
    if agent.output == "probs":
        np.testing.assert_allclose(ours.sum(axis=1), 1.0, rtol=1e-15)
        with pytest.raises(ModelError, match="probabilities, not Q-values"):
            agent.q_values(OBS[0])


def test_forward_is_the_fixed_order_float64_network(tiny_ppo: Path) -> None:
    """PPO's forward is the fixed-order float64 ``linear`` (no BLAS) with numpy's tanh and a
    softmax: recomputed here with plain-Python sums, it gives the same probabilities bit for bit."""
    agent = load_agent(tiny_ppo)
    x = OBS[:3].reshape(3, -1).astype(np.float64)
    for weight_t, bias in agent.layers[:-1]:
        x = np.tanh(sequential_linear(x, weight_t, bias))
    logits = sequential_linear(x, *agent.layers[-1])
    probs = np.exp(logits - logits.max(axis=1, keepdims=True))
    probs /= probs.sum(axis=1, keepdims=True)
    np.testing.assert_array_equal(agent(OBS[:3]), probs)


# ----------------------------------------------------------------------------- bad model files
def _rewrite(source: Path, target: Path, **members: bytes) -> Path:
    """A copy of the zip ``source`` with some members replaced."""
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, members.pop(info.filename, b"") or zin.read(info))
        for name, content in members.items():
            zout.writestr(name, content)
    return target


def _state_without(model: Path, key: str) -> bytes:
    import torch

    with zipfile.ZipFile(model) as archive:
        state = torch.load(io.BytesIO(archive.read("policy.pth")), weights_only=True)
    del state[key]
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def _deflated_bomb(source: Path, target: Path, size: int) -> Path:
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if info.filename != "data":
                zout.writestr(info.filename, zin.read(info))
        with zout.open("data", "w", force_zip64=True) as handle:
            block = b" " * (1 << 20)
            for _ in range(size >> 20):
                handle.write(block)
    return target


@pytest.fixture(scope="module")
def bad_models(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One bad model zip per problem class, each with the message it must give."""
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import DQN, PPO

    d = tmp_path_factory.mktemp("bad_models")
    torch.manual_seed(0)
    return {
        "must be a JSON object, got a JSON list": _rewrite(tiny_model, d / "list.zip", data=b"[1, 2, 3]"),
        "lacks the tensor q_net.q_net.0.bias": _rewrite(
            tiny_model, d / "nobias.zip",
            **{"policy.pth": _state_without(tiny_model, "q_net.q_net.0.bias")}),
        "zip bomb": _deflated_bomb(tiny_model, d / "bomb.zip", 2 * policy_module.MAX_MEMBER_BYTES),
        "has 3 actions but the environment has 5": _save(DQN("MlpPolicy", _env({"action": {
            "type": "DiscreteMetaAction", "lateral": False}}), device="cpu"), d / "three.zip"),
        "takes observations of shape (7, 5)": _save(DQN("MlpPolicy", _env({"observation": {
            "type": "Kinematics", "vehicles_count": 7}}), device="cpu"), d / "obs7.zip"),
        "action space must be Discrete": _save(PPO("MlpPolicy", _env({"action": {
            "type": "ContinuousAction"}}), device="cpu"), d / "continuous.zip"),
        "recurrent policies are not supported": _save(
            RecurrentPPO("MlpLstmPolicy", _env(), n_steps=8, device="cpu"), d / "lstm.zip"),
        "not a Stable-Baselines3 zip": _rewrite(tiny_model, d / "nojson.zip", data=b"{nope"),
        "has no 'policy.pth'": _drop(tiny_model, d / "noweights.zip", "policy.pth"),
    }


def _drop(source: Path, target: Path, member: str) -> Path:
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        for info in zin.infolist():
            if info.filename != member:
                zout.writestr(info.filename, zin.read(info))
    return target


BAD_LOAD = ["must be a JSON object, got a JSON list", "lacks the tensor q_net.q_net.0.bias", "zip bomb",
            "action space must be Discrete", "recurrent policies are not supported",
            "not a Stable-Baselines3 zip", "has no 'policy.pth'"]


@pytest.mark.parametrize("problem", BAD_LOAD)
def test_bad_zip_is_one_error_naming_the_file(problem: str, bad_models: dict[str, Path]) -> None:
    path = bad_models[problem]
    with pytest.raises(ModelError) as caught:
        load_agent(path)
    assert problem in str(caught.value) and str(path) in str(caught.value)


def test_zip_bomb_is_refused_before_decompressing(bad_models: dict[str, Path]) -> None:
    path = bad_models["zip bomb"]
    assert path.stat().st_size < policy_module.MAX_MEMBER_BYTES // 100
    tracemalloc.start()
    with pytest.raises(ModelError, match="zip bomb"):
        load_agent(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20, f"refusing the bomb allocated {peak} bytes"


def test_member_cap_also_applies_while_reading(tiny_model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Whatever the header declares, no member is read beyond the cap."""
    with zipfile.ZipFile(tiny_model) as archive:
        data_size = archive.getinfo("data").file_size
    monkeypatch.setattr(policy_module, "MAX_MEMBER_BYTES", data_size - 1)
    with pytest.raises(ModelError, match="'data' decompresses to"):
        load_agent(tiny_model)


@pytest.mark.parametrize("problem", ["has 3 actions but the environment has 5",
                                     "takes observations of shape (7, 5)"])
def test_model_that_does_not_fit_the_env(problem: str, bad_models: dict[str, Path]) -> None:
    agent = load_agent(bad_models[problem])
    with pytest.raises(ModelError) as caught:
        check_agent_env(agent, _env())
    assert problem in str(caught.value) and str(bad_models[problem]) in str(caught.value)


@pytest.mark.parametrize("problem", ["must be a JSON object, got a JSON list",
                                     "lacks the tensor q_net.q_net.0.bias", "zip bomb",
                                     "has 3 actions but the environment has 5",
                                     "takes observations of shape (7, 5)",
                                     "recurrent policies are not supported"])
def test_record_refuses_bad_models_before_any_output(problem: str, bad_models: dict[str, Path],
                                                     short_env: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = run_cli("record", "--model", str(bad_models[problem]), "--env", str(short_env),
                     "--episodes", "1", "--workers", "1", "--out", str(out), "--no-progress")
    assert result.returncode != 0
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert problem in result.stderr and str(bad_models[problem]) in result.stderr
    assert not out.exists(), "no output may exist"


def test_unsupported_architectures(tmp_path: Path) -> None:
    """CNN and multi-input policies are refused by name (dummy spaces: nothing is trained)."""
    import gymnasium as gym
    from stable_baselines3 import DQN

    class Image(gym.Env[Any, Any]):
        observation_space = gym.spaces.Box(0, 255, (36, 36, 1), dtype=np.uint8)
        action_space = gym.spaces.Discrete(5)

    class Multi(gym.Env[Any, Any]):
        observation_space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (3,))})
        action_space = gym.spaces.Discrete(5)

    for policy, env, word in (("CnnPolicy", Image(), "CNN"), ("MultiInputPolicy", Multi(), "multi-input")):
        path = _save(DQN(policy, env, buffer_size=10, device="cpu"), tmp_path / f"{policy}.zip")
        with pytest.raises(ModelError, match=word) as caught:
            load_agent(path)
        assert str(path) in str(caught.value)


# ----------------------------------------------------------------------------- policy functions
def test_function_agent_checks_its_output() -> None:
    agent = FunctionAgent(lambda obs: np.arange(5.0), output="q_values")
    np.testing.assert_array_equal(agent(OBS[0]), np.arange(5.0))
    assert agent.algorithm == "function" and ":" in agent.name
    with pytest.raises(ValueError, match="must return 5 finite q_values"):
        FunctionAgent(lambda obs: np.zeros(4))(OBS[0])
    with pytest.raises(ValueError, match="finite"):
        FunctionAgent(lambda obs: [0, 0, np.nan, 0, 0])(OBS[0])
    with pytest.raises(ValueError, match="output"):
        FunctionAgent(lambda obs: obs, output="logits")
    with pytest.raises(ValueError, match="callable"):
        FunctionAgent(3)  # type: ignore[arg-type]


@pytest.mark.parametrize(("spec", "message"), [
    ("nocolon", "package.module:function"), ("no_such_module_xyz:f", "cannot import"),
    ("json:no_such_function", "has no callable"), (":f", "package.module:function"),
])
def test_bad_policy_specs(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_function(spec)


POLICY_MODULE = '''
import numpy as np

def keep_right(obs):
    """Q-values preferring LANE_RIGHT, then IDLE."""
    return np.array([0.0, 1.0, 2.0, 0.5, 0.1])

def uniform(obs):
    return np.full(5, 0.2)

def broken(obs):
    return np.zeros(3)
'''


def test_record_with_a_policy_function(short_env: Path, tmp_path: Path) -> None:
    from record.logs.logread import read_columns
    from record.logs.verify import verify_log

    (tmp_path / "my_policies.py").write_text(POLICY_MODULE)
    out = tmp_path / "q.mcap"
    result = run_cli("record", "--policy", "my_policies:keep_right", "--env", str(short_env),
                     "--episodes", "2", "--workers", "2", "--method", "unsupervised",
                     "--out", str(out), "--no-progress", pythonpath=str(tmp_path))
    assert result.returncode == 0, result.stderr
    contents, columns = read_columns(out)
    assert contents.metadata["agent"] == "function"
    assert contents.metadata["model_path"] == "my_policies:keep_right"
    np.testing.assert_array_equal(columns["q_values"], np.tile([0.0, 1.0, 2.0, 0.5, 0.1],
                                                                (len(columns["step"]), 1)))
    assert (columns["action"] == 2).all()
    assert verify_log(out).ok
    out = tmp_path / "p.mcap"
    result = run_cli("record", "--policy", "my_policies:uniform", "--policy-output", "probs",
                     "--env", str(short_env), "--episodes", "1", "--workers", "1",
                     "--out", str(out), "--no-progress", pythonpath=str(tmp_path))
    assert result.returncode == 0, result.stderr
    _, columns = read_columns(out)
    assert columns["q_values"].shape == (len(columns["step"]), 0)
    np.testing.assert_array_equal(columns["probs_base"], np.full((len(columns["step"]), 5), 0.2))


@pytest.mark.parametrize(("spec", "message"), [
    ("my_policies:broken", "must return 5 finite q_values"),
    ("my_policies:nothing", "has no callable"), ("missing_mod:f", "cannot import"),
])
def test_record_refuses_bad_policy_functions(spec: str, message: str, short_env: Path,
                                             tmp_path: Path) -> None:
    (tmp_path / "my_policies.py").write_text(POLICY_MODULE)
    out = tmp_path / "out"
    result = run_cli("record", "--policy", spec, "--env", str(short_env), "--episodes", "1",
                     "--workers", "1", "--out", str(out), "--no-progress",
                     pythonpath=str(tmp_path))
    assert result.returncode != 0 and message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_data_entries_are_never_unpickled(tiny_model: Path, tmp_path: Path) -> None:
    """A pickled entry that would run code when unpickled is only read as opcodes."""
    import base64
    import pickle

    class Boom:
        def __reduce__(self) -> tuple[Any, tuple[str]]:
            return (print, ("PWNED",))

    with zipfile.ZipFile(tiny_model) as archive:
        data = json.loads(archive.read("data"))
    data["policy_class"][":serialized:"] = base64.b64encode(pickle.dumps(Boom())).decode()
    path = _rewrite(tiny_model, tmp_path / "boom.zip", data=json.dumps(data).encode())
    with pytest.raises(ModelError, match="unsupported policy class"):
        load_agent(path)
