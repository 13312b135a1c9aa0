"""Transactional outputs: a result appears whole under its name, or not at all; nothing earlier is lost.

A run folder (``wbc-dcm run --out NAME``) goes through :class:`RunFolder`:

- :meth:`RunFolder.prepare` runs before any simulation: it checks ``NAME`` (not a file, its parent
  creatable and writable) and creates a private temporary folder ``.NAME.tmp-XXXXXXXX`` beside it
  (``tempfile.mkdtemp``: unique per process). Every error is a one-line
  :class:`~wbc_dcm.errors.ConfigError` naming the option.
- the run writes its files into :attr:`RunFolder.tmp`, each through :func:`atomic_file`, so even
  inside the temporary folder a file is either whole or absent;
- :meth:`RunFolder.commit` renames the finished folder to ``NAME``. ``rename(2)`` of a folder onto
  a non-empty folder fails instead of replacing it, so an existing run is never overwritten, and of
  two runs aimed at one ``NAME`` exactly one gets it; the other takes the first free ``NAME-1``,
  ``NAME-2`` ... (chosen by the same atomic rename, not by looking first) and says so. With
  ``force`` the old ``NAME`` is first renamed aside, then deleted once the new one is in place;
  only a folder that holds nothing but a run's files (:data:`RUN_FILES`) is ever replaced.
- :meth:`RunFolder.abandon` is for a run stopped by a signal or an error: what it had goes to
  ``NAME.incomplete`` (or ``NAME.incomplete-1`` ...) with a ``summary.json`` that says
  ``"incomplete": true`` and why.

A process killed by SIGKILL leaves only its hidden ``.NAME.tmp-*`` folder: never a folder under the
run's own name.

:class:`SignalGuard` turns SIGTERM, SIGINT and SIGHUP into :class:`Interrupted` (a
:class:`~wbc_dcm.errors.WbcError`): raised at once while the simulation runs (its loop stops on a
``WbcError`` and hands back the partial log), only recorded while results are written (a second
signal then stops the writing too; files already written stay whole). Python runs a signal handler
between bytecodes only, so a native call that never returns would make the signal ineffective: the
first signal therefore also arms :data:`STOP_GRACE` seconds of ``faulthandler``'s C watchdog, which
prints where the process was stuck and ends it (exit status 1) if it has not stopped by then.
"""

from __future__ import annotations

import contextlib
import errno
import faulthandler
import json
import os
import shutil
import signal
import tempfile
import threading
from pathlib import Path

from .errors import ConfigError, WbcError

# s a signalled run has to stop and write what it had before the watchdog ends it: writing a 600 s
# run's log and plots takes a few seconds; only a call stuck in native code needs the watchdog
STOP_GRACE = 30.0
MAX_SUFFIX = 1000  # NAME-1 ... NAME-999: more runs of one name than anyone keeps by hand
INCOMPLETE = ".incomplete"
# what a run folder may hold for --force to replace it: a run's files and the replay written beside them
RUN_FILES = frozenset({"log.npz", "summary.json", "plots.png", "replay.html"})
TMP_MARK = ".tmp-"
# rename(2) onto a non-empty folder fails with ENOTEMPTY (Linux) or EEXIST (POSIX allows either);
# onto a file, ENOTDIR: each means "that name is taken", try the next
_TAKEN = (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR)


def _umask() -> int:
    old = os.umask(0o022)  # (reading the umask means setting it; put straight back)
    os.umask(old)
    return old


def _why(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _creatable_dir(folder: Path, what: str) -> None:
    """``folder`` exists as a folder after this, or ConfigError naming ``what`` (the option)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{what}: cannot create folder {folder}: a file is in the way") from None
    except OSError as e:
        raise ConfigError(f"{what}: cannot create folder {folder}: {_why(e)}") from None


def check_file_target(path: str | os.PathLike, what: str) -> Path:
    """Check that a single output file ``path`` can be written (its folder is created), before any
    work starts; ``what`` names the option (``--out``). Returns the path."""
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise ConfigError(f"{what}: expected a file name, got {str(path)!r}")
    if p.is_dir():
        raise ConfigError(f"{what}: {p} is a folder; give a file name")
    parent = p.parent
    _creatable_dir(parent, what)
    try:  # the one real test of "can write here" (permissions, read-only file systems, /proc ...)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{p.name}{TMP_MARK}")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(f"{what}: cannot write in {parent}: {_why(e)}") from None
    return p


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike):
    """Yield a temporary path beside ``path`` (same suffix, so writers that infer the format from
    it still do); on success it replaces ``path`` in one rename, on any error it is removed."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=f".{p.stem}{TMP_MARK}",
                               suffix=p.suffix)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's private 0600 -> what open() would give
        yield Path(tmp)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_json(path: Path, data: dict) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


