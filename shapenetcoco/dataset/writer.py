"""The one contained writer: how every command other than ``generate`` puts a file or a folder
on disk, held to generate's rules for OUT.

- **Checked first.** A destination is checked before any work (:func:`check_file`,
  :meth:`OutputFolder.check`): its folder exists and is writable (nothing is created above
  what the user named), it is no symbolic link, folder-for-a-file, FIFO or device, and it
  lies neither inside an input nor around one (:func:`check_apart`). A folder must be new,
  empty, or ours: it holds the command's mark (written first, before anything else), or an
  earlier version's layout the command recognises.
- **Staged, then renamed.** A file is written under a temporary name beside it
  (``.<name>.part-<random>``; a folder's files in ``<folder>/.partial/``), created with
  ``O_CREAT | O_EXCL | O_NOFOLLOW``, fsynced, and renamed into place: a reader sees the old
  file or the whole new one. A link already at the final name is replaced itself, never
  written through; a single file named by the user that is a link is refused.
- **Failures in one line.** A full disk is :class:`errors.DiskFull` (exit 3, as generate's
  stopped run); any other failed write is an :class:`OutputError` naming the path (a
  :class:`errors.UserError`: exit 2). Either way the staged file is removed and nothing
  half-written is left under a final name.
- **Only its own is removed**: its staged files, its staging folder, and a folder it created
  in this run when it installed nothing there.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import shutil
import stat
from pathlib import Path

from ..errors import DiskFull, UserError

DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
#: Under this much free space a failed write is taken for a full disk (as generate does).
MIN_FREE_BYTES = 1024 * 1024
#: The staging folder inside an :class:`OutputFolder`.
PARTIAL = ".partial"

_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


class OutputError(UserError):
    """A destination that cannot be used or written (the message names it and says what to do)."""


def describe_mode(mode: int) -> str:
    """``is a file`` / ``is a folder`` / ``is a FIFO (named pipe)`` / ...: what an entry is."""
    if stat.S_ISREG(mode):
        return "is a file"
    if stat.S_ISDIR(mode):
        return "is a folder"
    if stat.S_ISLNK(mode):
        return "is a symbolic link"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device file"
    if stat.S_ISFIFO(mode):
        return "is a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "is a socket"
    return "is not a regular file"


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # absent, or a file where its folder should be
        return None
    except OSError as exc:
        raise OutputError(f"cannot look at {path}: {exc.strerror}") from None


def disk_full(folder: Path, exc: BaseException) -> bool:
    """Whether the failed write ``exc`` (or what it came from) means ``folder``'s disk is full."""
    seen = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in DISK_FULL_ERRNOS:
            return True
        seen = seen.__cause__ or seen.__context__
    if isinstance(exc, OSError):  # a write that failed in other words
        try:
            return shutil.disk_usage(folder).free < MIN_FREE_BYTES
        except OSError:
            return False
    return False


def write_failure(arg: str, target: Path, exc: OSError) -> Exception:
    """The one-line error of a write of ``target`` that failed with ``exc``: :class:`DiskFull`
    or :class:`OutputError`."""
    folder = Path(target).parent
    if disk_full(folder, exc):
        try:
            free = f"{shutil.disk_usage(folder).free / 1e6:.0f} MB free"
        except OSError:
            free = "free space unknown"
        return DiskFull(f"{arg}: the disk holding {folder} is full ({free}) while writing {Path(target).name}; "
                        "nothing half-written was kept: free space and run the same command again")
    return OutputError(f"{arg}: cannot write {target}: {exc.strerror or exc}")


