"""Model files: a predictor's state as one ``.npz`` archive with JSON metadata, no pickle.

Layout: every learned array under its own key, plus ``__meta__``, a uint8
array holding UTF-8 JSON::

    {"format": "pushpredict-model", "format_version": 1, "version": "<package>",
     "predictor": "KDEF-GA", "settings": {...}, "object_id": "box", "shape": {...},
     "state": {...}, "training": {"digest": "sha256:...", "episodes": N, "steps": S}, ...}

Files are written to a temporary name in the target folder and renamed
(``os.replace``), so an interrupted save never leaves a half file.  Loading
uses ``np.load(allow_pickle=False)``; a missing, truncated or foreign file, one
of a newer (or non-positive) format version, one whose sizes exceed the limits
(:data:`MAX_MODEL_BYTES` uncompressed, array headers consistent with the stored
bytes: no zip bombs, no 10^12-element headers) or holding a number beyond
+-:data:`MAX_VALUE` or NaN/inf, raises :class:`ModelFileError`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core import __version__
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ModelFileError, PushPredictError
from pushpredict_core.predictors.base import Predictor, get_predictor_class

FORMAT = "pushpredict-model"
FORMAT_VERSION = 1
META_KEY = "__meta__"
#: Limits on what a model file may make the process allocate (checked before loading).
MAX_MODEL_BYTES = 256 * 2**20
MAX_ENTRIES = 10_000
MAX_HEADER = 10_000
#: Largest absolute value of any number in a model file (arrays and metadata).
MAX_VALUE = 1e12


def episodes_digest(episodes: Sequence[Episode]) -> dict[str, Any]:
    """SHA-256 of the training episodes' poses, stamps and object ids, with counts."""
    h = hashlib.sha256()
    steps = 0
    for e in episodes:
        h.update(e.object_id.encode())
        for a in (e.stamps, e.finger_pos, e.finger_quat, e.object_pos, e.object_quat):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        steps += e.n_steps
    return {"digest": "sha256:" + h.hexdigest(), "episodes": len(episodes), "steps": steps}


