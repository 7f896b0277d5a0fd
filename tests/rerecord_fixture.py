"""Re-record the shipped fixture log: ``python tests/rerecord_fixture.py`` (from the repository root).

``scps record --episodes 3`` (the default configuration: in-distribution, adaptive, cautious,
the shipped model; portable numerics, as the command runs by default), then the log written
again without the road view topics: the fixture predates them (``tests/test_schema.py`` rewrites
it without them and expects its bytes; ``tests/test_view.py`` adds them and expects the same SCPS
messages).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "in-distribution_adaptive_cautious_3ep.mcap"


def main() -> None:
    """Record into a temporary folder, then replace the fixture by the view-less rewrite."""
    from record.logs.logfile import LogWriter
    from record.logs.logread import episode_records, read_log

    with tempfile.TemporaryDirectory() as tmp:
        recorded = Path(tmp) / "fixture.mcap"
        subprocess.run([sys.executable, "-m", "scps.cli", "record", "--episodes", "3",
                        "--no-progress", "--out", str(recorded)], check=True)
        metadata = {k: v for k, v in read_log(recorded).metadata.items() if k != "schema_version"}
        rewritten = Path(tmp) / "rewritten.mcap"
        with LogWriter(rewritten, metadata, view=False) as log:
            for record in episode_records(recorded):
                log.write_episode(record)
            log.mark_complete()
        FIXTURE.write_bytes(rewritten.read_bytes())
    print(f"{FIXTURE} written ({FIXTURE.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
