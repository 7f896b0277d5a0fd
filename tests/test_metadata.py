"""The ``scps.run`` metadata record (record.logs.metadata): one writer, one parser, one upgrade;
every value checked like user input, a digest against damage, and a fuzzer of lying fields."""

from __future__ import annotations

import json
import random
import string
from pathlib import Path
from typing import Any

import pytest
from synthetic_logs import episode_record, run_metadata, write_log

from record.logs import metadata
from record.logs.logfile import LogError
from record.logs.logread import logged_terms, read_log
from record.sim.envs import IN_DISTRIBUTION, ZERO_SHOT
from scps.costs import describe_terms
from scps.profiles import load_profile, profile_to_toml

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def _resealed(record: dict[str, str], **changes: str) -> dict[str, str]:
    """``record`` with ``changes`` and a digest that matches them (a lying writer)."""
    out = {**record, **changes}
    out[metadata.DIGEST_KEY] = metadata.digest(out)
    return out


def _old(record: dict[str, str]) -> dict[str, str]:
    """``record`` as the first writers wrote it: no digest, terms, agent, temperature or
    action_selection, and a config JSON without temperature and sample."""
    out = {k: v for k, v in record.items()
           if k not in (metadata.DIGEST_KEY, "terms", "agent", "temperature", "action_selection")}
    config = json.loads(out["config"])
    del config["temperature"], config["sample"]
    out["config"] = json.dumps(config, sort_keys=True)
    return out


def test_write_then_parse_round_trips() -> None:
    record = run_metadata(method="fixed", profile="efficient", env="zero-shot", experiment=4,
                          episodes=7, beta=0.3, temperature=2.0, sample=True, base_seed=11)
    meta = metadata.parse(record, "x.mcap")
    assert metadata.write(meta) == record
    assert (meta.method, meta.config.beta, meta.experiment, meta.sample) == ("fixed", 0.3, 4, True)
    assert meta.key.slug() == "zero-shot__fixed__efficient__beta0.3__temp2__sample"
    assert meta.env_config == ZERO_SHOT and meta.dt_s == 1.0
    assert record["seed_scheme"] == metadata.SEED_SCHEME and record["action_selection"] == "sample"
    assert set(record) == metadata.known_keys()


def test_dt_s_is_one_over_the_policy_frequency() -> None:
    assert metadata.policy_period_s({"policy_frequency": 4}) == 0.25
    record = run_metadata(env="fast", env_config={**IN_DISTRIBUTION, "policy_frequency": 5})
    assert metadata.parse(record, "x").dt_s == 0.2


def test_upgrade_reads_logs_of_the_first_writers() -> None:
    """An old record (no digest, terms, agent, temperature, action_selection) parses to the
    same value: upgrade() gives the keys added since."""
    record = run_metadata(method="adaptive", delta=0.2)
    old = _old(record)
    assert metadata.upgrade(old, "x")["agent"] == "DQN"
    assert metadata.parse(old, "x") == metadata.parse(record, "x")
    assert logged_terms(old) == describe_terms(load_profile("cautious"))


def test_the_shipped_fixture_parses() -> None:
    meta = metadata.parse(read_log(FIXTURE).metadata, FIXTURE)
    assert meta.key.slug() == "in-distribution__adaptive__cautious__delta0.1"
    assert meta.agent == "DQN" and meta.config.episodes == 3


def test_a_record_without_digest_must_hold_known_keys_only() -> None:
    """A flipped key name in a log without digest is refused, not ignored."""
    old = _old(run_metadata())
    old["metadata_sha25&"] = "x"
    with pytest.raises(LogError, match="no metadata_sha256 and unknown key"):
        metadata.parse(old, "x")


def test_later_keys_are_kept_under_a_valid_digest() -> None:
    record = _resealed(run_metadata(), fingerprint='{"numpy": "9"}')
    assert metadata.upgrade(record, "x")["fingerprint"] == '{"numpy": "9"}'
    metadata.parse(record, "x")


