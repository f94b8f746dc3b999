"""What the baselines' model folders share: the plant a model was made for, typed reads of the
JSON fields, the files' hashes, and the folder written as one unit.

* **Plant.** A folder's JSON holds ``plant``, the `ni4c_learn.persist.system_signature` of the
  plant it was made for. `check_plant` refuses another plant (ValueError naming the folder and
  the entries that differ) when a structural entry differs (name, dims, error and angle indices,
  equilibrium, input bounds: `ni4c_learn.persist`'s split, the one NI4C's files use) and warns
  (`ni4c_learn.persist.PlantMismatchWarning`) when only constants, dt, regions, Q or alpha
  differ. Folders written before signatures were stored have none: they load wherever their
  shapes fit, as before.
* **Fields.** `Fields` reads a JSON object's fields with their types and ranges checked; a bad
  value is one ValueError naming the file, the field and what was expected.
* **One unit.** `write_model_folder` writes the folder through `ni4c_learn.io.atomic_folder` (an
  interrupted save leaves the old folder as it was) and records the sha256 of every data file in
  the JSON (``files``), written last; `FileDigests` checks them on load, so a folder whose files
  come from different saves is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ni4c_learn.io import atomic_folder, atomic_write_bytes, atomic_write_json
from ni4c_learn.persist import PlantMismatchWarning, system_signature
from ni4c_learn.persist import check_plant as persist_check_plant

__all__ = ["Fields", "FileDigests", "check_plant", "plant_signature", "write_model_folder",
           "read_json", "PlantMismatchWarning"]

_MISSING: Any = object()
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[A-Za-z0-9._-]{1,100}$")  # a file of the folder itself


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Fields:
    """Typed reads of the fields of a JSON object loaded from ``file``.

    Every reader takes the field's name and ``default`` (returned, unchecked, when the field is
    absent; without one an absent field is an error). Each bad value raises ValueError
    ``"<file>: field '<name>' must be <expected>, got <value>"``.
    """

    def __init__(self, obj: Any, file: Path, prefix: str = "") -> None:
        self.file, self.prefix = Path(file), prefix
        if not isinstance(obj, dict):
            where = f"field {prefix[:-1]!r}" if prefix else "the file"
            raise ValueError(f"{self.file}: {where} must be a JSON object, got {_short(obj)}")
        self.obj = obj

    def bad(self, key: str, expected: str, value: Any = _MISSING) -> ValueError:
        """The ValueError for field ``key`` (``value`` absent: the field is missing)."""
        got = "but it is missing" if value is _MISSING else f"got {_short(value)}"
        return ValueError(f"{self.file}: field {self.prefix + key!r} must be {expected}, {got}")

    def _raw(self, key: str, default: Any) -> Any:
        if key in self.obj:
            return self.obj[key]
        return default

    def integer(self, key: str, *, lo: int | None = None, hi: int | None = None,
                none: bool = False, default: Any = _MISSING) -> Any:
        """An integer in ``[lo, hi]`` (None too with ``none``)."""
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if none and v is None:
            return None
        rng = "" if lo is None and hi is None else (
            f" >= {lo}" if hi is None else f" in [{lo if lo is not None else '-inf'}, {hi}]")
        expected = f"an integer{rng}" + (" or null" if none else "")
        if v is _MISSING or not _is_int(v) or (lo is not None and v < lo) or (
                hi is not None and v > hi):
            raise self.bad(key, expected, v)
        return v

    def number(self, key: str, *, lo: float | None = None, hi: float | None = None,
               above: float | None = None, none: bool = False, default: Any = _MISSING) -> Any:
        """A finite number ``>= lo``, ``<= hi``, ``> above`` (None too with ``none``); a float."""
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if none and v is None:
            return None
        parts = [f">= {lo}" if lo is not None else "", f"<= {hi}" if hi is not None else "",
                 f"> {above}" if above is not None else ""]
        expected = " and ".join(p for p in ["a finite number", *parts] if p)
        expected += " or null" if none else ""
        if v is _MISSING or not _is_number(v) or not math.isfinite(v) or (
                lo is not None and v < lo) or (hi is not None and v > hi) or (
                above is not None and v <= above):
            raise self.bad(key, expected, v)
        return float(v)

    def flag(self, key: str, *, default: Any = _MISSING) -> Any:
        """true or false."""
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if not isinstance(v, bool):
            raise self.bad(key, "true or false", v)
        return v

    def text(self, key: str, *, none: bool = False, default: Any = _MISSING) -> Any:
        """A string (None too with ``none``)."""
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if none and v is None:
            return None
        if not isinstance(v, str):
            raise self.bad(key, "a string" + (" or null" if none else ""), v)
        return v

    def choice(self, key: str, options: Iterable[Any], *, default: Any = _MISSING) -> Any:
        """One of ``options``."""
        options = list(options)
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if v is _MISSING or isinstance(v, (dict, list)) or v not in options or (
                isinstance(v, bool) and not any(o is v for o in options)):
            raise self.bad(key, f"one of {options}", v)
        return v

    def mapping(self, key: str, *, none: bool = False, default: Any = _MISSING) -> Any:
        """A JSON object (None too with ``none``)."""
        v = self._raw(key, default)
        if key not in self.obj and default is not _MISSING:
            return v
        if none and v is None:
            return None
        if not isinstance(v, dict):
            raise self.bad(key, "a JSON object" + (" or null" if none else ""), v)
        return v

    def sub(self, key: str) -> Fields:
        """The `Fields` of the object in field ``key``."""
        return Fields(self.mapping(key), self.file, f"{self.prefix}{key}.")

    def curves(self, key: str) -> dict[str, list[float | None]]:
        """``{name: [number or null, ...]}`` (absent: empty)."""
        v = self._raw(key, None)
        if v is None:
            return {}
        if not isinstance(v, dict) or not all(
                isinstance(vals, list) and all(x is None or _is_number(x) for x in vals)
                for vals in v.values()):
            raise self.bad(key, "an object of lists of numbers (null for a missing value)", v)
        return {str(k): list(vals) for k, vals in v.items()}


def read_json(path: Path, what: str) -> Any:
    """The JSON object in ``path``; an unreadable or non-JSON file is a ValueError."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(f"cannot read {what} {path}: {type(exc).__name__}: {exc}") from exc


