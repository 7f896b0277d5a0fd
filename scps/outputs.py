"""Writing output files safely: atomically, never over an input, claimed exclusively.

Every file a ``scps`` command writes goes through this module (standard library only):

* :func:`atomic_output` / :func:`write_text` / :func:`write_bytes`: the data goes to a hidden
  temporary file next to the target, is flushed to disk, and is renamed over the target only
  when complete. An error, a full disk or an interrupt (SIGINT, and SIGTERM through the
  ``scps`` command) removes the temporary file and leaves any previous file untouched.
* :func:`refuse_inputs`: an output that is the same file as an input (also through symlinks or
  hard links) is refused before anything is written; so is replacing an existing SCPS/MCAP log
  with anything else (:func:`atomic_output`).
* :func:`claim_exclusive`: open a work file (a log's ``.partial``) under an exclusive lock, so a
  second writer of the same output fails at once instead of interleaving with the first.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from scps.errors import ScpsError

#: the first bytes of every MCAP file
MCAP_MAGIC = b"\x89MCAP0\r\n"


#: the longest file name (bytes) the filesystem takes where it cannot say (POSIX NAME_MAX)
NAME_MAX = 255
#: the bytes a temporary name of :func:`atomic_output` adds to the name it is for: ``.`` +
#: ``.`` + 8 random characters + ``.tmp`` (then the name's suffix)
_TEMPORARY_EXTRA = 1 + 1 + 8 + len(".tmp")


def name_max(directory: Path) -> int:
    """The longest file name (in bytes) ``directory`` takes."""
    try:
        return int(os.pathconf(directory, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return NAME_MAX


def check_name_fits(path: Path) -> None:
    """Raise ScpsError unless ``path``'s file name fits its filesystem (before any work).

    Raises:
        ScpsError: "file name too long (N bytes, at most M)".
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    limit = name_max(parent) if parent.is_dir() else NAME_MAX
    size = len(os.fsencode(path.name))
    if size > limit:
        raise ScpsError(f"{path}: file name too long ({size} bytes, at most {limit})")


