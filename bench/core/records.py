"""Result records: the schema version, the config hash that identifies a run, atomic JSON writes, package versions.

Imports nothing heavy (no torch), so the runner and the reports can use it without loading the training stack.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import IO, Any, Callable

SCHEMA_VERSION = 3  # docs/interfaces.md; bump when a record's meaning changes (and add a migration: bench/core/migrate.py)
# how and where a run executes, not what it computes: left out of the hash (``inputs``: where the records of the runs
# it depends on lie, their config hashes are in ``needs``, which is hashed; the ``root`` / ``dir`` keys: where data
# and caches live, verified by checksum wherever they are)
EXECUTION_KEYS = ("threads", "inputs", "dataset.root", "data.root", "cache.dir")
# the room one run may need while it runs (record, kept weights, checkpoint, logs, picture), by profile: a smoke run
# writes kilobytes, a paper run's QRL checkpoint (20M parameters and Adam's moments) about 240 MB
RUN_DISK_BYTES = {"smoke": 4 * 2**20, "quick": 64 * 2**20, "paper": 512 * 2**20}
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES)  # a full, read-only or closed folder
VERSION_PACKAGES = ("torch", "torchrl", "tensordict", "gymnasium", "gymnasium-robotics", "mujoco", "minari", "numpy")


def canonical(obj: Any) -> Any:
    """The JSON round-trip of ``obj`` (tuples → lists, keys → str), which is what a record stores."""
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def config_hash(cfg: dict) -> str:
    """sha256 of the canonical resolved config without ``EXECUTION_KEYS`` (``--threads`` or another data folder
    alone reruns nothing)."""
    body = canonical(cfg)
    for dotted in EXECUTION_KEYS:
        *sections, leaf = dotted.split(".")
        node = body
        for key in sections:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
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


class RecordNotWritten(OSError):
    """A finished run's record could not be written where it belongs; it was printed and kept at ``kept``."""

    def __init__(self, message: str, kept: Path | None):
        super().__init__(message)
        self.kept = kept


def rescue_dirs() -> list[Path]:
    """Where a record that cannot be written at its place is kept instead (first that takes it)."""
    dirs = [Path(os.environ["BENCH_RESCUE_DIR"])] if os.environ.get("BENCH_RESCUE_DIR") else []
    return dirs + [Path(tempfile.gettempdir()) / "gcrl-bench-unwritten", Path.home() / ".cache" / "gcrl-bench-unwritten"]


def rescue(name: str, write: Callable[[Path], None]) -> Path | None:
    """``write(target)`` into the first of :func:`rescue_dirs` that takes it (``target`` = that folder / ``name``);
    where it went, or None when none did. What cannot be written where it belongs goes here instead of being lost."""
    for folder in rescue_dirs():
        target = folder / name
        try:
            write(target)
        except OSError:
            continue
        return target
    return None


def rescue_name(identity: dict, path: Path) -> str:
    """A rescued file's name: the run's suite, method and column before its own name, so that two runs' rescued
    files never share one."""
    return "-".join([*(str(identity[k]) for k in ("suite", "method", "column") if identity.get(k) is not None),
                     path.name])


def write_record(path: str | os.PathLike, record: dict, beside_existing: bool = True) -> Path:
    """Write a run's record; returns where it went. A failed one never replaces a record already at ``path`` (it
    goes beside it, as ``<name>.failed.json``) unless ``beside_existing`` is False (the runner re-stamping the
    record its job just wrote). A record that cannot be written (disk full, read-only) is not lost: it is printed
    in full on stderr and kept in the first of :func:`rescue_dirs` that takes it, and :class:`RecordNotWritten`
    names both places."""
    path = Path(path)
    if beside_existing and record.get("status") != "ok" and path.exists():
        path = path.with_name(path.stem + ".failed.json")
    try:
        write_json_atomic(path, record)
    except OSError as error:
        text = json.dumps(record, indent=1, default=str)
        print(f"--- the record of {path} could not be written ({error}); here it is in full:\n{text}\n---",
              file=sys.stderr)
        kept = rescue(rescue_name(record, path), lambda target: write_json_atomic(target, record))
        where = f"kept at {kept}" if kept else "printed above only (no rescue folder was writable)"
        raise RecordNotWritten(f"record {path} could not be written ({error}); {where}; move it to {path} "
                               f"once there is room", kept) from error
    return path


def check_writable(folder: str | os.PathLike, need_bytes: int = 0, what: str = "results folder") -> None:
    """Raise ``OSError`` with one line unless ``folder`` (created if missing) takes a durable file and has
    ``need_bytes`` free: the check made before any work starts, so a full disk or a read-only / misnamed
    destination fails at once rather than after training."""
    folder = Path(folder)
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        raise OSError(f"{what} {folder} cannot be made: {existing} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write(folder / ".write-probe", lambda handle: handle.write("probe\n"))
        (folder / ".write-probe").unlink()
    except OSError as error:
        raise OSError(f"{what} {folder} is not writable ({error.strerror or error})") from None
    free = shutil.disk_usage(folder).free
    if free < need_bytes:
        raise OSError(f"{what} {folder} has {free / 2**20:.0f} MiB free; this needs about {need_bytes / 2**20:.0f} "
                      f"MiB; free some space or pass another folder")


def code_version(root: str | os.PathLike | None = None) -> str:
    """The suite's code as one string: the git commit, plus a digest of uncommitted changes to the code
    (``bench``, ``algos``) when there are any; "unknown" outside a git checkout."""
    root = Path(root) if root else Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=20, check=True).stdout.strip()
        diff = subprocess.run(["git", "-C", str(root), "diff", "HEAD", "--", "bench", "algos"], capture_output=True,
                              timeout=20, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + (f"+{hashlib.sha256(diff).hexdigest()[:12]}" if diff else "")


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