def plant_signature(system: Any) -> dict[str, Any]:
    """`ni4c_learn.persist.system_signature` of ``system`` as its JSON round trip (so that it
    compares equal to one read back from a file)."""
    return json.loads(json.dumps(system_signature(system)))


def check_plant(meta: dict[str, Any], system: Any, folder: Path, file: Path) -> None:
    """Refuse (ValueError) a model made for another plant, warn when only constants differ.

    Parameters
    ----------
    meta : dict
        The folder's JSON; ``meta["plant"]`` is the signature saved with it (absent in folders
        written before signatures were stored: nothing to check, their shapes are checked
        elsewhere).
    system : ControlSystem
        The plant the model is loaded for.
    folder, file : Path
        The folder (named in the error) and its JSON file.

    Raises
    ------
    ValueError
        A structural entry (name, dims, indices, x_eq, u_eq, input bounds) differs.

    Warns
    -----
    PlantMismatchWarning
        Only the plant's constants, dt, regions, Q or alpha differ.
    """
    if "plant" not in meta:
        return
    got = meta["plant"]
    if not isinstance(got, dict):
        raise Fields(meta, file).bad("plant", "a JSON object (the plant's signature)", got)
    persist_check_plant(got, system, folder, stacklevel=5)


def sha256(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


class FileDigests:
    """The sha256 record ``meta["files"]`` of a folder, checked against the bytes read.

    Folders written before the record existed have none (nothing is checked). `read` returns a
    file's bytes and notes their digest; `check` (called once every file has been read and
    validated) raises ValueError if a file differs from the record or a recorded file was not
    read.
    """

    def __init__(self, meta: dict[str, Any], folder: Path, file: Path) -> None:
        self.folder, self.file = folder, file
        files = meta.get("files")
        if files is not None and not (
            isinstance(files, dict)
            and all(isinstance(n, str) and _NAME.match(n) and n not in (".", "..")
                    and isinstance(h, str) and _SHA256.match(h) for n, h in files.items())
        ):
            raise Fields(meta, file).bad(
                "files", "an object of file names and their sha256 (64 hex digits)", files)
        self.record: dict[str, str] | None = files
        self.seen: dict[str, str] = {}

    def read(self, name: str, what: str) -> bytes:
        """The bytes of ``folder/name`` (a missing file is a ValueError naming ``what``)."""
        path = self.folder / name
        if not path.is_file():
            raise ValueError(f"{path}: {what} file missing")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the {what}: {exc}") from exc
        self.seen[name] = sha256(data)
        return data

    def check(self) -> None:
        """Raise ValueError unless every recorded file was read and matches its digest."""
        if self.record is None:
            return
        for name, digest in self.record.items():
            if name not in self.seen:
                if not (self.folder / name).is_file():
                    raise ValueError(f"{self.folder / name}: file missing (listed in {self.file})")
                self.seen[name] = sha256((self.folder / name).read_bytes())
            if self.seen[name] != digest:
                raise ValueError(
                    f"{self.folder}: {name} does not match the sha256 recorded in {self.file} "
                    "(the folder mixes files of different saves, or a file was changed); "
                    "save the model again"
                )


def write_model_folder(
    path: Any, files: dict[str, bytes], meta_file: str, meta: dict[str, Any],
    replaceable: Iterable[str],
) -> None:
    """Write a model folder as one unit: ``files`` and then ``meta`` (with ``"files"``, their
    sha256) as the JSON ``meta_file``, in a temporary folder that replaces ``path`` when all are
    written (`ni4c_learn.io.atomic_folder`); on any error or interrupt ``path`` is untouched.

    Raises
    ------
    ValueError
        ``path`` is a file or a link, or a folder holding files other than ``replaceable`` ones
        (they would be lost with the old folder).
    """
    path = Path(path)
    keep = set(replaceable) | set(files) | {meta_file}
    if path.is_dir() and not path.is_symlink():
        other = sorted(p.name for p in path.iterdir() if p.name not in keep)
        if other:
            raise ValueError(
                f"{path}: the folder holds files that are not part of this model "
                f"({other[:5]}{' ...' if len(other) > 5 else ''}); a save replaces the whole "
                "folder, so save to a new folder or to one holding only a model of this method"
            )
    record = {**meta, "files": {name: sha256(data) for name, data in files.items()}}
    with atomic_folder(path) as tmp:
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        atomic_write_json(tmp / meta_file, record, sort_keys=False)
