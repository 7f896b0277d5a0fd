"""``scps export minari LOGS... --dataset-id ID``: logs as a Minari dataset for offline RL."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "export logs to another format: minari (a Minari dataset for offline RL)"


def configure(parser: argparse.ArgumentParser) -> None:
    """Declare ``scps export FORMAT PATH... --dataset-id ID``."""
    from record.logs.to_minari import DATA_FORMATS

    parser.add_argument("format", choices=("minari",), help="the output format")
    parser.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                        help="SCPS MCAP logs, or directories searched recursively (as analyze)")
    parser.add_argument("--dataset-id", required=True,
                        help="the Minari dataset id, e.g. scps/highway/cautious-v0 (written under "
                        "$MINARI_DATASETS_PATH, default ~/.minari/datasets)")
    parser.add_argument("--data-format", choices=DATA_FORMATS, default="arrow",
                        help="Minari's storage format (arrow; hdf5 needs h5py)")
    parser.add_argument("--author", default=None, help="the dataset's author (metadata)")


def run(args: argparse.Namespace) -> int:
    """Run ``scps export``."""
    from record.logs.logread import find_logs
    from record.logs.to_minari import export_minari

    dataset = export_minari(find_logs(args.paths), args.dataset_id, data_format=args.data_format,
                            author=args.author)
    print(f"Minari dataset {args.dataset_id!r} written: {dataset.total_episodes} episodes, "
          f"{dataset.total_steps} steps ({dataset.spec.data_path})")
    return 0
