"""The typed configuration key (``record.runner.config.ConfigKey``, ``analyze.load.ConfigId``).

A run's configuration comes from its metadata as a typed key; the ``config`` label and the
recorder's slug are rendered from it and never parsed back. Names holding the slug's separator
(``__``) used to break the positional parsing: here they must not.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from synthetic_logs import episode_record, run_metadata, write_log

from analyze.analysis import analyse
from analyze.dataset import file_sha256, load_dataset, write_dataset
from analyze.dataset_layout import MANIFEST, RUNS_FILE
from analyze.load import ConfigId, RecostPlan, RunInfo, load, read_runs
from record.runner.config import ConfigKey, RunConfig
from scps.errors import ScpsError
from scps.profiles import load_profile

SHIPPED = (load_profile("cautious"), load_profile("efficient"))
ENV_CONFIG = {"lanes_count": 4, "policy_frequency": 1}
CONFIGS = [
    RunConfig(),
    RunConfig(method="fixed", beta=0.5, filter=False, profile="efficient"),
    RunConfig(method="unsupervised", temperature=2.0),
    RunConfig(method="naive", sample=True),
    RunConfig(env="zero-shot", method="projection", temperature=0.5, sample=True),
]


@pytest.mark.parametrize("config", CONFIGS, ids=RunConfig.slug)
def test_the_metadata_key_is_the_config_key(config: RunConfig) -> None:
    metadata = run_metadata(method=config.method, profile=config.profile, env=config.env,
                            delta=config.delta, beta=config.beta, filter=config.filter,
                            temperature=config.temperature, sample=config.sample)
    info = RunInfo.from_metadata(Path("x.mcap"), metadata)
    assert info.key == config.key()
    assert info.slug == config.slug()
    assert (info.delta == config.delta) == (config.method == "adaptive")
    assert (info.beta == config.beta) == (config.method == "fixed")


def test_the_key_keeps_only_the_method_parameter() -> None:
    unsupervised = ConfigKey.of(env="e", method="unsupervised", profile="p", filter=True,
                                delta=0.3, beta=0.7)
    assert unsupervised.delta is None and unsupervised.beta is None
    assert unsupervised == ConfigKey.of(env="e", method="unsupervised", profile="p",
                                        filter=True, delta=0.1, beta=0.1)
    assert ConfigKey.of(env="e", method="adaptive", profile="p", filter=True, delta=0.3,
                        beta=0.7).slug() == "e__adaptive__p__delta0.3"


def test_labels_and_suffixes() -> None:
    key = RunConfig(temperature=2.0, sample=True).key()
    assert key.variant() == "temp2__sample"
    assert ConfigId(key).label() == "in-distribution__adaptive__cautious__delta0.1__temp2__sample"
    assert ConfigId(key, "ab" * 32, 7).label().endswith("__temp2__sample__modelabababab__seed7")
    assert ConfigId(key).with_profile("efficient").key == RunConfig(
        temperature=2.0, sample=True, profile="efficient").key()


@pytest.fixture(scope="module")
def odd_names(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Unsupervised and adaptive runs of an environment named ``my__road`` at temperature 2."""
    root = tmp_path_factory.mktemp("odd")
    for method in ("unsupervised", "adaptive"):
        for experiment in range(2):
            metadata = run_metadata(method=method, env="my__road", env_config=ENV_CONFIG,
                                    experiment=experiment, episodes=2, temperature=2.0)
            records = [episode_record(e, ["IDLE", "FASTER", "IDLE"], front_gap_m=15.0)
                       for e in range(2)]
            write_log(root / method / f"exp{experiment}.mcap", metadata, records)
    return root


def test_separator_in_a_name_does_not_shift_the_configuration(odd_names: Path) -> None:
    dataset = load([odd_names], recost=RecostPlan(stand_ins=SHIPPED))
    runs = dataset.runs[dataset.runs["recosted_from"].isna()]
    assert set(runs["config"]) == {"my__road__unsupervised__cautious__temp2",
                                   "my__road__adaptive__cautious__delta0.1__temp2"}
    assert set(dataset.runs["variant"]) == {"temp2"}
    for label, config in dataset.configs.items():
        assert config.label() == label and config.key.env == "my__road"
    configs = analyse(dataset).configs
    stand_in = "my__road__unsupervised__efficient__temp2"
    assert stand_in in configs.index
    assert configs.at[stand_in, "recosted_from"] == "cautious"
    assert configs.at[stand_in, "variant"] == "temp2"


def _export(logs: Path, directory: Path) -> Path:
    runs, notes = read_runs([logs], recost=RecostPlan(stand_ins=SHIPPED, export=SHIPPED))
    write_dataset(directory, runs, notes, recost_profiles=SHIPPED, root=logs, command="test")
    return directory


def _drop_settings(directory: Path) -> None:
    """Make the dataset one of version 1, written before runs.parquet stored temperature and
    sample."""
    path = directory / RUNS_FILE
    pq.write_table(pq.read_table(path).drop_columns(["temperature", "sample", "recorded_filter"]),
                   path)
    manifest = json.loads((directory / MANIFEST).read_text())
    manifest["files"][RUNS_FILE]["sha256"] = file_sha256(path)
    manifest["schema_version"] = 1
    (directory / MANIFEST).write_text(json.dumps(manifest))


def test_the_dataset_keeps_the_typed_key(odd_names: Path, tmp_path: Path) -> None:
    from_logs = load([odd_names], recost=RecostPlan(stand_ins=SHIPPED))
    from_dataset = load_dataset(_export(odd_names, tmp_path / "dataset"))
    assert from_dataset.configs == from_logs.configs
    assert list(from_dataset.runs["config"]) == list(from_logs.runs["config"])
    np.testing.assert_array_equal(from_dataset.runs["variant"], from_logs.runs["variant"])


def test_a_version_1_dataset_of_the_paper_settings_still_loads(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "exp0.mcap", run_metadata(method="adaptive", episodes=1),
              [episode_record(0, ["IDLE", "IDLE"])])
    directory = _export(logs, tmp_path / "dataset")
    expected = load_dataset(directory)
    _drop_settings(directory)
    older = load_dataset(directory)
    assert older.configs == expected.configs
    assert list(older.runs["config"]) == ["in-distribution__adaptive__cautious__delta0.1"]


def test_a_version_1_dataset_of_other_settings_is_refused(odd_names: Path, tmp_path: Path) -> None:
    directory = _export(odd_names, tmp_path / "dataset")
    _drop_settings(directory)
    with pytest.raises(ScpsError, match=r"records slug 'my__road__[\w.]+__temp2' but the configuration"):
        load_dataset(directory)


def test_a_version_2_dataset_needs_the_settings(odd_names: Path, tmp_path: Path) -> None:
    directory = _export(odd_names, tmp_path / "dataset")
    _drop_settings(directory)
    manifest = json.loads((directory / MANIFEST).read_text())
    (directory / MANIFEST).write_text(json.dumps({**manifest, "schema_version": 2}))
    with pytest.raises(ScpsError, match=r"lacks column\(s\) temperature, sample, recorded_filter"):
        load_dataset(directory)
