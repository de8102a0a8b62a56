"""User-facing errors: each carries one line that names the input and the problem.

The command line prints ``egovip: error: <message>`` and exits with status 2 for these; any
other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class EgovipError(Exception):
    """An error a user can act on. ``str(e)`` is one line."""


class InputError(EgovipError, ValueError):
    """Bad input: a missing or corrupt file, a wrong shape, NaN, an unknown name."""

    def __init__(self, source: str | Path | None, problem: str, line: int | None = None):
        where = "" if source is None else str(source)
        if line is not None:
            where += f", line {line}"
        self.source = source
        self.problem = problem
        self.line = line
        super().__init__(f"{where}: {problem}" if where else problem)

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.source, self.problem, self.line))


def require_file(path: str | Path, what: str = "file") -> Path:
    """``path`` as a Path if it is an existing file, else an InputError naming it."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, f"{what} not found")
    if not p.is_file():
        raise InputError(p, f"{what} is not a file")
    return p


def load_json(path: str | Path, what: str = "file"):
    """The parsed JSON of a text file, or InputError naming it: ``<what> not found``, ``<what>
    is not a file``, ``not a text file`` or ``invalid JSON: <reason>`` (with the line)."""
    import json

    p = require_file(path, what)
    try:
        return json.loads(p.read_text())
    except UnicodeDecodeError:
        raise InputError(p, "not a text file (cannot decode it)") from None
    except json.JSONDecodeError as e:
        raise InputError(p, f"invalid JSON: {e.msg}", line=e.lineno) from None


def require_finite(array, source: str | Path, name: str):
    """Raise an InputError if ``array`` holds NaN or infinity."""
    import numpy as np

    a = np.asarray(array)
    if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InputError(source, f"{name} holds a non-finite value at index {tuple(int(i) for i in bad)}")
    return a


def numeric_array(data, name: str, source: str | Path, shape: tuple):
    """``data[name]`` as a float array of exactly ``shape``, finite; else an InputError naming
    the source and the array (a missing array, a non-numeric dtype, a wrong shape, NaN)."""
    import numpy as np

    if name not in data:
        raise InputError(source, f"missing array '{name}'")
    a = data[name]
    if a.dtype.kind not in "fiu":
        raise InputError(source, f"array '{name}' is not numeric (dtype {a.dtype})")
    if a.shape != tuple(shape):
        raise InputError(source, f"array '{name}' has shape {a.shape}, expected {tuple(shape)}")
    a = a.astype(float)
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise InputError(source, f"array '{name}' holds a non-finite value at index {bad}")
    return a


def load_npz(path: str | Path, what: str = "file") -> dict:
    """All arrays of an ``.npz`` (no pickles), or InputError: ``<path>: <what> not found`` or
    ``not a readable .npz file``."""
    import zipfile

    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"{what} not found")
    if not zipfile.is_zipfile(path):
        raise InputError(path, f"not a readable .npz file (not a zip archive: a truncated or "
                         f"corrupt {what}?)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / pickle / value errors: one line for the user
        raise InputError(path, f"not a readable .npz file ({type(e).__name__}: {e})") from None