def check_writable(path: Path) -> None:
    """Raise ScpsError unless ``path`` could be created as a file, or written through (a
    character device such as ``/dev/null``, a FIFO).

    Raises:
        ScpsError: ``path`` is a directory, a block device, a socket, a dangling symlink or a
            symlink loop; its directory does not exist; its name is too long.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ScpsError(f"{path}: directory {parent} does not exist")
    check_name_fits(path)
    if path.is_dir():
        raise ScpsError(f"{path}: is a directory, expected a file name")
    kind = output_kind(path)
    if kind in ("block device", "socket"):
        raise ScpsError(f"{path}: is a {kind}; refusing to write to it")


def output_kind(path: Path) -> str:
    """What is at an output's name: ``missing``, ``file`` (a regular file, also through
    symlinks), ``device`` (a character device), ``fifo``, ``block device``, ``socket``.

    Raises:
        ScpsError: ``path`` is a dangling symlink or a symlink loop.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        if os.path.islink(path):
            raise ScpsError(f"{path}: is a dangling symlink (to {os.readlink(path)}); "
                            "refusing to write through it") from None
        return "missing"
    except OSError as err:
        raise ScpsError(f"{path}: cannot be written: {err.strerror}") from None
    for test, kind in ((stat.S_ISREG, "file"), (stat.S_ISCHR, "device"), (stat.S_ISFIFO, "fifo"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return kind
    return "directory"


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (same inode when both exist, else the same
    resolved path: symlinks followed)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def refuse_inputs(outputs: Iterable[Path | None], inputs: Iterable[Path | None]) -> None:
    """Refuse any output that is an input, or that another output already names.

    Args:
        outputs: the files a command will write (None entries are ignored).
        inputs: the files it reads (None entries are ignored).

    Raises:
        ScpsError: "output X is the input Y" / "outputs X and Y are the same file".
    """
    ins = [Path(p) for p in inputs if p is not None]
    seen: list[Path] = []
    for out in (Path(p) for p in outputs if p is not None):
        for source in ins:
            if same_file(out, source):
                raise ScpsError(f"output {out} is the input {source}; refusing to overwrite it")
        for other in seen:
            if same_file(out, other):
                raise ScpsError(f"outputs {other} and {out} are the same file")
        seen.append(out)


def is_mcap(path: Path) -> bool:
    """Whether ``path`` is an existing regular file starting with the MCAP magic (a FIFO or a
    device is never opened: reading one could block or never end)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        return os.read(fd, len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False
    finally:
        os.close(fd)


def check_output(path: Path, inputs: Iterable[Path | None] = ()) -> None:
    """Everything :func:`atomic_output` checks before writing, to fail before any work.

    Raises:
        ScpsError: the directory does not exist, ``path`` is a directory or one of ``inputs``,
            or ``path`` is an existing MCAP log.
    """
    path = Path(path)
    check_writable(path)
    refuse_inputs([path], inputs)
    if is_mcap(path):
        raise ScpsError(f"{path} is an existing MCAP log; refusing to overwrite it")


@contextmanager
def atomic_output(path: Path, *, inputs: Iterable[Path | None] = (),
                  follow: bool = True) -> Iterator[Path]:
    """Yield a temporary name next to ``path``; rename it to ``path`` when the block succeeds.

    The temporary file is hidden (``.<name>.<random>.tmp<suffix>``, keeping the suffix for
    writers that pick the format from it; a name too long for that is shortened) and unique
    (created with ``O_EXCL``), so concurrent writers never share it and no file planted at a
    guessed name is written through. On success it is flushed to disk (fsync) and renamed over
    ``path``; on an exception, an interrupt or a full disk it is deleted and ``path`` is left as
    it was.

    What is at ``path`` decides how it is replaced (docs/guarantees.md):

    * nothing: the new file gets the mode ``open(path, "w")`` would give it;
    * a regular file: it is replaced, keeping its permission bits (a 0600 file stays 0600);
    * a symlink to a regular file: with ``follow`` (an output the user names) the link is
      followed, its target replaced (as above) and the link kept; without (a file a command
      names itself: checkpoints, a dataset's files, training outputs) the link itself is
      replaced and its target never written;
    * a character device (``/dev/null``) or a FIFO: it is never replaced; the complete output
      is written through to it (a FIFO nobody reads is refused with one line, not waited on).
      The temporary file is then made in the system's temporary folder.

    Args:
        path: the final file name.
        inputs: files the command reads; ``path`` must be none of them.
        follow: follow a symlink at ``path`` (else replace the link; devices and FIFOs are
            then refused too).

    Raises:
        ScpsError: the directory does not exist, ``path`` is a directory, a block device, a
            socket, a dangling symlink or an input, or an existing MCAP log (a log is replaced
            only by its own writer); a FIFO without a reader.
    """
    path = Path(path)
    if not follow and path.is_symlink():
        kind = "link"
    else:
        check_output(path, inputs)
        kind = output_kind(path)
        if not follow and kind in ("device", "fifo"):
            raise ScpsError(f"{path}: is a {kind}, not a file; refusing to write to it")
    through = kind in ("device", "fifo")
    target = Path(os.path.realpath(path)) if kind == "file" and path.is_symlink() else path
    folder = Path(tempfile.gettempdir()) if through else (
        target.parent if str(target.parent) else Path("."))
    prefix, suffix = temporary_affixes(target.name, name_max(folder))
    handle, name = tempfile.mkstemp(dir=folder, prefix=prefix, suffix=suffix)
    os.close(handle)
    temporary = Path(name)
    try:
        yield temporary
        if through:
            _write_through(temporary, path, kind)
            temporary.unlink()
        else:
            _fsync(temporary)
            _take_mode(temporary, target)
            os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def temporary_affixes(name: str, limit: int) -> tuple[str, str]:
    """(prefix, suffix) of a hidden temporary name for ``name`` (``.<name>.`` and
    ``.tmp<suffix>``, the name shortened) such that prefix + 8 random characters + suffix fit
    ``limit`` bytes."""
    suffix = f".tmp{Path(name).suffix}"
    if len(os.fsencode(suffix)) > 16:  # an extension that long is no format: drop it
        suffix = ".tmp"
    room = limit - _TEMPORARY_EXTRA + len(".tmp") - len(os.fsencode(suffix))
    stem = name
    while len(os.fsencode(stem)) > room:
        stem = stem[:-1]
    return f".{stem}.", suffix


def _take_mode(temporary: Path, target: Path) -> None:
    """Give the temporary the permission bits (and, for root, the owner) of the file it
    replaces, or those of a plainly created file."""
    try:
        old = os.stat(target)
    except FileNotFoundError:
        os.chmod(temporary, new_file_mode())
        return
    os.chmod(temporary, stat.S_IMODE(old.st_mode))
    if os.geteuid() == 0 and (old.st_uid, old.st_gid) != (0, 0):
        os.chown(temporary, old.st_uid, old.st_gid)


def _write_through(temporary: Path, path: Path, kind: str) -> None:
    """Copy the complete output into the device or FIFO at ``path`` (never replacing it)."""
    flags = os.O_WRONLY | (os.O_NONBLOCK if kind == "fifo" else 0)
    try:
        fd = os.open(path, flags)
    except OSError as err:
        if err.errno == errno.ENXIO:
            raise ScpsError(f"{path}: is a FIFO that no process reads; start the reader "
                            "first") from None
        raise ScpsError(f"{path}: cannot be written: {err.strerror}") from None
    try:
        os.set_blocking(fd, True)
        with open(temporary, "rb") as source:
            while block := source.read(1 << 20):
                view = memoryview(block)
                while view:
                    view = view[os.write(fd, view):]
    except OSError as err:
        raise ScpsError(f"{path}: cannot be written: {err.strerror}") from None
    finally:
        os.close(fd)


@contextmanager
def atomic_directory(directory: Path, *, allowed: Iterable[str]) -> Iterator[Path]:
    """Yield a new hidden folder beside ``directory``; switch it in for ``directory`` when the
    block succeeds, as one set.

    The new set is built beside the old one (``.<name>.<random>.tmp``, every file flushed to
    disk) and switched in with one ``renameat2(RENAME_EXCHANGE)`` (Linux; elsewhere two renames,
    between which the old set is only under its hidden name), after which the old set is
    deleted. A kill, an error or a full disk at any moment leaves either the whole old set or
    the whole new one at ``directory`` (plus, after a kill, a hidden folder). A symlink at
    ``directory`` is followed.

    Args:
        directory: the set's folder.
        allowed: the only file names an existing ``directory`` may hold (the set's files): it
            is replaced whole, so anything else in it is refused rather than deleted.

    Raises:
        ScpsError: ``directory`` is a file, or holds files other than ``allowed`` (hidden
            temporary names excepted).
    """
    directory = Path(os.path.realpath(directory)) if Path(directory).is_symlink() else Path(directory)
    names = set(allowed)
    if directory.exists():
        if not directory.is_dir():
            raise ScpsError(f"{directory}: is a file, expected a directory")
        foreign = sorted(p.name for p in directory.iterdir()
                         if p.name not in names and not is_temporary(p.name))
        if foreign:
            raise ScpsError(f"{directory} holds other files than the ones it is written with "
                            f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); "
                            "it is replaced as a whole: write it to a directory of its own")
    parent = directory.parent if str(directory.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = temporary_affixes(directory.name, name_max(parent))
    staging = Path(tempfile.mkdtemp(dir=parent, prefix=prefix, suffix=".tmp"))
    try:
        yield staging
        for child in staging.iterdir():
            _fsync(child)
        os.chmod(staging, 0o777 & ~_umask())
        _fsync(staging)
        if directory.exists():
            _exchange(staging, directory)
        else:
            os.rename(staging, directory)
        _fsync(parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    shutil.rmtree(staging, ignore_errors=True)  # the old set, now under the hidden name


def _exchange(new: Path, old: Path) -> None:
    """Swap two directories' names in one step (``renameat2(RENAME_EXCHANGE)``); where the
    system lacks it, two renames."""
    import ctypes

    rename_exchange, at_fdcwd = 2, -100
    libc = ctypes.CDLL(None, use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is not None:
        if renameat2(at_fdcwd, os.fsencode(new), at_fdcwd, os.fsencode(old), rename_exchange) == 0:
            return
        if ctypes.get_errno() not in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()), str(old))
    aside = Path(tempfile.mkdtemp(dir=old.parent, prefix=f".{old.name[:200]}.", suffix=".tmp"))
    os.rmdir(aside)
    os.rename(old, aside)
    os.rename(new, old)
    os.rename(aside, new)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the names :func:`atomic_output` gives its temporary files
_TEMPORARY = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[^.]*)?$")


def is_temporary(name: str) -> bool:
    """Whether a file name is one of :func:`atomic_output`'s temporary names (left behind only
    by a process killed with SIGKILL)."""
    return _TEMPORARY.match(name) is not None


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: 0o666 less the umask (``mkstemp`` makes
    its files 0o600, which would leave every output unreadable to the group and others)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text(path: Path, text: str, *, inputs: Iterable[Path | None] = (),
               follow: bool = True) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_output`)."""
    with atomic_output(path, inputs=inputs, follow=follow) as temporary:
        temporary.write_text(text, encoding="utf-8")


def write_bytes(path: Path, data: bytes, *, inputs: Iterable[Path | None] = (),
                follow: bool = True) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_output`)."""
    with atomic_output(path, inputs=inputs, follow=follow) as temporary:
        temporary.write_bytes(data)


def claim_exclusive(path: Path) -> BinaryIO:
    """Open ``path`` for reading and writing (created if missing, contents kept) under an
    exclusive advisory lock.

    The lock lives as long as the returned file is open (and dies with the process, so a killed
    writer's file can be claimed again). The lock is taken on the file that is at ``path`` when
    it is acquired: a file renamed away meanwhile (a finished writer) is let go and ``path``
    opened again.

    The file is opened with ``O_NOFOLLOW``: a symlink planted at a work file's fixed name
    (``x.mcap.partial``, a lock file) is refused, never written through; so is anything that
    is not a regular file.

    Raises:
        ScpsError: another process holds the lock (is writing the same output); ``path`` is a
            symlink or not a regular file.
    """
    import fcntl

    path = Path(path)
    while True:
        fd = open_work_file(path, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ScpsError(f"{path} is being written by another process; wait for it to "
                            "finish or choose another output") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return os.fdopen(fd, "r+b")
        os.close(fd)


def check_unclaimed(path: Path) -> None:
    """Raise ScpsError if another process holds :func:`claim_exclusive`'s lock on ``path``
    (checked and let go at once; a missing file is unclaimed)."""
    import fcntl

    try:
        fd = open_work_file(path, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise ScpsError(f"{path} is being written by another process; wait for it to "
                        "finish or choose another output") from None
    finally:
        os.close(fd)


def open_work_file(path: Path, flags: int) -> int:
    """``os.open`` of a work file at a fixed name: never through a symlink, never blocking on a
    FIFO, and only a regular file.

    Raises:
        FileNotFoundError: no file (and ``O_CREAT`` not given).
        ScpsError: ``path`` is a symlink or not a regular file, or cannot be opened.
    """
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except FileNotFoundError:
        raise
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise ScpsError(f"{path} is a symlink; a work file is never written through one "
                            "(remove it)") from None
        raise ScpsError(f"{path}: cannot be opened: {err.strerror}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ScpsError(f"{path} is not a regular file; a work file is never written through "
                        "one (remove it)")
    os.set_blocking(fd, True)
    return fd