def unwritable(folder: Path) -> str | None:
    """Why files cannot be made in ``folder`` (read-only file system, permission), or None."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "is on a read-only file system"
    except OSError as exc:
        return f"cannot be examined ({exc.strerror})"
    if not os.access(folder, os.W_OK | os.X_OK):
        return "is not writable (permission denied)"
    return None


def check_parent(arg: str, path: Path) -> None:
    """The folder that will hold ``path`` exists, is a folder and is writable: a command makes
    what the user named, never a folder above it."""
    parent = path.parent
    try:
        st = os.stat(parent)
    except FileNotFoundError:
        raise OutputError(f"{arg}: cannot make {path}: the folder {parent} does not exist; create it first "
                          f"(only {path.name} itself is made)") from None
    except OSError as exc:
        raise OutputError(f"{arg}: cannot reach the folder {parent} of {path}: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{arg}: {parent} is not a folder, so {path} cannot be made in it")
    why = unwritable(parent)
    if why:
        raise OutputError(f"{arg}: the folder {parent} {why}; choose another place for {path.name}")


def check_apart(arg: str, dest: Path, inputs) -> None:
    """``dest`` is not an input, does not lie inside one and holds none (``inputs``: ``(label,
    path)`` pairs; None paths skipped): a command never writes among what it reads."""
    target = Path(dest).resolve()
    for label, root in inputs:
        if root is None:
            continue
        root = Path(root).resolve()
        if target == root or target.is_relative_to(root):
            raise OutputError(f"{arg}: {dest} lies inside {label} {root}; write it elsewhere")
        if root.is_relative_to(target):
            raise OutputError(f"{arg}: {dest} holds {label} {root}; write it elsewhere")


def check_file(arg: str, path, inputs=()) -> Path:
    """Check the output file ``path`` of option ``arg`` before any work; returns it absolute.

    A regular file there is replaced (atomically) when the command writes; a link, a folder, a
    FIFO or a device there is refused, as is a missing folder above it (nothing is created).
    """
    path = Path(os.path.abspath(Path(path).expanduser()))
    st = _lstat(path)
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{arg}: {path} is a symbolic link; name the file it points to, or remove the link")
    if st is not None and stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{arg}: {path} is a folder; name a file (in it or elsewhere)")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise OutputError(f"{arg}: {path} {describe_mode(st.st_mode)}; name a regular file")
    check_parent(arg, path)
    check_apart(arg, path, inputs)
    return path


def file_option(ctx, param, value):
    """A click callback for an output-file option: the path checked by :func:`check_file` as the
    command line is read (before the command does any work), or None when not given."""
    if value is None:
        return None
    return check_file(max(param.opts, key=len), value)


def _create(path: Path) -> int:
    """A new file at ``path`` (never an existing one, never through a link); its descriptor."""
    return os.open(path, _CREATE, 0o666)


def _fsync(path: Path) -> None:
    """fsync the staged file ``path``, opened without following a link."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.EINVAL, "the staged file was replaced by something else")
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _discard(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def staged(path, arg: str):
    """Write the file ``path`` (checked by :func:`check_file`) through a staged copy: yields the
    path of a new, empty temporary file beside it for the caller to fill; on leaving, fsyncs
    it and renames it over ``path``. A failure removes it and is raised as one line
    (:func:`write_failure`); an exception of the caller is re-raised after the clean-up."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.part-{secrets.token_hex(4)}")
    try:
        os.close(_create(tmp))
    except OSError as exc:
        raise write_failure(arg, path, exc) from None
    try:
        yield tmp
        _fsync(tmp)
        os.rename(tmp, path)
    except OSError as exc:
        _discard(tmp)
        raise write_failure(arg, path, exc) from None
    except BaseException:
        _discard(tmp)
        raise
    _fsync_folder(path.parent)


def write_bytes(fd: int, data: bytes) -> None:
    """All of ``data`` to the descriptor ``fd``."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def write_file(path, data, arg: str) -> None:
    """``data`` (bytes, or text written as UTF-8) as the file ``path``, staged and renamed."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    with staged(path, arg) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
        try:
            write_bytes(fd, data)
        finally:
            os.close(fd)


class OutputFolder:
    """A folder a command fills with files: new, empty, or ours, staged and renamed into place.

    ``arg`` names the destination in messages (``DEST``), ``mark`` is the hidden file that
    makes the folder ours (written first, with ``mark_text``), ``command`` names the command,
    ``inputs`` are ``(label, path)`` pairs it reads, and ``earlier(path, names)`` says whether a
    folder without the mark holding the entries ``names`` is an earlier version's output (it
    then gets the mark). Use::

        folder.check()                    # before any work: OutputError if it cannot be used
        with folder:                      # makes it (and its mark), clears .partial
            folder.stage(name, data)      # each file, in .partial/
            folder.install(name)          # renamed into place, in the order the caller wants

    Leaving the ``with`` removes ``.partial`` and what is still staged in it; when it ends in
    an exception before anything was installed, a folder that was new or empty is left as it
    was (removed again, or empty).
    """

    def __init__(self, arg: str, path, mark: str, *, command: str, mark_text: str = "", inputs=(),
                 earlier=None):
        self.arg, self.mark, self.command = arg, mark, command
        self.path = Path(os.path.abspath(Path(path).expanduser()))
        self.mark_text = mark_text or f"made by {command}: its files here are replaced when it runs again\n"
        self.inputs, self.earlier = list(inputs), earlier
        self.state: str | None = None  # "new", "empty" or "ours", once checked
        self._staged: set[str] = set()
        self._created = self._installed = False

    @property
    def partial(self) -> Path:
        return self.path / PARTIAL

    def check(self) -> str:
        """Whether the folder can be written, before any work: ``"new"``, ``"empty"`` or ``"ours"``;
        :class:`OutputError` (one line: what is wrong, what to do) otherwise."""
        st = _lstat(self.path)
        if st is None:
            check_parent(self.arg, self.path)
            self.state = "new"
        elif stat.S_ISLNK(st.st_mode):
            raise OutputError(f"{self.arg}: {self.path} is a symbolic link; name the folder it points to, "
                              "or remove the link")
        elif not stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{self.arg}: {self.path} {describe_mode(st.st_mode)}, not a folder; "
                              "name a new or empty folder")
        else:
            self.state = self._existing()
            why = unwritable(self.path)
            if why:
                raise OutputError(f"{self.arg}: {self.path} {why}; choose another folder")
        check_apart(self.arg, self.path, self.inputs)
        return self.state

    def _existing(self) -> str:
        """``"empty"`` or ``"ours"`` for the existing folder; OutputError for anyone else's."""
        try:
            names = sorted(os.listdir(self.path))
        except OSError as exc:
            raise OutputError(f"{self.arg}: cannot list {self.path}: {exc.strerror}") from None
        if not names:
            return "empty"
        mark = _lstat(self.path / self.mark)
        ours = mark is not None and stat.S_ISREG(mark.st_mode)
        if not ours and not (self.earlier is not None and self.earlier(self.path, names)):
            shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
            raise OutputError(f"{self.arg}: {self.path} is not empty and was not made by {self.command} "
                              f"(found: {shown}); name a new or empty folder")
        self._check_partial()
        return "ours"

    def _check_partial(self) -> None:
        """A ``.partial`` left by a killed run holds only files: this writer's to clear."""
        st = _lstat(self.partial)
        if st is None:
            return
        if not stat.S_ISDIR(st.st_mode) or stat.S_ISLNK(st.st_mode):
            raise OutputError(f"{self.arg}: {self.partial} {describe_mode(st.st_mode)}, not the staging folder "
                              f"{self.command} makes; move it away and run the same command again")
        for entry in os.scandir(self.partial):
            if entry.is_dir(follow_symlinks=False):
                raise OutputError(f"{self.arg}: {self.partial} holds a folder ({entry.name}) that {self.command} "
                                  "did not stage; move it away and run the same command again")

    def __enter__(self) -> "OutputFolder":
        if self.state is None:
            self.check()
        try:
            if self.state == "new":
                os.mkdir(self.path)
                self._created = True
            if _lstat(self.path / self.mark) is None:
                write_file(self.path / self.mark, self.mark_text, self.arg)
            self._clear_partial()
            os.mkdir(self.partial)
        except OSError as exc:
            self._abandon()
            raise write_failure(self.arg, self.partial, exc) from None
        except BaseException:
            self._abandon()
            raise
        return self

    def stage(self, name: str, data: bytes) -> None:
        """Write ``data`` as ``.partial/<name>`` (a new file, fsynced); a failure is one line."""
        if name in (self.mark, PARTIAL) or "/" in name or name in ("", ".", ".."):
            raise ValueError(f"not a file name this writer stages: {name!r}")
        tmp = self.partial / name
        try:
            fd = _create(tmp)
            self._staged.add(name)
            try:
                write_bytes(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            raise write_failure(self.arg, self.path / name, exc) from None

    @contextlib.contextmanager
    def stream(self, name: str):
        """Write ``.partial/<name>`` as it is made: yields a new binary file (never an existing one,
        never through a link) to write into; on leaving it is flushed, fsynced and closed. A
        failed write is one line (:func:`write_failure`)."""
        if name in (self.mark, PARTIAL) or "/" in name or name in ("", ".", ".."):
            raise ValueError(f"not a file name this writer stages: {name!r}")
        tmp = self.partial / name
        try:
            fd = _create(tmp)
        except OSError as exc:
            raise write_failure(self.arg, self.path / name, exc) from None
        self._staged.add(name)
        f = os.fdopen(fd, "wb")
        try:
            yield f
            f.flush()
            os.fsync(f.fileno())
        except OSError as exc:
            raise write_failure(self.arg, self.path / name, exc) from None
        finally:
            with contextlib.suppress(OSError):
                f.close()

    def staged_path(self, name: str) -> Path:
        """Where the staged ``name`` lies until it is installed."""
        return self.partial / name

    def install_at(self, name: str, rel: str) -> None:
        """Rename the staged ``name`` to ``<folder>/<rel>`` (a relative POSIX path), making the
        folders on the way; a link or a file where a folder must be is refused, never followed."""
        parts = rel.split("/")
        if any(p in ("", ".", "..") for p in parts) or "\x00" in rel or parts[0] in (self.mark, PARTIAL):
            raise ValueError(f"not a path this writer installs: {rel!r}")
        folder = self.path
        for part in parts[:-1]:
            folder = folder / part
            st = _lstat(folder)
            if st is None:
                try:
                    os.mkdir(folder)
                except OSError as exc:
                    raise write_failure(self.arg, folder, exc) from None
            elif not stat.S_ISDIR(st.st_mode):
                raise OutputError(f"{self.arg}: {folder} {describe_mode(st.st_mode)} where {self.command} "
                                  "makes a folder; move it away and run the same command again")
        self._rename(name, folder / parts[-1])

    def install(self, name: str) -> None:
        """Rename the staged ``name`` into the folder, replacing a file (or a link itself) there."""
        self._rename(name, self.path / name)

    def _rename(self, name: str, target: Path) -> None:
        st = _lstat(target)
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{self.arg}: {target} is a folder where {self.command} writes a file; "
                              "move it away and run the same command again")
        try:
            os.rename(self.partial / name, target)
        except OSError as exc:
            raise write_failure(self.arg, target, exc) from None
        self._staged.discard(name)
        self._installed = True

    def discard(self, name: str) -> None:
        """Remove the installed file ``name`` (a record about to be rewritten; a relative POSIX
        path), never what a link points to; nothing when it is absent."""
        if any(p in ("", ".", "..") for p in name.split("/")):
            raise ValueError(f"not a path this writer removes: {name!r}")
        target = self.path / name
        st = _lstat(target)
        if st is None:
            return
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{self.arg}: {target} is a folder where {self.command} writes a file; "
                              "move it away and run the same command again")
        try:
            os.unlink(target)
        except OSError as exc:
            raise write_failure(self.arg, target, exc) from None

    def _clear_partial(self) -> None:
        """Empty and remove ``.partial`` (checked by :meth:`_check_partial`: files only)."""
        if _lstat(self.partial) is None:
            return
        for entry in os.scandir(self.partial):
            if not entry.is_dir(follow_symlinks=False):
                os.unlink(entry.path)
        os.rmdir(self.partial)

    def _abandon(self) -> None:
        """After a failure: what is staged goes; a folder that was new or empty and got nothing
        installed loses its mark again, and the folder too when this run made it."""
        with contextlib.suppress(OSError):
            for name in list(self._staged):
                _discard(self.partial / name)
            self._staged.clear()
            if _lstat(self.partial) is not None:
                os.rmdir(self.partial)
            if self.state in ("new", "empty") and not self._installed:
                _discard(self.path / self.mark)
                if self._created:
                    os.rmdir(self.path)

    def __exit__(self, kind, exc, tb) -> None:
        if kind is not None:
            self._abandon()
            return
        try:
            self._clear_partial()
        except OSError as error:
            raise write_failure(self.arg, self.partial, error) from None
        _fsync_folder(self.path)