def save_model(path: str | Path, predictor: Predictor, *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``predictor`` (fitted) to ``path`` atomically; returns the path.

    ``extra`` (JSON-ready) is merged into the metadata, e.g. ``training`` and ``seed``.
    """
    p = Path(path)
    arrays, meta = predictor.get_state()
    if META_KEY in arrays:
        raise ModelFileError(f"{p}: state array name '{META_KEY}' is reserved")
    full = {"format": FORMAT, "format_version": FORMAT_VERSION, "version": __version__, **meta}
    if extra:
        full.update(extra)
    try:
        blob = json.dumps(full, sort_keys=True, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{p}: metadata is not JSON-serialisable ({exc})") from exc
    payload: dict[str, NDArray[Any]] = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in payload.items():
        if v.dtype == object:
            raise ModelFileError(f"{p}: state array '{k}' has dtype object (not allowed)")
    payload[META_KEY] = np.frombuffer(blob, dtype=np.uint8)
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise ModelFileError(f"{p}: folder {folder} does not exist")
    if p.is_dir():
        raise ModelFileError(f"{p}: is a folder, not a model file name")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise ModelFileError(f"{p}: cannot write in {folder} ({exc.strerror or exc})") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **payload)  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def _npy_header(fh: IO[bytes]) -> tuple[tuple[int, ...], np.dtype[Any]]:
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh, max_header_size=MAX_HEADER)
    elif version in ((2, 0), (3, 0)):
        shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh, max_header_size=MAX_HEADER)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    return tuple(int(n) for n in shape), dtype


def check_archive(path: str | Path, *, max_bytes: int = MAX_MODEL_BYTES) -> None:
    """Check a model archive's sizes before anything is loaded (raises :class:`ModelFileError`).

    At most :data:`MAX_ENTRIES` entries, each a ``.npy`` array of a numeric dtype whose header's
    element count times item size fits in its stored (uncompressed) size, and at most
    ``max_bytes`` uncompressed in all.  So a header claiming 10^12 elements, or a zip bomb
    (a small file that inflates to gigabytes), is refused without allocating its memory.
    """
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            infos = z.infolist()
            if len(infos) > MAX_ENTRIES:
                raise ModelFileError(f"{p}: {len(infos)} entries, at most {MAX_ENTRIES} allowed")
            total = sum(i.file_size for i in infos)
            if total > max_bytes:
                raise ModelFileError(
                    f"{p}: {total} bytes uncompressed, above the limit of {max_bytes} bytes"
                )
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise ModelFileError(f"{p}: entry '{info.filename}' is not a .npy array")
                with z.open(info) as fh:
                    shape, dtype = _npy_header(fh)
                    header = fh.tell()
                if dtype.hasobject or dtype.kind not in "biufc":
                    raise ModelFileError(
                        f"{p}: entry '{info.filename}' has dtype {dtype} (numeric arrays only)"
                    )
                n = 1
                for d in shape:
                    n *= d
                if n * dtype.itemsize > info.file_size - header:
                    raise ModelFileError(
                        f"{p}: entry '{info.filename}' claims shape {shape} ({n} elements), "
                        f"more than its {info.file_size} stored bytes"
                    )
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise ModelFileError(f"{p}: not a model file or truncated ({type(exc).__name__}: {exc})") from exc


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def _check_values(p: Path, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    """Every number of the file finite and within +-MAX_VALUE (e.g. no bandwidth of 1e308)."""
    for k, a in arrays.items():
        if a.dtype.kind in "fc" and a.size:
            if not np.all(np.isfinite(a)):
                raise ModelFileError(f"{p}: array '{k}' contains NaN or inf")
            if float(np.max(np.abs(a))) > MAX_VALUE:
                raise ModelFileError(f"{p}: array '{k}' holds values beyond +-{MAX_VALUE:g}")
        elif a.dtype.kind in "iu" and a.size and float(np.max(np.abs(a.astype(np.float64)))) > MAX_VALUE:
            raise ModelFileError(f"{p}: array '{k}' holds values beyond +-{MAX_VALUE:g}")

    def walk(v: Any, where: str) -> None:
        if isinstance(v, dict):
            for kk, x in v.items():
                walk(x, f"{where}.{kk}")
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{where}[{i}]")
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) > MAX_VALUE:
            raise ModelFileError(f"{p}: metadata {where[1:]} = {v:g} is beyond +-{MAX_VALUE:g}")

    walk(meta, "")


def read_model(
    path: str | Path, *, max_bytes: int = MAX_MODEL_BYTES
) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """Arrays and metadata of a model file, checked for format, version, sizes and values.

    No predictor is built.  Sizes are checked before loading (:func:`check_archive`).
    """
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: model file not found")
    check_archive(p, max_bytes=max_bytes)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise ModelFileError(f"{p}: not a model file or truncated ({type(exc).__name__}: {exc})") from exc
    if META_KEY not in arrays:
        raise ModelFileError(f"{p}: no '{META_KEY}' entry: not a pushpredict model file")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode(), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise ModelFileError(f"{p}: corrupt metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise ModelFileError(f"{p}: not a pushpredict model file (format {fmt!r})")
    ver = meta.get("format_version")
    if not isinstance(ver, int):
        raise ModelFileError(f"{p}: missing format_version")
    if ver > FORMAT_VERSION:
        raise ModelFileError(
            f"{p}: format version {ver} is newer than this pushpredict supports ({FORMAT_VERSION}); upgrade"
        )
    if ver < 1:
        raise ModelFileError(f"{p}: format_version {ver} is invalid (versions start at 1)")
    _check_values(p, arrays, meta)
    return arrays, meta


def load_model(path: str | Path) -> tuple[Predictor, dict[str, Any]]:
    """Load a fitted predictor and the file's metadata."""
    arrays, meta = read_model(path)
    try:
        cls = get_predictor_class(str(meta.get("predictor")))
        return cls.from_state(arrays, meta), meta
    except ModelFileError:
        raise
    except (PushPredictError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise ModelFileError(f"{path}: cannot restore the predictor ({type(exc).__name__}: {exc})") from exc
