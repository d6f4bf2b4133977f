"""Output folders that never lose a user's file (issue 18).

Every command that writes a folder (``calibrate``, ``evaluate --out``,
``convert-weights``) goes through :class:`OutputFolder`:

* **Checked before any work.** An existing file (or anything that is not a folder) at
  the output path is an error. An existing folder must be empty, or hold only the names
  this command writes (``produces``) *and* the user must have passed ``--overwrite``;
  a folder holding anything else is refused even with ``--overwrite``, naming what is
  there, because replacing it would delete files that jpanocal did not write.
* **Locked.** A work folder ``.NAME.jpanocal/`` beside the output holds a lock file
  (``flock``, released by the kernel when the process dies, even on SIGKILL): a second
  run on the same output fails at once, naming the process that holds it.
* **Published as a whole.** Results are written into ``.NAME.jpanocal/tmp-ID/`` and
  renamed into place at the end: the previous output folder, if any, is first renamed to
  ``.NAME.jpanocal/old-ID/`` and deleted only after the new one is in place. A run killed
  at any moment leaves the old outputs or the new ones, never a mix; the next run on the
  same output (under the lock) finishes or undoes a swap that was cut short and deletes
  stale temporaries, all of them under names that only this module writes.
* ``.NAME.jpanocal/resume/`` holds what ``calibrate --resume`` needs (the pipeline
  writes it); the work folder is removed when nothing is left in it but the lock.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Collection
from pathlib import Path

__all__ = ["OutputFolder", "check_target"]


def _describe(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def check_target(
    out: Path, *, produces: Collection[str], overwrite: bool, flag: str = "--out"
) -> None:
    """Raise ``ValueError`` (one line, naming ``flag``) unless ``out`` may be written:
    absent, an empty folder, or (with ``overwrite``) a folder holding only ``produces``."""
    out = Path(out)
    _check_kind(out, flag)
    if out.exists():
        entries = sorted(p.name for p in out.iterdir())
        if entries and not overwrite:
            raise ValueError(
                f"{flag} {out} exists and is not empty ({_describe(entries)}); pass "
                "--overwrite to replace jpanocal's outputs there, or choose another folder"
            )
        foreign = [e for e in entries if e not in produces]
        if foreign:
            raise ValueError(
                f"{flag} {out} holds {_describe(foreign)}, which jpanocal did not write; "
                "--overwrite replaces only jpanocal's own outputs: move them or choose "
                "another folder"
            )


def _check_kind(out: Path, flag: str) -> None:
    if (out.exists() or out.is_symlink()) and not out.is_dir():
        raise ValueError(
            f"{flag} {out} is an existing file, not a folder; choose a folder to write to"
        )
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{flag} {out}: {parent} is a file, not a folder")
            break


class OutputFolder:
    """``with OutputFolder(out, produces=...) as f``: lock, recover, ``check``, ``staging``,
    ``publish``. See the module docstring for the guarantees.

    ``produces`` is the set of top-level names the command writes; ``flag`` names the
    output in error messages.
    """

    def __init__(self, out: Path, *, produces: Collection[str], flag: str = "--out"):
        self.out = Path(out)
        self.produces = frozenset(produces)
        self.flag = flag
        self.work = self.out.absolute().parent / f".{self.out.name}.jpanocal"
        self._fd: int | None = None
        self._staged: list[Path] = []

    # -- the lock -------------------------------------------------------------------

    def __enter__(self) -> OutputFolder:
        if not self.out.name or self.out.name in (".", ".."):
            raise ValueError(f"{self.flag} {self.out}: expected a folder name")
        # A file at the output path (or above it) is refused before anything is created
        # beside it; the folder's content is checked under the lock (check()).
        _check_kind(self.out, self.flag)
        try:
            self._lock()
            self._recover()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            for path in self._staged:
                _remove(path)
        finally:
            self._release()

    def _lock(self) -> None:
        lock = self.work / "lock"
        while True:
            try:
                self.work.mkdir(parents=True, exist_ok=True)
                fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise ValueError(
                    f"{self.flag} {self.out}: cannot create {self.work}: {err.strerror}"
                ) from None
            if not _try_lock(fd):
                holder = _read_pid(fd)
                os.close(fd)
                who = f" (pid {holder})" if holder else ""
                raise ValueError(
                    f"another jpanocal run{who} is writing to {self.out}; wait for it to "
                    "finish or choose another output folder"
                )
            # The holder before us may have removed the lock file just before we got it.
            try:
                same = os.fstat(fd).st_ino == os.stat(lock).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def _release(self) -> None:
        if self._fd is None:
            return
        try:
            leftovers = [p for p in self.work.iterdir() if p.name != "lock"]
            if not leftovers:  # still holding the lock: nobody else is in here
                os.unlink(self.work / "lock")
                os.rmdir(self.work)
        except OSError:
            pass  # a second run got in between; its lock file stays
        finally:
            os.close(self._fd)
            self._fd = None

    # -- recovery of a run killed mid-way --------------------------------------------

    def _recover(self) -> None:
        """Finish or undo a swap that a killed run cut short; delete stale temporaries."""
        olds = sorted(self.work.glob("old-*"))
        if olds and not self.out.exists():
            # Killed between the two renames of publish(): the staged folder of the same
            # id is complete (publish starts only after it is written), so finish the swap.
            for old in olds:
                staged = self.work / f"tmp-{old.name[4:]}"
                if staged.is_dir():
                    os.rename(staged, self.out)
                    break
            else:
                os.rename(olds[-1], self.out)  # no new outputs: the old ones come back
        for stale in [*self.work.glob("old-*"), *self.work.glob("tmp-*")]:
            _remove(stale)

    # -- writing ----------------------------------------------------------------------

    @property
    def resume_dir(self) -> Path:
        """Where ``calibrate`` keeps the saved state of a run in progress."""
        return self.work / "resume"

    def check(self, *, overwrite: bool) -> None:
        """:func:`check_target` under the lock."""
        check_target(self.out, produces=self.produces, overwrite=overwrite, flag=self.flag)

    def staging(self) -> Path:
        """A fresh path (not yet created) to write the outputs into; removed on exit
        unless published."""
        path = self.work / f"tmp-{uuid.uuid4().hex[:12]}"
        self._staged.append(path)
        return path

    def publish(self, staged: Path) -> Path:
        """Move ``staged`` into place as a whole, replacing the previous outputs."""
        staged = Path(staged)
        ident = staged.name[4:]
        old = self.work / f"old-{ident}"
        if self.out.exists():
            # Checked again: files added by someone else since the start are never
            # deleted. The new outputs then stay in the work folder, under a name that
            # recovery leaves alone.
            foreign = sorted(p.name for p in self.out.iterdir() if p.name not in self.produces)
            if foreign:
                keep = self.work / f"result-{ident}"
                os.rename(staged, keep)
                raise ValueError(
                    f"{self.flag} {self.out} gained {_describe(foreign)} during the run, which "
                    f"jpanocal did not write; nothing was replaced, the new outputs are in {keep}"
                )
            os.rename(self.out, old)
        os.rename(staged, self.out)
        _remove(old)
        return self.out


def _remove(path: Path) -> None:
    """Delete one of this module's own temporaries (a link is unlinked, never followed)."""
    try:
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.exists():
            shutil.rmtree(path, ignore_errors=True)
    except OSError:
        pass


def _try_lock(fd: int) -> bool:
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock (the rest of the guarantees hold)
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _read_pid(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 32).decode(errors="replace").strip()
    except OSError:
        return ""
    return text if text.isdigit() else ""
