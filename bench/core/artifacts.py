"""The one artefact system: every data set, demo set, corpus, cached encoder and trained-weights file goes through it.

An artefact is one or more files plus a JSON **manifest** that names what they are, how they were made and their
SHA-256 checksums. The rules, the same for every kind:

- **written durably and last**: the files first, each with :func:`bench.core.records.atomic_write` (temporary file,
  fsync, rename) or built whole in a :func:`scratch_dir` and :func:`install`-ed over the old (fsynced, renamed),
  then the manifest (:func:`publish` does the three steps, removing the old manifest first); a manifest on disk
  therefore means a finished artefact, and a build killed half-way leaves files without a manifest, which
  :func:`state` reports as ``"incomplete"`` (never "built"). A manifest may also be committed to git ahead of its
  data (a fresh clone): then the data is missing and the state is ``"incomplete"`` too (:func:`describe` says
  which); a build makes it whole;
- **verified on load**: :func:`load_torch` / :func:`verify` compare checksums before anything is trusted, and a
  mismatch is an :class:`ArtifactError` naming the file, the expected and found checksums and the command that
  rebuilds it;
- **refusing politely**: a missing or incomplete artefact is an :class:`ArtifactError` with that command too.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

from bench.core.records import atomic_write, canonical, fsync_folder


DEFAULT_DATASETS_ROOT = Path(__file__).resolve().parents[2] / "datasets"  # <repo>/datasets


def dataset_root(root: str | os.PathLike | None = None) -> Path:
    """Where every task's built data lives: ``root`` when given, else ``$GCRL_DATASETS``, else ``<repo>/datasets``."""
    return Path(root) if root is not None else Path(os.environ.get("GCRL_DATASETS", DEFAULT_DATASETS_ROOT))


def manifest_path(name: str, root: str | os.PathLike | None = None) -> Path:
    """Where the manifest of data set ``name`` lives: ``<datasets>/manifests/<name>.json`` (every table's)."""
    return dataset_root(root) / "manifests" / f"{name}.json"


@contextlib.contextmanager
def minari_root(root: str | os.PathLike) -> Iterator[None]:
    """Minari reads and writes its datasets under ``$MINARI_DATASETS_PATH``: point it at ``root`` for the block."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


class ArtifactError(RuntimeError):
    """A missing, incomplete or tampered artefact; the message names the command that rebuilds it."""


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def sha256_bytes(*chunks: bytes) -> str:
    digest = hashlib.sha256()
    for chunk in chunks:
        digest.update(chunk)
    return digest.hexdigest()


def write_manifest(path: str | os.PathLike, manifest: dict) -> None:
    """The manifest, durably and atomically (sorted keys, so a rebuild of the same artefact writes the same text)."""
    atomic_write(path, lambda handle: handle.write(json.dumps(manifest, indent=2, sort_keys=True) + "\n"))


def read_manifest(path: str | os.PathLike, what: str, rebuild: str) -> dict:
    """The manifest at ``path``; missing or unreadable is an :class:`ArtifactError` naming ``rebuild``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ArtifactError(f"{what} is not built (no manifest at {path}); build it with: {rebuild}") from None
    except (OSError, ValueError) as error:
        raise ArtifactError(f"{what}: its manifest {path} is unreadable ({error}); rebuild it with: "
                            f"{rebuild}") from None


def state(manifest_path: str | os.PathLike, files: Iterable[str | os.PathLike]) -> str:
    """``"built"`` (manifest and every file there), ``"incomplete"`` (files without a manifest, or a manifest
    whose files are missing: a killed build) or ``"missing"`` (nothing there). Checksums are :func:`verify`'s job."""
    manifest = Path(manifest_path).exists()
    present = [Path(f).exists() for f in files]
    if manifest and all(present):
        return "built"
    if manifest or any(present):
        return "incomplete"
    return "missing"


def verify(what: str, found: str, expected: str | None, rebuild: str, where: str | os.PathLike = "") -> None:
    """Refuse ``what`` unless its checksum ``found`` equals the manifest's ``expected``."""
    if found != expected:
        at = f" at {where}" if where else ""
        raise ArtifactError(f"{what}{at} does not match its manifest (sha256 {found[:12]}…, manifest "
                            f"{str(expected)[:12]}…): the file is damaged or was edited; rebuild it with: {rebuild}")


