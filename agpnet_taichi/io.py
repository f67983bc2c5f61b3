"""The seams every layer shares for what it writes and reads: atomic files (written to a temporary file beside
the target, then renamed over it), JSON (``jsonable``, and config dataclasses to and from JSON), format checks,
.npz reading, and a Matplotlib figure on its own canvas. It imports nothing of the project."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import typing
import tokenize
import zipfile
import zlib
from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

NPZ_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, UnicodeDecodeError,
                   SyntaxError, tokenize.TokenError, NotImplementedError, RuntimeError)
"""What numpy and zipfile raise on an .npz cut short or corrupted: a flipped byte in a deflated array header
surfaces from numpy's header parser as a SyntaxError or a tokenize.TokenError, before the zip CRC is checked;
one in a zip header as NotImplementedError (an unknown compression method) or RuntimeError (encrypted). A flip in
the zip's metadata that zipfile ignores (a local header's time or CRC copy) leaves the arrays intact, and the
readers check those against their SHA-256 digests."""


def jsonable(value, where: str = "value"):
    """``value`` as JSON holds it exactly: tuples as lists, numpy scalars as Python ones; anything JSON cannot hold
    (a non-finite float, another type) is refused with a ValueError naming ``where`` and the path below it."""
    if isinstance(value, dict):
        return {str(k): jsonable(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{where} must be finite to be stored as JSON, got {value!r}")
        return value
    raise ValueError(f"{where} must be JSON-serializable (dict, list, str, number, bool or None), "
                     f"got {type(value).__name__}")


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` and rename the result to ``path``; on any error the target is untouched and
    the temporary file removed. The file gets the permissions a plain ``open`` would give it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def check_format(header: dict, name: str, version: int, bad) -> None:
    """Refuse a file of another format, or of a format version this reader does not know; ``bad(message)``
    builds the error (naming the file)."""
    if header.get("format") != name:
        raise bad(f"format must be {name!r}, got {header.get('format')!r}")
    if header.get("format_version") != version:
        raise bad(f"format_version {header.get('format_version')!r} is not supported (this reader knows "
                  f"{version}); read it with the agpnet-taichi version that wrote it "
                  f"({header.get('agpnet_version')!r})")


def read_npz(path: Path, fmt: str, version: int, required: Collection[str], bad: Callable[[str], ValueError],
             optional: Collection[str] = (), kind: str = "file", meta_key: str = "meta") -> tuple[dict, dict]:
    """The arrays and the JSON header of a versioned .npz (a dataset, a session): every array of ``required``
    and any of ``optional`` (no others), and ``meta_key``, UTF-8 JSON bytes holding at least ``format`` ==
    ``fmt`` and ``format_version`` == ``version``. Every problem, a file cut short or corrupted included, is
    ``bad(what)``; the digests and shapes are the caller's to check."""
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise bad(f"not an .npz {kind} (a single .npy array)")
        with z:
            names = set(z.files)
            missing = sorted((set(required) | {meta_key}) - names)
            if missing:
                raise bad(f"not a complete {fmt} file: missing arrays {missing}")
            extra = sorted(names - set(required) - set(optional) - {meta_key})
            if extra:
                raise bad(f"unexpected arrays {extra} for {fmt} version {version}")
            raw_meta = z[meta_key]
            arrays = {name: z[name] for name in names - {meta_key}}
    except ValueError as err:
        if str(err).startswith(f"{path}:"):
            raise
        raise bad(f"not a readable .npz {kind} (truncated or corrupted?): {type(err).__name__}: {err}") from err
    except NPZ_READ_ERRORS as err:
        raise bad(f"not a readable .npz {kind} (truncated or corrupted?): {type(err).__name__}: {err}") from err
    if raw_meta.dtype != np.uint8 or raw_meta.ndim != 1:
        raise bad(f"the meta entry must be UTF-8 JSON bytes (uint8, 1-D), got {raw_meta.dtype} {raw_meta.shape}")
    try:
        meta = json.loads(raw_meta.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise bad(f"the meta entry is not UTF-8 JSON: {err}") from err
    if not isinstance(meta, dict):
        raise bad(f"the meta entry must be a JSON object, got {type(meta).__name__}")
    check_format(meta, fmt, version, bad)
    return arrays, meta


# ---- config <-> JSON ------------------------------------------------------------------------------------


def config_dict(config) -> dict:
    """``dataclasses.asdict(config)`` of a config dataclass (an ``EnvConfig``, a ``TrainConfig``, ...) as JSON holds
    it (tuples become lists), the form stored in files."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ValueError(f"config must be a config dataclass such as EnvConfig, got {type(config).__name__}")
    return jsonable(dataclasses.asdict(config), "config")


ADDED_FIELDS = {"reward.unfinished": 0.0}
"""Config fields added after files were written, each with the value that gives what those files were made with: a
stored config without the field reads as that value (the end-of-episode penalty l_u came after the shipped
checkpoint and older runs, which had none)."""


def _field_path(where: str, name: str) -> str:
    """A field's path as ``ADDED_FIELDS`` names it: ``config.reward`` + ``unfinished`` -> ``reward.unfinished``."""
    return f"{where}.{name}".split(".", 1)[1]


def config_from_dict(cls, data: dict, where: str):
    """Rebuild the frozen dataclass ``cls`` from its ``config_dict`` form (lists back to tuples; a field in
    ``ADDED_FIELDS`` that the file lacks takes its value there)."""
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where} has fields {cls.__name__} does not know: {unknown}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = config_from_dict(hint, value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = _tuples(value)
        else:
            kwargs[name] = value
    for name in names - set(data):
        path = _field_path(where, name)
        if path in ADDED_FIELDS:
            kwargs[name] = ADDED_FIELDS[path]
    return cls(**kwargs)


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _shown(value) -> str:
    return repr(_tuples(value))


def config_difference(stored, expected, path: str = "") -> str | None:
    """The first field path where two ``config_dict`` forms differ, as ``"path: file X, expected Y"``, or None.
    A field in ``ADDED_FIELDS`` that the stored form lacks counts as its value there."""
    if isinstance(stored, dict) and isinstance(expected, dict):
        for key in list(expected) + [k for k in stored if k not in expected]:
            sub = f"{path}.{key}" if path else key
            if key not in stored and sub in ADDED_FIELDS:
                stored = {**stored, key: ADDED_FIELDS[sub]}
            if key not in stored:
                return f"{sub}: missing in the file, expected {_shown(expected[key])}"
            if key not in expected:
                return f"{sub}: in the file ({_shown(stored[key])}) but not in the expected config"
            diff = config_difference(stored[key], expected[key], sub)
            if diff:
                return diff
        return None
    if stored != expected or isinstance(stored, bool) != isinstance(expected, bool):
        return f"{path or 'config'}: file {_shown(stored)}, expected {_shown(expected)}"
    return None


# ---- figures ---------------------------------------------------------------------------------------------
def agg_figure(size: tuple[float, float], dpi: float):
    """A Matplotlib figure on its own Agg canvas: no pyplot state, nothing to close. Matplotlib is imported here,
    lazily: only the commands that draw need it loaded."""
    # matplotlib loads on first use: the light paths and `agpnet --help` do without it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig
