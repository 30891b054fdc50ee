"""The one artefact system: every data set, demo set, corpus, cached encoder and trained-weights file goes through it.

An artefact is one or more files plus a JSON **manifest** that names what they are, how they were made and their
SHA-256 checksums. The rules, the same for every kind:

- **written durably and last**: the files first, each with :func:`bench.core.records.atomic_write` (temporary file,
  fsync, rename), then the manifest; a manifest on disk therefore means a finished artefact, and a build killed
  half-way leaves files without a manifest, which :func:`state` reports as ``"incomplete"`` (never "built");
- **verified on load**: :func:`load_torch` / :func:`verify` compare checksums before anything is trusted, and a
  mismatch is an :class:`ArtifactError` naming the file, the expected and found checksums and the command that
  rebuilds it;
- **refusing politely**: a missing or incomplete artefact is an :class:`ArtifactError` with that command too.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable

from bench.core.records import atomic_write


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


def load_torch(path: str | os.PathLike, sha256: str | None, what: str, rebuild: str) -> Any:
    """The payload at ``path``, loaded only after its checksum matched ``sha256`` (nothing is unpickled before)."""
    import torch

    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"{what} is missing ({path}); produce it with: {rebuild}")
    verify(what, sha256_file(path), sha256, rebuild, path)
    return torch.load(path, weights_only=False, map_location="cpu")