def save_torch(path: str | os.PathLike, payload: Any) -> str:
    """``torch.save(payload)`` to ``path`` durably and atomically; returns the file's sha256."""
    import torch

    atomic_write(path, lambda handle: torch.save(payload, handle), binary=True)
    return sha256_file(path)


def save_kept_weights(path: str | os.PathLike, payload: Any, identity: dict) -> dict:
    """A finished run's weights at ``path``; on a full or read-only disk they go to the rescue folder
    (``bench.core.records.rescue``, named by ``identity``'s suite, method and column) instead of costing the run, with
    one line saying where and where to move them. Returns the record's ``weights`` entry: ``{"file", "sha256"}``
    and, when rescued, ``"rescued_at"`` (where :func:`kept_weights_path` finds them)."""
    from bench.core.records import DISK_ERRNOS, rescue, rescue_name

    path = Path(path)
    try:
        return {"file": path.name, "sha256": save_torch(path, payload)}
    except OSError as error:
        if error.errno not in DISK_ERRNOS:
            raise
        written: dict = {}
        target = rescue(rescue_name(identity, path), lambda at: written.update(sha256=save_torch(at, payload)))
        if target is None:
            raise
        note(f"warning: the weights of {path} could not be written ({error.strerror or error}); kept at {target}: "
             f"move them to {path} once there is room")
        return {"file": path.name, "sha256": written["sha256"], "rescued_at": str(target)}


def kept_weights_path(record_path: str | os.PathLike, kept: dict) -> Path:
    """Where a record's kept weights are: beside it, or where a full disk made them go (``rescued_at``) until they
    are moved beside it."""
    beside = Path(record_path).with_name(kept["file"])
    rescued = kept.get("rescued_at")
    return Path(rescued) if rescued and not beside.exists() and Path(rescued).exists() else beside


def load_torch(path: str | os.PathLike, sha256: str | None, what: str, rebuild: str) -> Any:
    """The payload at ``path``, loaded only after its checksum matched ``sha256`` (nothing is unpickled before), and
    only as plain data: tensors, numbers, strings, lists, dicts (``weights_only=True``). A checksum proves the file is
    the one its record names, not that either is trustworthy: a file holding any other object is refused unrun."""
    import pickle

    import torch

    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"{what} is missing ({path}); produce it with: {rebuild}")
    verify(what, sha256_file(path), sha256, rebuild, path)
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ArtifactError(f"{what} ({path}) holds more than tensors and plain data, refused without running it "
                            f"({first[:160]}); produce it again with: {rebuild}") from None


# ------------------------------------------------------------------------------------------------- build state
def describe(manifest_path: str | os.PathLike, files: Iterable[str | os.PathLike]) -> str:
    """What :func:`state` found, as a phrase that follows the artefact's name in a message ("dataset X is …")."""
    manifest_path, files = Path(manifest_path), [Path(f) for f in files]
    present = [f for f in files if f.exists()]
    absent = [f for f in files if not f.exists()]
    if manifest_path.exists():
        if not absent:
            return "is built"
        return f"is not built here (its manifest {manifest_path} is, but not {absent[0]})"
    if present:
        return f"is incomplete ({present[0]} is there without its manifest {manifest_path}: a build was interrupted)"
    return f"is not built (no manifest at {manifest_path})"


def require(what: str, manifest_path: str | os.PathLike, files: Iterable[str | os.PathLike], rebuild: str) -> dict:
    """The manifest of a built artefact; a missing or incomplete one is an :class:`ArtifactError` naming
    ``rebuild``. (The files' checksums are the caller's to :func:`verify`.)"""
    files = list(files)
    if state(manifest_path, files) != "built":
        raise ArtifactError(f"{what} {describe(manifest_path, files)}; build it with: {rebuild}")
    return read_manifest(manifest_path, what, rebuild)


# ------------------------------------------------------------------------------------------------- durable moves
def fsync_tree(path: str | os.PathLike) -> None:
    """fsync a file, or every file and folder under a directory (memmap files included), so that a rename that
    publishes them cannot land before their contents."""
    path = Path(path)
    if path.is_file():
        with open(path, "rb") as handle:
            os.fsync(handle.fileno())
        return
    for folder, _, names in os.walk(path):
        for name in names:
            with open(os.path.join(folder, name), "rb") as handle:
                os.fsync(handle.fileno())
        fsync_folder(Path(folder))


def discard(path: str | os.PathLike) -> None:
    """Remove a file (if there) and make the removal durable."""
    path = Path(path)
    if path.exists():
        path.unlink()
        fsync_folder(path.parent)


def _sibling(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.{kind}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sweep(path: Path) -> None:
    """Remove the scratch and set-aside siblings of ``path`` that processes no longer running left behind."""
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.(\d+)\.\d+\.(scratch|old)$")
    if not path.parent.is_dir():
        return
    for sibling in path.parent.iterdir():
        match = pattern.match(sibling.name)
        if match and not _alive(int(match.group(1))):
            shutil.rmtree(sibling, ignore_errors=True) if sibling.is_dir() else sibling.unlink(missing_ok=True)


def install(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Durably move a finished file or directory ``src`` over ``dst`` (same filesystem): its contents are fsynced
    first, an old ``dst`` is set aside and removed only once ``src`` is in place, so ``dst`` is at any moment
    either the old whole thing, absent, or the new whole thing — never a mixture or a half-written file."""
    src, dst = Path(src), Path(dst)
    fsync_tree(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if dst.is_dir() and src.is_dir():
        old = _sibling(dst, "old")
        os.rename(dst, old)
    os.replace(src, dst)
    fsync_folder(dst.parent)
    if src.parent != dst.parent:
        fsync_folder(src.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def scratch_dir(beside: str | os.PathLike) -> Iterator[Path]:
    """A fresh empty directory beside ``beside`` (hidden, same filesystem, so :func:`install` can rename what is
    built in it into place), removed on exit whatever happens. Scratch left by killed processes is removed first."""
    beside = Path(beside)
    beside.parent.mkdir(parents=True, exist_ok=True)
    _sweep(beside)
    scratch = _sibling(beside, "scratch")
    scratch.mkdir()
    try:
        yield scratch
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


@contextlib.contextmanager
def exclusive(path: str | os.PathLike) -> Iterator[None]:
    """An exclusive ``flock`` on ``.<name>.lock`` beside ``path`` for the block (released if the process dies): runs
    side by side that need the same cached artefact wait for the one building it instead of building it again."""
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


TIMING_KEYS = ("timing_s", "generation_steps_per_s")  # how long a build took, not what it built


def keep_recorded_timing(manifest_path: str | os.PathLike, manifest: dict) -> dict:
    """``manifest``, with the timing of the manifest already at ``manifest_path`` when everything else is equal: a
    rebuild of the same contents leaves a committed manifest byte-identical (build speed is ``make perf``'s job)."""
    try:
        old = json.loads(Path(manifest_path).read_text())
    except (OSError, ValueError):
        return manifest
    if not isinstance(old, dict) or any(k not in old for k in TIMING_KEYS if k in manifest):
        return manifest
    strip = lambda m: {k: v for k, v in m.items() if k not in TIMING_KEYS}  # noqa: E731
    if json.dumps(strip(old), sort_keys=True) != json.dumps(strip(canonical(manifest)), sort_keys=True):
        return manifest
    return dict(manifest, **{k: old[k] for k in TIMING_KEYS if k in manifest})


def publish(manifest_path: str | os.PathLike, manifest: dict, moves: dict) -> None:
    """Make a finished build the artefact, in the order that keeps :func:`state` honest: the old manifest goes
    first (from here a kill leaves files without a manifest: ``"incomplete"``), then each finished ``src`` of
    ``moves`` (``{src: dst}``) is :func:`install`-ed over its ``dst``, then the new manifest is written, last.
    A rebuild of the same contents keeps the recorded timing (:func:`keep_recorded_timing`)."""
    manifest = keep_recorded_timing(manifest_path, manifest)
    discard(manifest_path)
    for src, dst in moves.items():
        install(src, dst)
    write_manifest(manifest_path, manifest)


def note(message: str) -> None:
    """One line to stderr: what an ``ensure`` is about to (re)build, or a cache discarded as damaged."""
    print(message, file=sys.stderr, flush=True)