def _rename_free(src: Path, base: Path, first_suffix: str = "") -> Path:
    """Rename folder ``src`` to ``base + first_suffix``, else the first of ``base-1``, ``base-2`` ...
    (``base + first_suffix + -k``) that rename(2) accepts; returns the name it got."""
    for k in range(MAX_SUFFIX):
        dst = Path(f"{base}{first_suffix}" + (f"-{k}" if k else ""))
        try:
            os.rename(src, dst)
            return dst
        except OSError as e:
            if e.errno not in _TAKEN:
                raise ConfigError(f"cannot move the results to {dst}: {_why(e)}") from None
    raise ConfigError(f"{base}{first_suffix}: {MAX_SUFFIX} folders of that name already; choose another --out")


class RunFolder:
    """A run's output folder, written in a temporary folder and renamed into place (module docstring)."""

    def __init__(self, target: str | os.PathLike, force: bool = False, what: str = "--out"):
        self.target = Path(target)
        self.force = force
        self.what = what
        self.tmp: Path | None = None
        self.final: Path | None = None

    def prepare(self) -> "RunFolder":
        t = self.target
        if str(t) == "" or t.name in ("", ".", ".."):
            raise ConfigError(f"{self.what}: expected a folder name, got {str(t)!r}")
        if t.exists() and not t.is_dir():
            raise ConfigError(f"{self.what}: {t} is a file, not a folder")
        if self.force:
            self._check_replaceable()
        _creatable_dir(t.parent, self.what)
        try:
            self.tmp = Path(tempfile.mkdtemp(dir=t.parent, prefix=f".{t.name}{TMP_MARK}"))
            os.chmod(self.tmp, 0o777 & ~_umask())  # mkdtemp's private 0700 -> what mkdir would give
        except OSError as e:
            raise ConfigError(f"{self.what}: cannot write in {t.parent}: {_why(e)}") from None
        return self

    def _check_replaceable(self) -> None:
        """--force replaces a run, never a folder of anything else (``--out ~ --force``)."""
        if not self.target.is_dir():
            return
        other = sorted(p.name for p in self.target.iterdir() if p.name not in RUN_FILES or not p.is_file())
        if other:
            raise ConfigError(f"--force: {self.target} is not a run folder (it holds {other[0]!r}"
                              f"{f' and {len(other) - 1} more' if len(other) > 1 else ''}); not replacing it")

    def file(self, name: str) -> Path:
        """Path of ``name`` inside the temporary folder."""
        return self.tmp / name

    def commit(self) -> Path:
        """Rename the temporary folder to the target (or a free ``target-k``); returns the name."""
        aside = None
        if self.force and self.target.is_dir():
            self._check_replaceable()
            aside = Path(tempfile.mkdtemp(dir=self.target.parent, prefix=f".{self.target.name}.old-"))
            try:
                os.rename(self.target, aside / "run")
            except FileNotFoundError:  # another --force run moved it first: nothing to replace
                pass
        try:
            self.final = _rename_free(self.tmp, self.target)
        except BaseException:
            if aside is not None and (aside / "run").is_dir():
                with contextlib.suppress(OSError):
                    os.rename(aside / "run", self.target)  # put the old run back
            raise
        finally:
            if aside is not None:
                shutil.rmtree(aside, ignore_errors=True)
        self.tmp = None
        return self.final

    def abandon(self, reason: str, summary: dict | None = None) -> Path:
        """Keep what the run had under ``target.incomplete`` (or ``-k``), with ``summary.json`` saying
        why; returns that folder."""
        s = dict(summary or {})
        s.update(incomplete=True, reason=reason)
        write_json(self.tmp / "summary.json", s)
        self.final = _rename_free(self.tmp, self.target, INCOMPLETE)
        self.tmp = None
        return self.final

    def discard(self) -> None:
        """Remove the temporary folder (nothing was kept)."""
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None


# ---- signals ------------------------------------------------------------------------------------


class Interrupted(WbcError):
    """The process got SIGTERM, SIGINT or SIGHUP; ``signum`` says which."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"interrupted by {signal.Signals(signum).name}")


class SignalGuard:
    """While active (``with``), SIGTERM / SIGINT / SIGHUP raise :class:`Interrupted` at once; after
    :meth:`defer`, the first one is only recorded in :attr:`signum` and a second one raises. Outside
    the main thread it installs nothing (Python delivers signals to the main thread only)."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)

    def __init__(self):
        self.signum: int | None = None
        self.deferred = False
        self.during_work = False  # the first signal came before defer(): it stopped the work
        self._old: dict = {}

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> bool:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
        if self.signum is not None:
            faulthandler.cancel_dump_traceback_later()
        return False

    def _handler(self, signum, frame):
        first = self.signum is None
        if first:
            self.signum = signum
            self.during_work = not self.deferred
            # a C thread, which runs without the GIL; writes to fd 2 (sys.stderr may be no file)
            faulthandler.dump_traceback_later(STOP_GRACE, exit=True, file=2)
        if not (first and self.deferred):
            raise Interrupted(signum)

    def defer(self) -> None:
        self.deferred = True

    @property
    def reason(self) -> str | None:
        return None if self.signum is None else f"interrupted by {signal.Signals(self.signum).name}"

    @property
    def exit_status(self) -> int:
        """128 + the signal number, the shell's convention for a process ended by a signal."""
        return 128 + (self.signum or 0)
