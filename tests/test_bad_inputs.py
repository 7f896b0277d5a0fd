"""A bad-input corpus for every file and flag a user supplies (issue #17): each one gives one
error line naming the problem and a non-zero exit, never a traceback, and leaves no output."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from record.runner.config import RunConfig, Task
from record.sim.envs import EnvSpecError, resolve_env
from scps.cli import main

GOOD_PROFILE = """name = "p"
[norms]
speed_limit_mps = 25.0
following_distance_m = 15.0
min_ttc_s = 3.0
lane_preference = "right"
"""

#: name -> file contents, written into the test's folder before each case
FILES: dict[str, str] = {
    "pf0.json": json.dumps({"policy_frequency": 0}),
    "pf_str.json": json.dumps({"policy_frequency": "1"}),
    "pf_nan.json": '{"policy_frequency": NaN}',
    "pf_neg.json": json.dumps({"policy_frequency": -1}),
    "pf_float.json": json.dumps({"policy_frequency": 1.5}),
    "pf_over_sim.json": json.dumps({"policy_frequency": 20, "simulation_frequency": 15}),
    "duration_huge.json": json.dumps({"duration": 1e12}),
    "duration_bool.json": json.dumps({"duration": True}),
    "sim0.json": json.dumps({"simulation_frequency": 0}),
    "lanes0.json": json.dumps({"lanes_count": 0}),
    "vehicles_neg.json": json.dumps({"vehicles_count": -3}),
    "speeds.json": json.dumps({"reward_speed_range": [30, 20]}),
    "deep.json": '{"a":' * 5000 + "1" + "}" * 5000,
    "nested.json": json.dumps({"observation": json.loads('{"a":' * 40 + "1" + "}" * 40)}),
    "list.json": "[1, 2]",
    "broken.json": "{",
    "binary.json": "\udcff",
    "deep.toml": 'name = "x"\nbad = ' + "[" * 5000 + "]" * 5000 + "\n",
    "deep_tables.toml": 'name = "x"\n[' + ".".join(["a"] * 3000) + "]\n",
    "big.toml": GOOD_PROFILE + "[norms.weights]\nSpeedNorm = 1e308\nBrakingNorm = 1e308\n",
    "unknown.toml": GOOD_PROFILE + "colour = 1\n",
    "nan.toml": GOOD_PROFILE.replace("25.0", "nan"),
    "grid.toml": "[[",
    "not_a_model.zip": "not a zip",
    "aggressive.json": json.dumps(
        {"other_vehicles_type": "highway_env.vehicle.behavior.AggressiveVehicle"}),
    # issue #24 item 11: names and values both simulators run, or both refuse
    "typo.json": json.dumps({"lanes_cont": 3}),
    "vehicles0.json": json.dumps({"vehicles_count": 0}),
    "controlled0.json": json.dumps({"controlled_vehicles": 0}),
    "density_str.json": json.dumps({"vehicles_density": "x"}),
    "lane99.json": json.dumps({"initial_lane_id": 99}),
    "vehicle_type.json": json.dumps({"other_vehicles_type": "highway_env.vehicle.behavior.Nope"}),
    "grayscale.json": json.dumps({"observation": {
        "type": "GrayscaleObservation", "observation_shape": [128, 64], "stack_size": 4,
        "weights": [0.2989, 0.5870, 0.1140]}}),
    "kinematics_option.json": json.dumps({"observation": {"type": "Kinematics", "colour": 1}}),
    "action.json": json.dumps({"action": {"type": "ContinuousAction"}}),
    "manual.json": json.dumps({"manual_control": True}),
    # issue #24 item 12: a policy function that raises or exits
    "bad_policies.py": "import sys\n\n"
                       "def raises_runtime(obs):\n    raise RuntimeError('boom')\n\n"
                       "def raises_key(obs):\n    return {}['q']\n\n"
                       "def exits(obs):\n    sys.exit(0)\n",
    "exits_on_import.py": "import sys\nsys.exit(0)\n",
}

RECORD = ["record", "--model", "{model}", "--env", "{env}", "--workers", "1", "--no-progress",
          "--episodes", "1", "--out", "out.mcap"]


def _policy(*changes: str) -> list[str]:
    """RECORD without --model, with ``changes`` (a --policy names the agent)."""
    argv = _record(*changes)
    at = argv.index("--model")
    return argv[:at] + argv[at + 2:]


def _record(*changes: str) -> list[str]:
    """RECORD with ``--flag value`` pairs replaced or added."""
    argv = list(RECORD)
    for flag, value in zip(changes[::2], changes[1::2], strict=True):
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return argv


CASES: list[tuple[list[str], str]] = [
    # environment overrides
    (_record("--env", "pf0.json"), "'policy_frequency' must be in"),
    (_record("--env", "pf_str.json"), "'policy_frequency' must be an integer"),
    (_record("--env", "pf_nan.json"), "'policy_frequency' must be an integer"),
    (_record("--env", "pf_neg.json"), "'policy_frequency' must be in"),
    (_record("--env", "pf_float.json"), "'policy_frequency' must be an integer"),
    (_record("--env", "pf_over_sim.json"), "must not exceed 'simulation_frequency'"),
    (_record("--env", "duration_huge.json"), "'duration' must be in"),
    (_record("--env", "duration_bool.json"), "'duration' must be a finite number"),
    (_record("--env", "sim0.json"), "'simulation_frequency' must be in"),
    (_record("--env", "lanes0.json"), "'lanes_count' must be in"),
    (_record("--env", "vehicles_neg.json"), "'vehicles_count' must be in"),
    (_record("--env", "speeds.json"), "'reward_speed_range'"),
    (_record("--env", "deep.json"), "nested too deeply"),
    (_record("--env", "nested.json"), "'observation' nests deeper than"),
    (_record("--env", "list.json"), "must hold a JSON object"),
    (_record("--env", "broken.json"), "is not valid JSON"),
    (_record("--env", "missing.json"), "does not exist"),
    (_record("--env", "highway"), "unknown environment"),
    (_record("--env", "typo.json"), "unknown key 'lanes_cont'; the valid keys are action, "
     "centering_position, collision_reward, controlled_vehicles, duration, ego_spacing"),
    (_record("--env", "vehicles0.json"), "'vehicles_count' must be in [1, 500], got 0"),
    (_record("--env", "controlled0.json"), "'controlled_vehicles' must be in [1, 1], got 0"),
    (_record("--env", "density_str.json"), "'vehicles_density' must be a finite number"),
    (_record("--env", "lane99.json"), "'initial_lane_id' must be null or a lane in 0..3"),
    (_record("--env", "vehicle_type.json"), "'other_vehicles_type' must be one of"),
    (_record("--env", "grayscale.json"), "'observation' must be a Kinematics observation"),
    (_record("--env", "kinematics_option.json"), "'observation' has unknown option 'colour'"),
    (_record("--env", "action.json"), "'action' must be {\"type\": \"DiscreteMetaAction\"}"),
    (_record("--env", "manual.json"), "'manual_control' must be false"),
    (_record("--env", "vehicles0.json", "--sim", "highway-env"), "'vehicles_count' must be in"),
    (_record("--env", "lane99.json", "--sim", "highway-env"), "'initial_lane_id' must be null"),
    (["train", "--env", "typo.json", "--out", "t"], "unknown key 'lanes_cont'"),
    (["train", "--env", "grayscale.json", "--out", "t"], "'observation' must be a Kinematics"),
    # policy functions and agents
    (_policy("--policy", "bad_policies:raises_runtime"),
     "policy bad_policies:raises_runtime raised RuntimeError: boom"),
    (_policy("--policy", "bad_policies:raises_key"),
     "policy bad_policies:raises_key raised KeyError: 'q'"),
    (_policy("--policy", "bad_policies:exits"), "policy bad_policies:exits called sys.exit(0)"),
    (_policy("--policy", "exits_on_import:f"), "cannot import 'exits_on_import': SystemExit: 0"),
    (["train", "--seed", "-1", "--out", "t"], "--seed must be in 0..4294967295"),
    (["train", "--torch-threads", "100000", "--out", "t"], "--torch-threads must be in 1.."),
    # seeds, workers and the other numbers
    (_record("--seed", "-1"), "--seed must be an integer >= 0, got -1"),
    (_record("--seed", str(2 ** 62)), "above the maximum 9223372036854775807 (2^63 - 1): use a --seed"),
    (_record("--seed", str(2 ** 70)), "above the maximum"),
    (_record("--workers", "0"), "--workers must be an integer in 1.."),
    (_record("--workers", "100000"), "--workers must be an integer in 1.."),
    (_record("--episodes", "0"), "episodes"),
    (_record("--episodes", "1001"), "episodes"),
    (_record("--delta", "nan"), "delta"),
    (_record("--beta", "-1", "--method", "fixed"), "beta"),
    (_record("--temperature", "inf"), "temperature"),
    (_record("--method", "greedy"), "unknown method"),
    (_record("--experiments", "0"), "experiments"),
    # simulators, backends and policy functions: library errors name fields, the CLI the flags
    (_record("--env", "aggressive.json", "--sim", "batch"),
     "--sim batch cannot simulate environment 'aggressive.json': other_vehicles_type must be"),
    (_policy("--policy", "nocolon"), "--policy must be package.module:function, got 'nocolon'"),
    (_record("--policy", "bad_policies:exits"), "--model and --policy both name the agent"),
    (_policy("--policy", "json:no_such"), "--policy json:no_such: 'json' has no callable"),
    # profiles
    (_record("--profile", "missing.toml"), "cannot read profile"),
    (_record("--profile", "deep.toml"), "nested too deeply"),
    (_record("--profile", "deep_tables.toml"), "nested too deeply"),
    (_record("--profile", "big.toml"), "weights too large"),
    (_record("--profile", "unknown.toml"), "unknown key"),
    (_record("--profile", "nan.toml"), "must be finite"),
    (_record("--profile", "reckless"), "unknown profile"),
    (["profiles", "check", "deep.toml"], "nested too deeply"),
    (["profiles", "check", "big.toml"], "weights too large"),
    (["profiles", "check", "missing.toml"], "cannot read profile"),
    # models, grids, outputs
    (_record("--model", "missing.zip"), "missing.zip"),
    (_record("--grid", "grid.toml"), "grid.toml"),
    (_record("--grid", "missing.toml"), "missing.toml"),
    (_record("--out", "{log}"), "another configuration"),
    (_record("--out", "x.mcap", "--experiments", "2"), "one experiment"),
    # analyze
    (["analyze", "nothing"], "no such file or directory"),
    (["analyze", "{log}", "--resamples", "5"], "--resamples must be in 100..100000"),
    (["analyze", "{log}", "--json", "."], "is a directory"),
    (["analyze", "{log}", "--tables", "pf0.json"], "is a file, expected a directory"),
    (["analyze", "{log}", "--profile", "deep.toml"], "nested too deeply"),
    (["analyze", "{log}", "--json", "{log}"], "is the input"),
    (["analyze", "not_a_model.zip"], "not a readable MCAP file"),
    # replay
    (["replay", "{log}", "--delta", "abc"], "--delta must be a number"),
    (["replay", "{log}", "--delta", "-1"], "delta"),
    (["replay", "{log}", "--method", "greedy"], "--method: unknown method 'greedy'; choose one of"),
    (["replay", "{log}", "--episodes", "99"], "99"),
    (["replay", "{log}", "--episodes", "x-"], "x-"),
    (["replay", "{log}", "--json", "nowhere/out.json"], "does not exist"),
    (["replay", "{log}", "--save", "{log}"], "is the input"),
    (["replay", "{log}", "--profile", "deep.toml"], "nested too deeply"),
    (["replay", "{log}", "--profile", "big.toml"], "weights too large"),
    (["replay", "missing.mcap"], "no such log file"),
    (["replay", "broken.json"], "not a readable MCAP file"),
    # verify
    (["verify", "missing.mcap"], "no such file or directory"),
    (["verify", "broken.json"], "not a readable MCAP file"),
]


@pytest.fixture()
def workspace(tmp_path: Path, recorded_log: Path, monkeypatch: pytest.MonkeyPatch,
              tiny_model: Path, short_env: Path) -> dict[str, str]:
    """A folder holding every corpus file, a copy of a log, and the command's cwd."""
    for name, text in FILES.items():
        (tmp_path / name).write_text(text, encoding="utf-8", errors="surrogateescape")
    shutil.copy(recorded_log, tmp_path / "log.mcap")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr("sys.dont_write_bytecode", True)  # importing bad_policies writes nothing
    return {"model": str(tiny_model), "env": str(short_env), "log": "log.mcap"}


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize(("argv", "expected"), CASES, ids=[" ".join(a[:1] + a[-2:]) if
                                                            a[0] != "record" else
                                                            "record " + e for a, e in CASES])
