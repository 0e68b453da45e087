"""Output paths of the commands: checked before any work, never replacing an input or user files.

Every command that writes checks its output here first (one clear line and exit 2 instead of a
traceback after the work is done):

* the output is not one of the command's inputs (same file or folder);
* its folder exists and can be written (probed by creating and removing a temporary file);
* an existing output is replaced only if it is what the command itself writes: a model file
  (``.npz`` holding ``__meta__``) for ``train``, a bag (an MCAP file, or a rosbag2 folder
  holding only ``metadata.yaml`` and storage files) for ``simulate``; an existing folder with
  anything else in it, or a file of another kind, is refused;
* ``experiment`` writes into a folder: an existing file of that name is refused, and so is an
  existing folder that is neither empty nor the folder of an earlier run (which is resumed).

Outputs themselves are written under a temporary name in the target's folder and renamed when
complete (see :mod:`pushpredict_data.bags` and :mod:`pushpredict_core.modelfile`);
:func:`sigterm_as_interrupt` makes SIGTERM unwind like Ctrl-C so those temporary files are
removed.
"""

from __future__ import annotations

import os
import signal
import tempfile
import zipfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

from pushpredict_core.errors import ValidationError

MCAP_MAGIC = b"\x89MCAP"
#: Entries that mark a folder as an experiment run (``experiment --out`` resumes it).
EXPERIMENT_MARKERS = {"cells", "cache", "selection.json", "manifest.json"}
#: Files a rosbag2 folder written by pushpredict (or ros2 bag) may hold.
BAG_FOLDER_SUFFIXES = (".mcap", ".db3", ".db3-wal", ".db3-shm", ".yaml", ".zstd")


class Terminated(KeyboardInterrupt):
    """SIGTERM received: unwinds like Ctrl-C (``finally`` blocks and ``__exit__`` run)."""


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.resolve().relative_to(parent.resolve())
    except ValueError:
        return False
    return True


def check_not_input(out: Path, inputs: Iterable[str | Path], what: str = "--out") -> None:
    """Refuse an output that is an input, or a folder holding an input."""
    for raw in inputs:
        i = Path(raw)
        if _same(out, i) or (out.is_dir() and _inside(i, out)):
            raise ValidationError(f"{what}: {out} is an input ({i}); refusing to overwrite it")


def check_writable_folder(folder: Path, what: str = "--out") -> None:
    """The folder exists and a file can be created in it (probed, so it works as root too)."""
    if not folder.exists():
        raise ValidationError(f"{what}: folder {folder} does not exist")
    if not folder.is_dir():
        raise ValidationError(f"{what}: {folder} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".pushpredict-probe.", dir=folder)
    except OSError as exc:
        raise ValidationError(
            f"{what}: cannot write in folder {folder} ({exc.strerror or exc})"
        ) from exc
    os.close(fd)
    os.unlink(tmp)


def is_model_file(path: Path) -> bool:
    """A pushpredict model file (an ``.npz`` archive with a ``__meta__`` entry)."""
    try:
        with zipfile.ZipFile(path) as z:
            return "__meta__.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def is_bag_folder(path: Path) -> bool:
    """A rosbag2 folder: ``metadata.yaml`` and storage files only (no sub-folders)."""
    try:
        entries = list(path.iterdir())
    except OSError:
        return False
    names = {e.name for e in entries}
    return "metadata.yaml" in names and all(
        e.is_file() and e.name.endswith(BAG_FOLDER_SUFFIXES) for e in entries
    )


def is_mcap_file(path: Path) -> bool:
    try:
        with path.open("rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def check_model_output(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Check a model file output (``train --out``); returns it as a Path."""
    p = Path(out)
    check_not_input(p, inputs)
    if p.is_dir():
        raise ValidationError(f"--out: {p} is an existing folder; give a model file name (.npz)")
    if p.exists() and not is_model_file(p):
        raise ValidationError(f"--out: {p} exists and is not a model file; not replacing it")
    check_writable_folder(p.parent if str(p.parent) else Path("."))
    return p


def check_bag_output(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Check a bag output (an ``.mcap`` file or a bag folder); returns it as a Path."""
    p = Path(out)
    check_not_input(p, inputs)
    if p.suffix == ".mcap" and p.is_dir():
        raise ValidationError(f"--out: {p} is an existing folder, not an MCAP file; not replacing it")
    if p.is_dir() and not is_bag_folder(p):
        raise ValidationError(
            f"--out: {p} is an existing folder that is not a bag; not replacing it "
            "(give a new name)"
        )
    if p.is_file() and not is_mcap_file(p):
        raise ValidationError(f"--out: {p} exists and is not an MCAP bag; not replacing it")
    check_writable_folder(p.parent if str(p.parent) else Path("."))
    return p


def check_folder_output(out: str | Path) -> Path:
    """Check an output folder (``experiment --out``; an existing one is resumed); create it."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValidationError(f"--out: {p} exists and is not a folder")
    if not p.exists():
        check_writable_folder(p.parent if str(p.parent) else Path("."))
        try:
            p.mkdir()
        except OSError as exc:
            raise ValidationError(f"--out: cannot create {p} ({exc.strerror or exc})") from exc
    else:
        names = {e.name for e in p.iterdir()}
        if names and not names & EXPERIMENT_MARKERS:
            raise ValidationError(
                f"--out: {p} is a folder that holds no experiment run; not writing into it "
                "(give a new or empty folder, or the folder of a run to resume)"
            )
        check_writable_folder(p)
    return p


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread of this process.

    Forked worker processes keep the default action (the handler re-sends the signal to itself
    with the default restored), so a pool's ``terminate()`` still ends them.
    """
    owner = os.getpid()

    def handler(signum: int, _frame: FrameType | None) -> None:
        if os.getpid() != owner:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated()

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
