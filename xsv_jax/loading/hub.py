"""Released weights by name: ``load_pretrained("lch01/StreamVGGT")``, ``--checkpoint hf:lch01/StreamVGGT``.

A hub checkpoint is fetched with ``huggingface_hub.hf_hub_download`` (the ``hub`` extra) into
the Hugging Face cache, then converted **once** into this project's cache::

    $XSV_CACHE/converted/<sha256 of the downloaded file>/{params.safetensors, config.json, report.json}

(``XSV_CACHE`` defaults to ``~/.cache/xsv_jax``). Later loads of the same file read that
directory and never convert again. The whole checkpoint is converted (no head skipped), so one
cached directory serves every ``skip``; the config is the caller's, else the released
StreamVGGT architecture (the same for VGGT-1B).

Names:

* ``hf:OWNER/NAME`` or ``hf:OWNER/NAME/PATH/IN/REPO`` (any repository; the file defaults to the
  one of :data:`KNOWN_REPOS`, which must then list the repository);
* a bare ``OWNER/NAME`` listed in :data:`KNOWN_REPOS` that is not an existing local path.

Offline use follows the hub's own switches, read when the download is asked for:
``HF_HUB_OFFLINE=1`` (or ``local_files_only=True``) only looks in the cache, and
``HF_HUB_CACHE`` names the cache. A file that cannot be had raises
:class:`HubCheckpointNotFoundError`: one line naming the id and saying how to fetch it.
"""

from __future__ import annotations

import os
import pathlib
import re
from typing import NamedTuple, Optional, Union

from xsv_jax.loading.converted import PARAMS_FILE, convert_checkpoint, sha256_of
from xsv_jax.loading.errors import CheckpointError, CheckpointNotFoundError
from xsv_jax.model.config import ModelConfig

__all__ = [
    "CACHE_ENV",
    "HUB_PREFIX",
    "KNOWN_REPOS",
    "HubCheckpointNotFoundError",
    "HubUnavailableError",
    "HubSpec",
    "cache_root",
    "converted_dir",
    "download",
    "file_sha256",
    "is_hub_spec",
    "load_from_hub",
    "parse_hub_spec",
]

HUB_PREFIX = "hf:"
CACHE_ENV = "XSV_CACHE"
DEFAULT_CACHE = "~/.cache/xsv_jax"
KNOWN_REPOS = {
    # repository id: the checkpoint file in it (the names the reference code and README use)
    "lch01/StreamVGGT": "checkpoints.pth",  # StreamVGGT, causal streaming
    "facebook/VGGT-1B": "model.pt",  # VGGT, its teacher: forward(..., causal=False)
}
_REPO_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*")
_SHA256 = re.compile(r"[0-9a-f]{64}")

PathLike = Union[str, os.PathLike]


class HubCheckpointNotFoundError(CheckpointNotFoundError):
    """A hub checkpoint that is neither in the local cache nor downloadable (one line)."""


class HubUnavailableError(CheckpointError):
    """A hub name was given but ``huggingface_hub`` is not installed."""


class HubSpec(NamedTuple):
    """A checkpoint on the hub: ``repo_id`` (``OWNER/NAME``) and ``filename`` (its path in the repository)."""

    repo_id: str
    filename: str

    def __str__(self) -> str:
        return f"{HUB_PREFIX}{self.repo_id}/{self.filename}"


def is_hub_spec(path: object) -> bool:
    """Whether ``path`` names a hub checkpoint: ``hf:...``, or a :data:`KNOWN_REPOS` id that is
    not an existing local path."""
    if not isinstance(path, str):
        return False
    if path.startswith(HUB_PREFIX):
        return True
    return path in KNOWN_REPOS and not os.path.exists(path)


def parse_hub_spec(spec: str) -> HubSpec:
    """``"hf:OWNER/NAME[/FILE]"`` or a known ``"OWNER/NAME"`` -> :class:`HubSpec`.

    Raises :class:`HubCheckpointNotFoundError` for a malformed name, or for a repository
    outside :data:`KNOWN_REPOS` given without its file.
    """
    text = spec[len(HUB_PREFIX) :] if spec.startswith(HUB_PREFIX) else spec
    parts = text.strip("/").split("/")
    repo_id, filename = "/".join(parts[:2]), "/".join(parts[2:])
    if not _REPO_ID.fullmatch(repo_id) or ".." in parts:
        raise HubCheckpointNotFoundError(
            f"{spec!r} is not a hub name: use {HUB_PREFIX}OWNER/NAME or {HUB_PREFIX}OWNER/NAME/FILE"
        )
    if not filename:
        if repo_id not in KNOWN_REPOS:
            raise HubCheckpointNotFoundError(
                f"no default checkpoint file for {repo_id} (known: {', '.join(KNOWN_REPOS)}): name the "
                f"file, {HUB_PREFIX}{repo_id}/FILE"
            )
        filename = KNOWN_REPOS[repo_id]
    return HubSpec(repo_id, filename)


def cache_root() -> pathlib.Path:
    """This project's cache: ``$XSV_CACHE``, default ``~/.cache/xsv_jax``."""
    return pathlib.Path(os.environ.get(CACHE_ENV) or DEFAULT_CACHE).expanduser()


def converted_dir(sha256: str, root: Optional[PathLike] = None) -> pathlib.Path:
    """The converted directory of the checkpoint whose content has this sha256."""
    if not _SHA256.fullmatch(sha256):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return pathlib.Path(root if root is not None else cache_root()) / "converted" / sha256


def file_sha256(path: PathLike) -> str:
    """The sha256 of a downloaded file.

    A file of the hub cache is a link ``snapshots/<commit>/<file> -> ../../blobs/<sha256>``
    for LFS files (every checkpoint): the blob's name is read then, without hashing
    gigabytes; anything else is hashed.
    """
    p = pathlib.Path(path)
    if p.is_symlink():
        target = p.parent / os.readlink(p)
        if target.parent.name == "blobs" and _SHA256.fullmatch(target.name) and target.is_file():
            return target.name
    return sha256_of(p)


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _fetch_hint(spec: HubSpec) -> str:
    return (
        f"fetch it where the network is reachable with `hf download {spec.repo_id} {spec.filename}` "
        f"(older huggingface_hub: `huggingface-cli download`), or point HF_HUB_CACHE at a cache that holds it"
    )


def download(
    spec: HubSpec,
    *,
    revision: Optional[str] = None,
    cache_dir: Optional[PathLike] = None,
    local_files_only: Optional[bool] = None,
) -> pathlib.Path:
    """The local path of ``spec``'s file, downloaded into the Hugging Face cache if needed.

    ``cache_dir`` defaults to ``$HF_HUB_CACHE`` (else the hub's default) and
    ``local_files_only`` to ``$HF_HUB_OFFLINE``, both read now. Every failure is a
    :class:`HubCheckpointNotFoundError` of one line (or :class:`HubUnavailableError`).
    """
    try:
        from huggingface_hub import hf_hub_download
    except ImportError:
        raise HubUnavailableError(
            f"{spec} needs huggingface_hub: pip install 'huggingface_hub>=0.20' (the hub extra)"
        ) from None
    if local_files_only is None:
        local_files_only = _env_flag("HF_HUB_OFFLINE")
    if cache_dir is None:
        cache_dir = os.environ.get("HF_HUB_CACHE") or None
    try:
        path = hf_hub_download(
            spec.repo_id, spec.filename, revision=revision, cache_dir=cache_dir, local_files_only=local_files_only
        )
    except Exception as err:
        raise HubCheckpointNotFoundError(_download_error(spec, revision, err, local_files_only)) from None
    return pathlib.Path(path)


def _download_error(spec: HubSpec, revision: Optional[str], err: Exception, offline: bool) -> str:
    """One line for a failed ``hf_hub_download``."""
    names = {c.__name__ for c in type(err).__mro__}
    at = f" at revision {revision}" if revision else ""
    if "LocalEntryNotFoundError" in names or "OfflineModeIsEnabled" in names or offline:
        why = (
            "is not in the local Hugging Face cache and downloading is off (HF_HUB_OFFLINE / local_files_only)"
            if offline
            else "is not in the local Hugging Face cache and could not be downloaded"
        )
        return f"{spec}{at} {why}; {_fetch_hint(spec)}"
    if "GatedRepoError" in names:
        return f"{spec}: the repository {spec.repo_id} is gated; accept its terms and log in (`hf auth login`)"
    if "RepositoryNotFoundError" in names:
        return f"{spec}: no repository {spec.repo_id} on the hub (or it is private: log in with `hf auth login`)"
    if "RevisionNotFoundError" in names:
        return f"{spec}: the repository {spec.repo_id} has no revision {revision}"
    if "EntryNotFoundError" in names:
        return f"{spec}: the repository {spec.repo_id} has no file {spec.filename}{at}"
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return f"{spec}{at} could not be downloaded ({type(err).__name__}: {first}); {_fetch_hint(spec)}"


def load_from_hub(
    spec: Union[str, HubSpec],
    config: Optional[ModelConfig] = None,
    *,
    strict: bool = True,
    revision: Optional[str] = None,
    cache_dir: Optional[PathLike] = None,
    local_files_only: Optional[bool] = None,
    root: Optional[PathLike] = None,
    progress: bool = False,
) -> pathlib.Path:
    """The converted directory of a hub checkpoint, downloading and converting only what is missing.

    Args:
      spec: a hub name (see :func:`parse_hub_spec`) or a :class:`HubSpec`.
      config: the architecture to convert to (default: the released StreamVGGT's); only used
        when the directory does not exist yet.
      strict, progress: as :func:`~xsv_jax.loading.converted.convert_checkpoint`.
      revision, cache_dir, local_files_only: as :func:`download`.
      root: this project's cache (default :func:`cache_root`).
    Returns:
      ``root/converted/<sha256>``, holding ``params.safetensors`` and ``config.json``.
    """
    if not isinstance(spec, HubSpec):
        spec = parse_hub_spec(spec)
    path = download(spec, revision=revision, cache_dir=cache_dir, local_files_only=local_files_only)
    out = converted_dir(file_sha256(path), root)
    if (out / PARAMS_FILE).is_file():
        return out
    try:
        convert_checkpoint(path, out, config, strict=strict, progress=progress)
    except OSError:  # e.g. FileExistsError: another process converted the same file meanwhile
        if not (out / PARAMS_FILE).is_file():
            raise
    return out
