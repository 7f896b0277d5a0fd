"""The README's Python example runs as shipped: a PPO supervised in a plain loop, logged, analysed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from record.logs.logread import read_log
from record.logs.verify import verify_log

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "example_supervise_ppo.py"


def test_example_script_runs(tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, str(EXAMPLE), "--out", str(tmp_path),
                             "--episodes", "2", "--train-steps", "64"],
                            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    log = tmp_path / "ppo.mcap"
    contents = read_log(log)
    assert len(contents.episodes) == 2 and contents.metadata["agent"] == "PPO"
    assert verify_log(log).ok
    assert "cost_rate_per_hour" in result.stdout and "episodes" in result.stdout
