"""Steering your own agent: scene_from_env, SupervisedEnv (check_env, MaskablePPO through its
masks), SupervisedPolicy, LogRecorder (= scps record message for message), a PPO zip end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from mcap.reader import NonSeekingReader

from record import LogRecorder, SupervisedEnv, SupervisedPolicy, load_agent, scene_from_env
from record.logs.logread import read_columns, read_log
from record.logs.verify import verify_log
from record.runner.config import RunConfig, Task, episode_seed
from record.runner.run import run_tasks
from record.sim.envs import IN_DISTRIBUTION, make_env, resolve_env
from record.sim.scenes import UnsupportedEnvError
from scps import Supervisor
from scps.errors import ScpsError

#: short episodes in dense traffic: states with masked actions are frequent
DENSE = {**IN_DISTRIBUTION, "duration": 5, "vehicles_count": 8, "vehicles_density": 2.5}


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "scps.cli", *args], capture_output=True,
                          text=True, timeout=300)


def _payloads(path: Path) -> list[tuple[str, bytes]]:
    with path.open("rb") as handle:
        return [(channel.topic, message.data) for _, channel, message
                in NonSeekingReader(handle).iter_messages(log_time_order=False)]


# ----------------------------------------------------------------------------- scene_from_env
@pytest.mark.parametrize(("env_id", "config"), [
    ("highway-fast-v0", {"lanes_count": 2, "vehicles_count": 5}),
    ("highway-fast-v0", {"lanes_count": 6, "vehicles_count": 40, "vehicles_density": 1.5}),
    ("highway-v0", {"lanes_count": 3, "vehicles_count": 10, "policy_frequency": 2,
                    "simulation_frequency": 10}),
])
def test_scene_from_env_describes_the_road(env_id: str, config: dict[str, Any]) -> None:
    import highway_env  # noqa: F401

    env = gym.make(env_id, config=config)
    env.reset(seed=3)
    for _ in range(3):
        base: Any = env.unwrapped
        scene = scene_from_env(env)
        vehicles = base.road.vehicles
        assert len(scene) == 1 and scene.present.sum() == len(vehicles)
        ego = int(scene.ego[0])
        assert vehicles[ego] is base.vehicle
        np.testing.assert_array_equal(scene.x_m[0, : len(vehicles)],
                                      [v.position[0] for v in vehicles])
        np.testing.assert_array_equal(scene.y_m[0, : len(vehicles)],
                                      [v.position[1] for v in vehicles])
        assert scene.lanes_count[0] == config["lanes_count"]
        assert scene.lane[0, ego] == base.vehicle.lane_index[2]
        np.testing.assert_array_equal(scene.target_speeds_mps[0], base.vehicle.target_speeds)
        # lane ids agree with the road geometry: lane i's centre at i * width
        width = scene.lane_width_m[0]
        lanes = scene.lane[0, : len(vehicles)]
        assert (np.abs(scene.y_m[0, : len(vehicles)] - lanes * width) <= width).all()
        env.step(1)


@pytest.fixture
def vehicle_class_state() -> Any:
    """Restore IDMVehicle's class attributes: intersection-v0 sets them for the whole process
    (DISTANCE_WANTED, COMFORT_ACC_*), which would change every later recording."""
    from highway_env.vehicle.behavior import IDMVehicle

    saved = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    yield
    for name, value in saved.items():
        setattr(IDMVehicle, name, value)


@pytest.mark.parametrize("env_id", ["merge-v0", "roundabout-v0", "intersection-v0",
                                    "racetrack-v0", "two-way-v0"])
def test_other_roads_are_refused_naming_the_env(env_id: str, vehicle_class_state: Any) -> None:
    import highway_env  # noqa: F401

    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(UnsupportedEnvError, match=f"environment '{env_id}' is not supported"):
        scene_from_env(env)


def test_other_action_sets_are_refused() -> None:
    env = make_env({**IN_DISTRIBUTION, "action": {"type": "ContinuousAction"}})
    env.reset(seed=0)
    with pytest.raises(UnsupportedEnvError, match="discrete meta-actions"):
        scene_from_env(env)


# ----------------------------------------------------------------------------- SupervisedEnv
def test_supervised_env_passes_check_env_and_reports_costs() -> None:
    from gymnasium.utils.env_checker import check_env

    supervisor = Supervisor("cautious")
    env = SupervisedEnv(make_env(DENSE), supervisor)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=5)
    masked = 0
    for _ in range(6):
        scps = info["scps"]
        assessment = supervisor.assess(scene_from_env(env))
        np.testing.assert_array_equal(scps["violation"], assessment.violation)
        np.testing.assert_array_equal(scps["cost"], assessment.cost)
        mask = env.action_masks()
        assert mask.dtype == bool and mask.shape == (env.action_space.n,)
        # the permissible set: zero violation, else the least-violating actions
        np.testing.assert_array_equal(mask, scps["violation"] == scps["violation"].min())
        assert set(scps["norms"]) >= {"SpeedNorm", "LaneKeepingNorm"}
        masked += int((~mask).any())
        obs, _, terminated, truncated, info = env.step(int(np.flatnonzero(mask)[0]))
        if terminated or truncated:
            break
    assert masked > 0, "the test needs states where the mask is not all True"


def test_supervised_env_rejects_a_non_supervisor() -> None:
    with pytest.raises(ValueError, match="supervisor"):
        SupervisedEnv(make_env(DENSE), "cautious")


class _MaskAudit(gym.Wrapper[Any, Any, Any, Any]):
    """Records, for every step, whether the executed action was in the current mask."""

    def __init__(self, env: SupervisedEnv) -> None:
        super().__init__(env)
        self.allowed: list[bool] = []
        self.partial_masks = 0

    def action_masks(self) -> np.ndarray:
        mask = self.env.get_wrapper_attr("action_masks")()
        return np.asarray(mask)

    def step(self, action: Any) -> Any:
        mask = self.action_masks()
        self.allowed.append(bool(mask[int(action)]))
        self.partial_masks += int(not mask.all())
        return self.env.step(action)


def test_maskable_ppo_learns_through_the_mask_and_never_takes_a_masked_action() -> None:
    import torch
    from sb3_contrib import MaskablePPO

    torch.manual_seed(0)
    audit = _MaskAudit(SupervisedEnv(make_env(DENSE), Supervisor("cautious")))
    model = MaskablePPO("MlpPolicy", audit, n_steps=32, batch_size=32, n_epochs=2, seed=0,
                        device="cpu", policy_kwargs={"net_arch": [16]})
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=96)
    assert len(audit.allowed) >= 96 and all(audit.allowed)
    assert audit.partial_masks > 0, "the run must contain states with masked actions"
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(),
                                                     strict=True)), "training changed nothing"
    obs, _ = audit.reset(seed=11)
    for _ in range(5):
        mask = audit.action_masks()
        action, _ = model.predict(obs, action_masks=mask, deterministic=True)
        assert mask[int(action)]
        obs, _, terminated, truncated, _ = audit.step(int(action))
        if terminated or truncated:
            break


# ----------------------------------------------------------------------------- LogRecorder
def _hand_loop(env: Any, path: Path, policy: SupervisedPolicy, seeds: list[int]) -> Path:
    recorder = LogRecorder(env, path, policy=policy, episodes=len(seeds))
    for seed in seeds:
        obs, _ = recorder.reset(seed=seed)
        done = False
        while not done:
            action, _ = policy.act(obs, recorder)
            obs, _, terminated, truncated, _ = recorder.step(action)
            done = terminated or truncated
    recorder.close()
    return path


@pytest.mark.parametrize("method", ["adaptive", "fixed"])
def test_log_recorder_equals_scps_record(method: str, tiny_model: Path, short_env: Path,
                                         tmp_path: Path) -> None:
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=3, method=method)
    recorded = tmp_path / "record.mcap"
    run_tasks([Task(config, 0, recorded)], progress=False)
    supervisor = Supervisor(config.profile, method=method, delta=config.delta, beta=config.beta)
    env = make_env(resolve_env(str(short_env))[1])
    seeds = [episode_seed(config.base_seed, 0, e) for e in range(3)]
    mine = _hand_loop(env, tmp_path / "mine.mcap", SupervisedPolicy(tiny_model, supervisor), seeds)
    assert _payloads(mine) == _payloads(recorded)
    assert len(_payloads(mine)) > 3 * 3
    contents = read_log(mine)
    assert contents.metadata["agent"] == "DQN" and contents.metadata["method"] == method
    assert verify_log(mine).ok
    for command in (("analyze", str(mine)), ("verify", str(mine)), ("replay", str(mine))):
        result = run_cli(*command)
        assert result.returncode == 0, (command, result.stderr)


def test_log_recorder_writes_the_same_bytes_every_time(tiny_model: Path, short_env: Path,
                                                      tmp_path: Path) -> None:
    """The same loop gives byte-identical files, built by the recorder's EpisodeSteps (the
    object scps record builds its episodes with)."""
    from record.runner import rollout

    built: list[int] = []
    original = rollout.EpisodeSteps.record

    def counting(self: rollout.EpisodeSteps) -> Any:
        built.append(self.episode)
        return original(self)

    seeds = [5, 6]
    paths = []
    for name in ("a.mcap", "b.mcap"):
        env = make_env(resolve_env(str(short_env))[1])
        policy = SupervisedPolicy(tiny_model, Supervisor("efficient", method="naive"))
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(rollout.EpisodeSteps, "record", counting)
            paths.append(_hand_loop(env, tmp_path / name, policy, seeds))
    assert built == [0, 1, 0, 1]
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert [int(e.seed) for e in read_log(paths[0]).episodes] == seeds


def test_log_recorder_misuse(tiny_model: Path, short_env: Path, tmp_path: Path) -> None:
    env = make_env(resolve_env(str(short_env))[1])
    policy = SupervisedPolicy(tiny_model, Supervisor())
    path = tmp_path / "x.mcap"
    recorder = LogRecorder(env, path, policy=policy, episodes=2)
    with pytest.raises(ScpsError, match="seed"):
        recorder.reset()
    obs, _ = recorder.reset(seed=1)
    with pytest.raises(ScpsError, match="no decision"):
        recorder.step(1)
    action, _ = policy.act(obs, recorder)
    with pytest.raises(ScpsError, match="not the decision's"):
        recorder.step((action + 1) % 5)
    done = False
    while not done:
        action, _ = policy.act(obs, recorder)
        obs, _, terminated, truncated, _ = recorder.step(action)
        done = terminated or truncated
    recorder.close()  # 1 of 2 episodes: stays .partial, readable
    assert not path.exists()
    partial = path.with_name(path.name + ".partial")
    assert len(read_log(partial).episodes) == 1
    with pytest.raises(ScpsError, match="episodes"):
        LogRecorder(env, tmp_path / "y.mcap", policy=policy, episodes=0)


def test_log_recorder_refuses_a_model_that_does_not_fit(tiny_model: Path, tmp_path: Path) -> None:
    env = make_env({**IN_DISTRIBUTION, "observation": {"type": "Kinematics", "vehicles_count": 7}})
    with pytest.raises(ScpsError, match="observations of shape"):
        LogRecorder(env, tmp_path / "z.mcap", policy=SupervisedPolicy(tiny_model, Supervisor()),
                    episodes=1)
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- a PPO agent
def test_ppo_recorded_analysed_replayed(tiny_ppo: Path, short_env: Path, tmp_path: Path) -> None:
    import torch
    from stable_baselines3 import PPO

    out = tmp_path / "ppo.mcap"
    result = run_cli("record", "--model", str(tiny_ppo), "--env", str(short_env), "--method",
                     "adaptive", "--episodes", "2", "--workers", "1", "--out", str(out),
                     "--no-progress")
    assert result.returncode == 0, result.stderr
    contents, columns = read_columns(out)
    assert contents.metadata["agent"] == "PPO"
    steps = len(columns["step"])
    assert columns["q_values"].shape == (steps, 0)  # a policy gives probabilities only
    model = PPO.load(tiny_ppo, device="cpu")
    with torch.no_grad():
        distribution: Any = model.policy.get_distribution(torch.as_tensor(columns["observation"]))
        theirs = distribution.distribution.probs.numpy()
    # ours: float64 numpy forward; SB3's: float32 torch; equal to float32 rounding
    np.testing.assert_allclose(columns["probs_base"], theirs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(columns["probs_base"], load_agent(tiny_ppo)(columns["observation"]))
    assert (columns["kl"] <= 0.1 + 1e-9).all()
    assert verify_log(out).ok
    for command in (("analyze", str(out), "--json", str(tmp_path / "report.json")),
                    ("replay", str(out), "--method", "filter"),
                    ("replay", str(out), "--sweep", "0.01,1")):
        result = run_cli(*command)
        assert result.returncode == 0, (command, result.stderr)
    assert (tmp_path / "report.json").stat().st_size > 0
    result = run_cli("replay", str(out), "--temperature", "2")
    assert result.returncode != 0 and "Q-values" in result.stderr
    assert "Traceback" not in result.stderr


def test_supervised_policy_act_is_the_recorders_decision(tiny_ppo: Path) -> None:
    supervisor = Supervisor("cautious", method="adaptive", delta=0.05)
    policy = SupervisedPolicy(tiny_ppo, supervisor)
    env = make_env(DENSE)
    obs, _ = env.reset(seed=2)
    action, decision = policy.act(obs, env)
    again = supervisor.decide(scene_from_env(env), probs=load_agent(tiny_ppo)(obs))
    assert action == decision.action == again.action
    np.testing.assert_array_equal(decision.probs, again.probs)
    with pytest.raises(ValueError, match="agent"):
        SupervisedPolicy(42, supervisor)
    with pytest.raises(ValueError, match="supervisor"):
        SupervisedPolicy(tiny_ppo, "cautious")