#: (key, lying value, what the message says) from issue #24 item 9 and item 12
LIES: list[tuple[str, str, str]] = [
    ("env_config", json.dumps({**IN_DISTRIBUTION, "policy_frequency": -1}), "policy_frequency"),
    ("env_config", json.dumps({**IN_DISTRIBUTION, "policy_frequency": 0}), "policy_frequency"),
    ("env_config", json.dumps({k: v for k, v in IN_DISTRIBUTION.items()
                               if k != "policy_frequency"}), "lacks policy_frequency"),
    ("env_config", "[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ("env_config", '{"a":' * 50 + "1" + "}" * 50, "nests deeper"),
    ("env_config", json.dumps(ZERO_SHOT), "not the configuration of the named environment"),
    ("env", "zero-shot", "'env' is 'zero-shot' but its config says 'in-distribution'"),
    ("profile", "efficient", "'profile' is 'efficient' but its profile_toml says 'cautious'"),
    ("profile_toml", profile_to_toml(load_profile("efficient")), "'profile' is 'cautious'"),
    ("profile_toml", "name = [", "not a valid profile"),
    ("temperature", "0.0", "'temperature' is '0.0' but its config says '1.0'"),
    ("method", "bogus", "'method' is 'bogus' but its config says 'adaptive'"),
    ("delta", "nan", "'delta' is 'nan'"),
    ("experiment", "9" * 30, "'experiment' must be an integer"),
    ("experiment", str(10 ** 18), "invalid episode seeds"),
    ("experiment", "-1", "'experiment' must be >= 0"),
    ("episodes", "0", "'episodes' is '0'"),
    ("action_selection", "sample", "'action_selection' is 'sample' but its config says 'argmax'"),
    ("terms", "[]", "does not describe the terms of its profile_toml"),
    ("terms", '[{"name": 1}]', "not a list of term descriptions"),
    ("agent", "SAC", "'agent' must be one of"),
    ("model_sha256", "xyz", "'model_sha256' must be 64 lowercase hex digits"),
    ("package_versions", "[1]", "must be a JSON object"),
    ("schema_version", "1", ""),  # the truth: accepted
]


def _config_lie(record: dict[str, str], **fields: Any) -> dict[str, str]:
    config = json.loads(record["config"])
    config.update(fields)
    return {"config": json.dumps(config)}


@pytest.mark.parametrize(("key", "value", "message"), LIES, ids=[f"{k}={v[:20]}" for k, v, _ in LIES])
def test_lying_fields_under_a_valid_digest_are_refused(key: str, value: str, message: str) -> None:
    record = run_metadata(method="adaptive")
    lying = _resealed(record, **{key: value})
    if not message:
        metadata.parse(lying, "x.mcap")
        return
    with pytest.raises(LogError) as caught:
        metadata.parse(lying, "x.mcap")
    text = str(caught.value)
    assert text.startswith("x.mcap: log metadata") and message in text and "\n" not in text, text


@pytest.mark.parametrize(("fields", "message"), [
    ({"temperature": -1.0}, "temperature must be a finite number > 0"),
    ({"method": "bogus"}, "unknown method 'bogus'"),
    ({"episodes": 10 ** 6}, "episodes must be in 1..1000"),
    ({"delta": "0.1"}, "field 'delta' must be int or float"),
    ({"filter": 1}, "field 'filter' must be bool"),
    ({"colour": 1}, "unknown field(s) 'colour'"),
])
def test_a_lying_config_is_refused(fields: dict[str, Any], message: str) -> None:
    record = run_metadata(method="adaptive")
    with pytest.raises(LogError, match="'config'") as caught:
        metadata.parse(_resealed(record, **_config_lie(record, **fields)), "x")
    assert message in str(caught.value)


@pytest.mark.parametrize("key", ["method", "delta", "action_selection", "profile_toml", "config",
                                 "experiment", "env_config"])
def test_a_missing_key_is_named(key: str) -> None:
    record = run_metadata()
    lying = _resealed({k: v for k, v in record.items() if k != key})
    with pytest.raises(LogError, match=f"lacks '{key}'"):
        metadata.parse(lying, "x")
    if key == "action_selection":  # the first writers had none: upgrade() gives it
        return
    old = {k: v for k, v in _old(record).items() if k != key}
    with pytest.raises(LogError, match=f"lacks '{key}'"):
        metadata.parse(old, "x")


def test_any_change_without_a_new_digest_is_refused() -> None:
    """A flip of any character of any value (a torn log has no CRC over its metadata) is
    caught by the digest."""
    record = run_metadata(method="adaptive")
    rng = random.Random(0)
    for _ in range(300):
        key = rng.choice(sorted(record))
        value = record[key]
        if not value:
            continue
        at = rng.randrange(len(value))
        flipped = chr(ord(value[at]) ^ (1 << rng.randrange(7)))
        damaged = {**record, key: value[:at] + flipped + value[at + 1:]}
        with pytest.raises(LogError, match="metadata"):
            metadata.parse(damaged, "x")


def _garbage(rng: random.Random, value: str) -> str:
    """A plausible lie for a value: a neighbour number, a wrong type, an edit, a big one."""
    choices = [
        lambda: str(rng.choice([-1, 0, 1, 2, 10 ** 20, -(10 ** 20)])),
        lambda: rng.choice(["nan", "inf", "-0.0", "1e308", "true", "null", "[]", "{}", ""]),
        lambda: json.dumps(rng.choice([[1, 2], {"a": 1}, "x", 3.5, False])),
        lambda: "".join(rng.choice(string.printable) for _ in range(rng.randrange(1, 30))),
        lambda: value.replace(rng.choice(value or "x"), rng.choice(string.ascii_letters), 1),
        lambda: value[: rng.randrange(len(value) + 1)],
    ]
    return rng.choice(choices)()


def test_fuzzed_metadata_is_refused_in_one_line_or_tells_the_truth() -> None:
    """Random lies in random keys under a valid digest (valid CRCs, lying fields): parse either
    refuses with one LogError line or returns metadata whose every stated fact is the record's
    (nothing else ever escapes)."""
    rng = random.Random(1)
    configs = [run_metadata(method=m, profile=p, env=e) for m, p, e in [
        ("adaptive", "cautious", "in-distribution"), ("fixed", "efficient", "zero-shot"),
        ("unsupervised", "cautious", "zero-shot")]]
    refused = accepted = 0
    for _ in range(600):
        record = dict(rng.choice(configs))
        for _ in range(rng.randrange(1, 3)):
            key = rng.choice(sorted(record))
            record[key] = _garbage(rng, record[key])
        record = _resealed(record)
        try:
            meta = metadata.parse(record, "f.mcap")
        except LogError as err:
            assert "\n" not in str(err) and str(err).startswith("f.mcap: log metadata")
            refused += 1
            continue
        accepted += 1
        rewritten = metadata.write(meta)
        assert metadata.parse(rewritten, "f") == meta
        for key in metadata.DERIVED:  # what the record states is what the value says
            assert metadata.parse(_resealed({**record, key: rewritten[key]}), "f") == meta
    assert refused > 500 and accepted > 0, (refused, accepted)


def test_flips_in_a_torn_logs_metadata_never_give_other_labels(tmp_path: Path) -> None:
    """A torn log has no data CRC; every byte flip in its metadata record is refused (by the
    digest or the reader) or leaves the record as written."""
    path = write_log(tmp_path / "t.mcap", run_metadata(method="adaptive"),
                     [episode_record(0, ["IDLE"] * 3)], complete=False)
    data = bytearray(path.read_bytes())
    written = read_log(path).metadata
    start = data.index(b"scps.run")
    end = data.index(written[metadata.DIGEST_KEY].encode()) + 64
    torn = bytes(data[: len(data) - 40])  # cut the footer and summary: no CRC covers the metadata
    rng = random.Random(2)
    outcomes = {"refused": 0, "same": 0}
    for _ in range(250):
        at = rng.randrange(start, end)
        flipped = bytearray(torn)
        flipped[at] ^= 1 << rng.randrange(8)
        target = tmp_path / "f.mcap.partial"
        target.write_bytes(bytes(flipped))
        try:
            meta = metadata.parse(read_log(target).metadata, target)
        except LogError:
            outcomes["refused"] += 1
            continue
        assert metadata.write(meta) == written
        outcomes["same"] += 1
    assert outcomes["refused"] > 200, outcomes


