"""Writing outputs without half-written files: each file written to a temporary beside its
target and moved into place, and within `outputs_together` all of a command's files kept or
none."""

import contextlib
import os
import shutil
import stat
import tempfile
from pathlib import Path

# Inside `outputs_together`: the (temporary, target) pairs written so far and the folders
# created for them; None outside.
_held: dict | None = None


@contextlib.contextmanager
def outputs_together():
    """Hold back every `atomic_write` inside the block as a temporary sibling and rename them
    all into place when it ends: a command that fails half-way (a bad second file, a plot that
    cannot be written) leaves none of its outputs, and no folder it created for them."""
    global _held
    outer, _held = _held, {"files": [], "dirs": []}
    held = _held
    try:
        yield held
    except BaseException:
        for tmp, _ in held["files"]:
            if os.path.exists(tmp):
                os.unlink(tmp)
        for d in reversed(held["dirs"]):
            try:
                d.rmdir()  # only if empty: never what was there before
            except OSError:
                pass
        raise
    finally:
        _held = outer
    for tmp, target in held["files"]:
        _put_in_place(tmp, target)


def _special(path: Path) -> bool:
    """A FIFO or a device (`--json /dev/stdout`): written into, never replaced."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _put_in_place(tmp, target: Path) -> None:
    if _special(target):
        with open(tmp, "rb") as src, open(target, "wb") as dst:
            shutil.copyfileobj(src, dst)
        os.unlink(tmp)
    else:
        os.replace(tmp, target)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path, write) -> None:
    """Write a file through a temporary sibling and rename it into place (at the end of an
    enclosing `outputs_together`, if any).

    `write(tmp_path)` produces the content; on any error the target is untouched. A symbolic
    link's target is what gets replaced (the link stays); a FIFO or a device is written into
    at the end, from a temporary in the system's temporary folder.
    """
    shown = path
    special = _special(Path(path))  # stat follows links: /dev/stdout -> a pipe or terminal
    path = Path(path) if special else Path(os.path.realpath(path))
    if _held is not None and not special:  # the folders this write creates, outermost first
        _held["dirs"] += reversed([d for d in [path.parent, *path.parent.parents]
                                   if not d.exists()])
    try:
        if not special:
            path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=None if special else path.parent,
                                   prefix=f".{path.name}.", suffix=path.suffix)
    except OSError as e:
        raise OSError(f"{shown}: cannot write there ({e.strerror or e})") from None
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would survive the rename
        if path.is_dir():
            raise IsADirectoryError(f"{path}: is a folder, cannot write a file there")
        if _held is not None:
            _held["files"].append((tmp, path))
        else:
            _put_in_place(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