def test_bad_input_is_one_line_and_no_output(argv: list[str], expected: str,
                                             workspace: dict[str, str], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    before = _snapshot(tmp_path)
    code = main([a.format(**workspace) for a in argv])
    captured = capsys.readouterr()
    assert code == 2, (code, captured)
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and expected in lines[0], captured.err
    assert "Traceback" not in captured.err + captured.out
    assert _snapshot(tmp_path) == before  # nothing written, nothing changed


def test_library_errors_name_fields(short_env: Path, tmp_path: Path) -> None:
    """Library validation names the field (the CLI's flag names are the CLI's business)."""
    with pytest.raises(EnvSpecError, match="'duration'"):
        bad = tmp_path / "d.json"
        bad.write_text(json.dumps({"duration": -1}))
        resolve_env(str(bad))
    from record.agents.policy import load_function
    from record.runner.run import run_tasks, uses_batch
    from scps.errors import FieldError

    def field_of(call: Any, *args: Any, **kwargs: Any) -> tuple[str, str]:
        with pytest.raises(FieldError) as caught:
            call(*args, **kwargs)
        assert "--" not in str(caught.value), caught.value
        return caught.value.field, str(caught.value)

    config = RunConfig(env=str(short_env), base_seed=-5)
    assert field_of(config.validate) == ("base_seed", "base_seed must be an integer >= 0, got -5")
    field, message = field_of(Task(RunConfig(base_seed=2 ** 60), 3, tmp_path / "x.mcap")
                              .validate_seeds)
    assert field == "base_seed" and message.endswith("use a base_seed of at most 922337203685476")
    Task(RunConfig(base_seed=(2 ** 63 - 1) // 10_000 - 1), 9, tmp_path / "x.mcap").validate_seeds()
    for workers in (0, 10 ** 6, 1.5, True):
        field, message = field_of(run_tasks, [], workers=workers)
        assert field == "workers" and message.startswith("workers must be an integer")
    assert field_of(run_tasks, [], backend="slurm")[0] == "backend"
    assert field_of(uses_batch, "in-distribution", "fast")[0] == "sim"
    assert field_of(load_function, "nocolon")[0] == "policy"
    assert field_of(load_function, "json:dumps", "logits")[0] == "policy_output"


def test_replay_sink_errors_name_fields(monkeypatch: pytest.MonkeyPatch) -> None:
    """``replay.sinks`` names the sink's field; ``scps replay`` says the flag (test_replay_viewer
    checks the command's wording)."""
    from replay import sinks
    from scps.cli import build_parser
    from scps.errors import FieldError

    def caught(call: Any, *args: Any, **kwargs: Any) -> FieldError:
        with pytest.raises(FieldError) as error:
            call(*args, **kwargs)
        assert "--" not in str(error.value), error.value
        return error.value

    assert str(caught(sinks.check_port, "web_port", 0)) == \
        "web_port must be a port number in 1..65535, got 0"
    error = caught(sinks.grpc_url, "nowhere")
    assert error.field == "connect" and str(error).startswith("connect: 'nowhere' is not a viewer")
    monkeypatch.setattr(sinks, "viewer_binary", lambda: None)
    error = caught(sinks.start_rerun, "serve-web", [], 1, detach=False)
    assert error.field == "serve_web" and str(error).endswith("save FILE.rrd needs none")
    flags = build_parser().parse_args(["replay", "x.mcap"])._flags
    assert error.renamed(flags).startswith("--serve-web: the Rerun viewer binary was not found")
    assert error.renamed(flags).endswith("--save FILE.rrd needs none")

def test_worker_pool_is_capped_by_the_episodes(tiny_model: Path, short_env: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """``--workers 6 --episodes 1`` simulates in this process: no pool of idle workers."""
    import record.runner.run as run

    used: list[int] = []
    original = run.local_executor

    def spy(workers: int, **kwargs: Any) -> Any:
        used.append(workers)
        return original(workers, **kwargs)

    monkeypatch.setattr(run, "local_executor", spy)
    config = RunConfig(env=str(short_env), model=tiny_model, episodes=1)
    run.run_tasks([Task(config, 0, tmp_path / "a.mcap")], workers=6, progress=False)
    assert used == [1]
