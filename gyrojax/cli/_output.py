"""Outputs: paths refused before any work where they cannot be written (a fit takes minutes),
plots written atomically, per-file output names, and fitted parameters as JSON."""

import os
import tempfile
from pathlib import Path

import numpy as np


def _plot_format(fig, path) -> str:
    fmt = Path(path).suffix.lower().lstrip(".") or "png"
    if fmt not in fig.canvas.get_supported_filetypes():
        raise ValueError(f"{path}: cannot write a plot as {fmt!r}; use .png, .pdf or .svg")
    return fmt


def _save_figure(fig, path):
    from .._io import atomic_write

    fmt = _plot_format(fig, path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, format=fmt))


def _figure_bytes(fig, path) -> bytes:
    """The plot `_save_figure` would write at `path`, as bytes (drawn where the work ran, a
    Dask worker perhaps, and written with the command's other files)."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=130, format=_plot_format(fig, path))
    return buffer.getvalue()


def _params_json(params, unit, names):
    from .._io import json_number
    from .._noise import FIELDS, PARAM_UNITS

    p = params.broadcast()
    return {
        name: {f: {"value": json_number(np.ravel(getattr(p, f))[i]),
                   "unit": PARAM_UNITS[f].format(u=unit)} for f in FIELDS}
        for i, name in enumerate(names)
    }


def _output_stems(files) -> list[str]:
    """One output name per file: its stem, or where stems collide, the stem with as many of
    its folders in front as tell the files apart (d1/imu.csv, d2/imu.csv -> d1_imu, d2_imu),
    then its extension (imu.csv, imu.npy -> imu_csv, imu_npy). The same file twice is an
    error: its outputs would overwrite each other."""
    paths = [Path(f).resolve() for f in files]
    first = {}
    for f, p in zip(files, paths):
        if p in first:
            raise ValueError(f"{f}: given twice (also as {first[p]})")
        first[p] = f

    def name(p, depth, ext):  # the folders below the root (an absolute name would escape)
        folders = p.parent.parts[1:]
        parts = [*folders[len(folders) - depth:], p.stem] if depth else [p.stem]
        return "_".join(parts + ([p.suffix.lstrip(".")] if ext and p.suffix else []))

    stems = [p.stem for p in paths]
    for stem in set(stems):
        group = [i for i, st in enumerate(stems) if st == stem]
        if len(group) == 1:
            continue
        deepest = max(len(paths[i].parent.parts) for i in group)
        for ext in (False, True):
            tried = [[name(paths[i], d, ext) for i in group] for d in range(deepest)]
            unique = next((t for t in tried if len(set(t)) == len(t)), None)
            if unique is not None:
                break
        for i, new in zip(group, unique):
            stems[i] = new
    if len(set(stems)) < len(stems):
        raise ValueError(f"the files' output names collide ({stems}); rename the files")
    return stems


def _unit_free(name: str) -> str:
    """A column's name without the unit its header gives ('gx [deg/s]' -> 'gx'); brackets
    holding anything else stay ('gyro_rad[0]')."""
    from ..units import header_unit, split_header_unit

    return split_header_unit(name)[0] if header_unit(name) else name


def _file_parts(names) -> list[str]:
    """Channel names as parts of file names: a unit the header gives and characters a file
    name should not hold left out ('w_x [rad/s]' -> 'w_x': a '/' would make a folder;
    'gyro_rad[2]' -> 'gyro_rad_2'), numbered where that leaves two alike."""
    import re

    parts = [re.sub(r"[^\w.-]+", "_", _unit_free(n)).strip("_") or "channel" for n in names]
    out = []
    for i, p in enumerate(parts):
        name = f"{p}_{i}" if parts.count(p) > 1 else p
        while name in out or (name != p and name in parts):
            name += "_"
        out.append(name)
    return out


_IMAGE_SUFFIXES = (".png", ".pdf", ".svg")


_PLOT_FOLDERS = set()  # the commands whose --plot is a folder


def plots_to_a_folder(run):
    """Marks a command whose --plot is a folder (one plot per channel), not an image file."""
    _PLOT_FOLDERS.add(run)
    return run


def _check_outputs(args):
    """Output paths that cannot be written are refused before any work (a fit takes minutes)."""
    from .._io import _special

    for opt, folder in (("out", True), ("kalibr", True), ("json", False),
                        ("plot", args.func in _PLOT_FOLDERS)):
        raw = getattr(args, opt, None)
        if raw is None:
            continue
        path = Path(raw)
        if folder and path.exists() and not path.is_dir():
            raise ValueError(f"--{opt} {path}: is a file; give a folder")
        if folder and path.suffix.lower() in _IMAGE_SUFFIXES and not path.exists():
            raise ValueError(f"--{opt} {raw}: names a folder (one plot per channel goes into "
                             "it), not an image file; give a folder name")
        if not folder and (path.is_dir() or raw.endswith(("/", os.sep))):
            raise ValueError(f"--{opt} {raw}: is a folder; give a file name")
        if opt == "plot" and not folder and path.suffix.lower() not in _IMAGE_SUFFIXES:
            raise ValueError(f"--plot {raw}: give a file name ending in .png, .pdf or .svg")
        above = next((a for a in path.parents if a.exists()), None)
        if above is not None and not above.is_dir():
            raise ValueError(f"--{opt} {path}: {above} is a file, not a folder")
        if above is not None and not _special(path):
            written_in = path if folder and path.is_dir() else above
            try:  # a read-only folder is found now, not after the work
                tempfile.TemporaryFile(dir=os.path.realpath(written_in)).close()
            except OSError as e:
                raise ValueError(f"--{opt} {raw}: cannot write in {written_in} "
                                 f"({e.strerror or e})") from None
