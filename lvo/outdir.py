"""Output folders written as a set: never mixed with an older output, never left half-written.

Two pieces, for every command that writes a folder (``lvo-synth OUT``, ``lvo-train --out``, and
``lvo-run --out`` in the same way):

* :func:`check_output_folder` (before any work): refuses a target that is a file, lies below a
  file, cannot be created, or is a non-empty folder while ``overwrite`` is off, with an
  :class:`lvo.errors.InputError` naming the folder (the CLIs turn it into one line and exit 2).
  Since ``overwrite`` removes the old folder, it replaces only what the command recognises as
  its own output (``own_names``: the top-level names it writes) and never the folder holding
  the current directory: a mistyped ``--out ~`` is refused, not deleted.
* :class:`StagedFolder`: the output is written into a hidden staging folder beside the target,
  ``.<name>.partial-<pid>-<random>`` (same file system, so moving it into place is a rename),
  and :meth:`StagedFolder.publish` moves it into place once it is complete.  Used as a context
  manager it publishes on a clean exit and removes the staging folder on any exception
  (Ctrl-C included)::

      OWN = ("report.txt", "trajectories")                     # what the command writes
      check_output_folder(out, overwrite, own_names=OWN)       # early, before the expensive part
      with StagedFolder(out, overwrite, own_names=OWN) as tmp: # tmp: the staging folder
          write everything under tmp
      # here ``out`` is the complete new folder; after an exception it is untouched

  With ``overwrite`` an existing folder is replaced by exchanging the two folders in one
  ``renameat2(RENAME_EXCHANGE)`` call (Linux), so at every moment ``out`` is either the complete
  old folder or the complete new one; where the exchange is not available, two renames leave
  ``out`` absent for the instant between them, never mixed.  The old folder is then removed.

A process killed with SIGKILL while writing leaves only its hidden staging folder (or, after an
exchange, the old folder under that name); the next :class:`StagedFolder` for the same target
removes those whose process is gone (:func:`remove_stale_staging`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Collection
from pathlib import Path

from .errors import InputError

logger = logging.getLogger(__name__)

_STAGING_RE = re.compile(r"^\.(?P<name>.+)\.(?:partial|old)-(?P<pid>\d+)-[^/]+$")
_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _entries(folder: Path, limit: int = 3) -> list[str]:
    names = []
    for entry in folder.iterdir():
        names.append(entry.name)
        if len(names) >= limit:
            break
    return names


def folder_is_empty(folder: str | Path) -> bool:
    """True when ``folder`` is absent or an empty folder."""
    folder = Path(folder)
    return not folder.exists() or (folder.is_dir() and not _entries(folder, 1))


def foreign_entries(folder: str | Path, own_names: Collection[str]) -> list[str]:
    """Top-level entries of ``folder`` that are not in ``own_names`` (hidden ``.*.tmp`` files of
    interrupted atomic writes count as own)."""
    return sorted(
        e.name
        for e in Path(folder).iterdir()
        if e.name not in own_names and not (e.name.startswith(".") and e.name.endswith(".tmp"))
    )


def check_output_folder(
    out: str | Path, overwrite: bool = False, flag: str = "--overwrite", own_names: Collection[str] | None = None
) -> bool:
    """Refuse an output folder that cannot or must not be written; returns True when it holds
    something (and ``overwrite`` allows replacing it).

    Refused (InputError naming the folder): a path that exists and is not a folder; a path
    below a file or in a folder without write permission; a non-empty folder unless
    ``overwrite`` (the message names ``flag``, the option that allows it); with ``overwrite``, a
    folder holding the current directory, or holding entries outside ``own_names`` (when given).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("output exists and is not a folder", out)
    if out.is_dir():
        if not os.access(out.parent if out.parent != out else out, os.W_OK | os.X_OK):
            raise InputError(f"no write permission in the folder holding the output ({out.parent})", out)
        names = _entries(out)
        if names and not overwrite:
            shown = ", ".join(names) + (", ..." if len(names) == 3 else "")
            raise InputError(
                f"output folder is not empty (holds {shown}); pass {flag} to replace it, or choose another folder", out
            )
        if names:
            here, target = Path.cwd().resolve(), out.resolve()
            if here == target or target in here.parents:
                raise InputError(f"{flag} would replace the folder holding the current directory", out)
            foreign = foreign_entries(out, own_names) if own_names is not None else []
            if foreign:
                shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
                raise InputError(
                    f"{flag} replaces only an earlier output of this command, and this folder also "
                    f"holds {shown}; remove those yourself or choose another folder",
                    out,
                )
        return bool(names)
    ancestor = out.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"output folder cannot be created: {ancestor} is a file, not a folder", out)
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"output folder cannot be created: no write permission in {ancestor}", out)
    return False


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_staging(target: str | Path) -> list[Path]:
    """Remove staging folders beside ``target`` left by processes that no longer run; returns them."""
    target = Path(os.path.abspath(target))
    removed: list[Path] = []
    if not target.parent.is_dir():
        return removed
    for entry in target.parent.iterdir():
        m = _STAGING_RE.match(entry.name)
        if not m or m.group("name") != target.name or not entry.is_dir():
            continue
        if _pid_alive(int(m.group("pid"))):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
        logger.info("removed %s, left by a process that was killed while writing %s", entry, target)
    return removed