CUSTOM_TOML = profile_to_toml(load_profile("cautious")) + (
    '\n[norms.custom.KeepLeft]\nfunction = "nowhere:keep_left"\nweight = 1.0\n')


def _lying_logs(folder: Path) -> dict[str, Path]:
    """Complete logs (valid CRCs, valid digest) whose metadata lies, by case."""
    from scps.profiles import parse_profile

    record = run_metadata(method="adaptive")
    custom = parse_profile(CUSTOM_TOML)
    lies = {
        "policy_frequency0": {"env_config": json.dumps({**IN_DISTRIBUTION, "policy_frequency": 0})},
        "deep_env": {"env_config": '{"a":' * 5000 + "1" + "}" * 5000},
        "bogus_method": {"method": "bogus"},
        "huge_experiment": {"experiment": "9" * 400},
        "zero_shot_name": {"env": "zero-shot"},
        "custom_term": {"profile_toml": CUSTOM_TOML, "terms": json.dumps(describe_terms(custom))},
    }
    paths = {}
    for name, changes in lies.items():
        path = write_log(folder / f"{name}.mcap", run_metadata(method="adaptive"),
                         [episode_record(0, ["IDLE", "FASTER"])])
        data = path.read_bytes()
        # rewrite the file with the lying record: the writer itself writes it, so CRCs are valid
        from record.logs.logfile import LogWriter
        from record.logs.logread import episode_records

        records = episode_records(path)
        path.unlink()
        with LogWriter(path, _resealed(record, **changes)) as log:
            for item in records:
                log.write_episode(item)
            log.mark_complete()
        assert path.read_bytes() != data
        paths[name] = path
    return paths


def test_commands_refuse_lying_metadata_in_one_line(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """analyze, verify and replay on complete logs with valid CRCs whose metadata lies: one
    error line, exit 2, never a traceback or a wrong label (#24 items 9 and 12)."""
    from scps.cli import main

    for name, path in _lying_logs(tmp_path).items():
        for command in (["analyze", str(path)], ["verify", str(path)], ["replay", str(path)]):
            code = main(command)
            captured = capsys.readouterr()
            lines = captured.err.strip().splitlines()
            assert code == 2, (name, command, captured)
            assert len(lines) == 1 and "error:" in lines[0], (name, command, captured.err)
            assert "Traceback" not in captured.err + captured.out


def test_columns_older_logs_lack_are_derived_in_one_place() -> None:
    """``ego_lane`` (logged since the lane statistics) is derived from the scene columns of a
    log without it, by the reader's upgrade_columns, identically."""
    from record.logs.logread import read_columns, upgrade_columns

    _, columns = read_columns(FIXTURE)
    older = {k: v for k, v in columns.items() if k != "ego_lane"}
    upgraded = upgrade_columns(dict(older), {"ego_lane", "step"})
    assert set(upgraded) == {"ego_lane", "step"}
    assert (upgraded["ego_lane"] == columns["ego_lane"]).all()
    assert upgraded["ego_lane"].dtype == columns["ego_lane"].dtype


def test_the_writer_never_writes_a_record_the_readers_refuse() -> None:
    import dataclasses

    meta = metadata.parse(run_metadata(), "x")
    bad = dataclasses.replace(meta, env_config={**IN_DISTRIBUTION, "policy_frequency": 0})
    with pytest.raises(LogError, match="the metadata to be written: log metadata 'env_config'"):
        metadata.write(bad)
    with pytest.raises(LogError, match="'terms' does not describe"):
        metadata.write(dataclasses.replace(meta, terms=[]))
