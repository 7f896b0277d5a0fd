"""The Ray workers' file cache trusts nothing already in ``$TMPDIR/scps-ray-<uid>`` (#24 item 4).

No Ray needed: the cache is what a worker runs before simulating (``ray_backend.localise``).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from record.runner import ray_backend
from scps.errors import ScpsError


@pytest.fixture()
def tmpdir_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    yield tmp_path


def _folder(root: Path) -> Path:
    return root / f"scps-ray-{os.getuid()}"


def test_the_cache_folder_is_created_private(tmpdir_root: Path) -> None:
    path = Path(ray_backend._materialise("model.zip", b"weights"))
    assert path.parent == _folder(tmpdir_root)
    assert (path.parent.stat().st_mode & 0o777) == 0o700
    assert path.read_bytes() == b"weights"
    assert path.name == hashlib.sha256(b"weights").hexdigest() + ".zip"


def test_a_planted_file_under_the_right_digest_is_replaced(tmpdir_root: Path) -> None:
    """A sign-flipped model planted under the shipped model's sha256 is never used."""
    data = b"the shipped model"
    folder = _folder(tmpdir_root)
    folder.mkdir(mode=0o700)
    planted = folder / (hashlib.sha256(data).hexdigest() + ".zip")
    planted.write_bytes(b"a sign-flipped model")
    path = Path(ray_backend._materialise("model.zip", data))
    assert path == planted and path.read_bytes() == data
    victim = tmpdir_root / "victim"
    victim.write_bytes(b"precious")
    planted.unlink()
    planted.symlink_to(victim)  # a symlink at the name is replaced, not written through
    assert Path(ray_backend._materialise("model.zip", data)).read_bytes() == data
    assert victim.read_bytes() == b"precious" and not planted.is_symlink()
    assert [p.name for p in folder.iterdir()] == [planted.name]  # no temporary left


@pytest.mark.parametrize("how", ["open mode", "symlink", "file"])
def test_a_folder_that_is_not_private_is_refused(tmpdir_root: Path, how: str) -> None:
    folder = _folder(tmpdir_root)
    if how == "open mode":
        folder.mkdir()
        folder.chmod(0o777)
        expected = "mode 0777"
    elif how == "symlink":
        (tmpdir_root / "elsewhere").mkdir(mode=0o700)
        folder.symlink_to(tmpdir_root / "elsewhere")
        expected = "a symlink"
    else:
        folder.write_bytes(b"")
        expected = "not a directory"
    with pytest.raises(ScpsError, match=f"Ray worker cache .* is {expected}, not a folder "
                                        "private to uid"):
        ray_backend._materialise("profile.toml", b"[profile]")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give the folder another owner")
def test_a_folder_owned_by_another_user_is_refused(tmpdir_root: Path) -> None:
    folder = _folder(tmpdir_root)
    folder.mkdir(mode=0o700)
    os.chown(folder, 12345, 12345)
    with pytest.raises(ScpsError, match="owned by uid 12345"):
        ray_backend._materialise("profile.toml", b"[profile]")
