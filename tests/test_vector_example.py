"""docs/example_train_batched.py runs as shipped (briefly) and saves a MaskablePPO zip that the
recorder loads."""

from __future__ import annotations

import runpy
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "example_train_batched.py"


def test_the_batched_maskable_ppo_example_trains_and_saves(tmp_path: Path) -> None:
    from record.agents.policy import load_agent

    main = runpy.run_path(str(EXAMPLE))["main"]
    out = main(["--timesteps", "256", "--n-envs", "8", "--out", str(tmp_path / "m.zip")])
    assert out.exists() and load_agent(out).algorithm == "MaskablePPO"