def staging_folders(target: str | Path) -> list[Path]:
    """The staging folders beside ``target`` (of any process, alive or not)."""
    target = Path(os.path.abspath(target))
    if not target.parent.is_dir():
        return []
    return sorted(
        e for e in target.parent.iterdir() if (m := _STAGING_RE.match(e.name)) and m.group("name") == target.name
    )


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class StagedFolder:
    """A folder written in a hidden staging folder beside ``target`` and moved into place whole.

    ``path`` is where to write: the staging folder until :meth:`publish`, ``target`` after it.
    Creating one checks the target (:func:`check_output_folder`, with ``flag`` and
    ``own_names``), removes stale staging folders of killed processes, and creates the staging
    folder (an OSError there -> InputError).
    """

    def __init__(
        self,
        target: str | Path,
        overwrite: bool = False,
        flag: str = "--overwrite",
        own_names: Collection[str] | None = None,
    ):
        self.target = Path(os.path.abspath(target))
        self.overwrite = overwrite
        self.flag = flag
        self.published = False
        check_output_folder(self.target, overwrite, flag, own_names)
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            remove_stale_staging(self.target)
            self.staging = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.partial-{os.getpid()}-", dir=parent))
            os.chmod(self.staging, 0o777 & ~_umask())
        except OSError as exc:
            raise InputError(f"output folder cannot be created ({exc.strerror or exc})", self.target) from None

    @property
    def path(self) -> Path:
        return self.target if self.published else self.staging

    def publish(self) -> Path:
        """Move the staging folder into place (replacing an existing folder only with
        ``overwrite``); returns the target.  Idempotent."""
        if self.published:
            return self.target
        target = self.target
        if target.is_dir() and not folder_is_empty(target):
            if not self.overwrite:
                raise InputError(
                    f"output folder was filled by another process while this one was writing; "
                    f"the new output is left in {self.staging}",
                    target,
                )
            if _exchange(self.staging, target):
                old = self.staging  # now holds the old folder
            else:
                old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-{os.getpid()}-", dir=target.parent))
                os.replace(target, old)  # onto the empty folder just made
                os.rename(self.staging, target)
            self.published = True
            _fsync_dir(target.parent)
            shutil.rmtree(old, ignore_errors=True)
        else:
            try:
                os.rename(self.staging, target)  # replaces an empty folder
            except OSError as exc:
                if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
                    raise InputError(
                        "output folder was filled by another process while this one was "
                        f"writing; the new output is left in {self.staging}",
                        target,
                    ) from None
                raise
            self.published = True
            _fsync_dir(target.parent)
        return target

    def discard(self) -> None:
        """Remove the staging folder (nothing happens to the target)."""
        if not self.published:
            shutil.rmtree(self.staging, ignore_errors=True)

    def __enter__(self) -> Path:
        return self.staging

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.publish()
        else:
            self.discard()
