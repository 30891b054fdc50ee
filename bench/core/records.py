"""Result records: the schema version, the config hash that identifies a run, atomic JSON writes, package versions.

Imports nothing heavy (no torch), so the runner and the reports can use it without loading the training stack.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from importlib import metadata
from pathlib import Path
from typing import IO, Any, Callable

SCHEMA_VERSION = 2  # docs/interfaces.md; bump when a record's meaning changes (and add a migration: bench/core/migrate.py)
# how a run executes, not what it computes: left out of the hash (``inputs``: where the records of the runs it
# depends on lie; their config hashes are in ``needs``, which is hashed)
EXECUTION_KEYS = ("threads", "inputs")
VERSION_PACKAGES = ("torch", "torchrl", "tensordict", "gymnasium", "gymnasium-robotics", "mujoco", "minari", "numpy")


def canonical(obj: Any) -> Any:
    """The JSON round-trip of ``obj`` (tuples → lists, keys → str), which is what a record stores."""
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def config_hash(cfg: dict) -> str:
    """sha256 of the canonical resolved config without ``EXECUTION_KEYS`` (``--threads`` alone reruns nothing)."""
    body = {k: v for k, v in canonical(cfg).items() if k not in EXECUTION_KEYS}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def atomic_write(path: str | os.PathLike, write: Callable[[IO], None], binary: bool = False) -> None:
    """The suite's one durable write: ``write(handle)`` into a temporary file in the same folder, fsync, rename
    over ``path``, fsync the folder. A reader never sees a half-written file; on any error the temporary file is
    removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.tmp")
    try:
        with open(tmp, "wb" if binary else "w") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def fsync_folder(path: str | os.PathLike) -> None:
    """fsync a folder, so the renames in it are durable (a folder that cannot be opened: the rename is still
    atomic)."""
    try:
        folder = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(folder)
    except OSError:
        pass
    finally:
        os.close(folder)


def write_json_atomic(path: str | os.PathLike, payload: Any) -> None:
    """``payload`` as indented JSON at ``path``, written with :func:`atomic_write`."""
    atomic_write(path, lambda handle: json.dump(payload, handle, indent=1, default=str))


def write_record(path: str | os.PathLike, record: dict) -> Path:
    """Write a run's record; a failed one never replaces a record already at ``path`` (it goes beside it, as
    ``<name>.failed.json``). Returns where it went."""
    path = Path(path)
    if record.get("status") != "ok" and path.exists():
        path = path.with_name(path.stem + ".failed.json")
    write_json_atomic(path, record)
    return path


def read_record(path: str | os.PathLike) -> dict | None:
    """The record at ``path``, or None when missing, unparsable, partial or not a record."""
    try:
        with open(path) as handle:
            record = json.load(handle)
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not {"schema", "status"} <= record.keys():
        return None
    return record


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in VERSION_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "missing"
    return versions
