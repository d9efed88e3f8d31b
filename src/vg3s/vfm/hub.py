"""Official VFM weights by name: where each lives, download once, cache, verify (torch-free).

``vfm.weights`` accepts, besides a local path (file or Hugging Face ``save_pretrained`` folder):

* ``official`` -- the family's official file for the configured variant (:data:`SOURCES`,
  :mod:`vg3s.vfm.sources`);
* ``hf://ORG/REPO[@REVISION]/FILE`` -- a file of a Hugging Face repository (``FILE`` defaults to
  ``model.safetensors``), through ``huggingface_hub.hf_hub_download``: its cache (``HF_HOME`` /
  ``HF_HUB_CACHE``), its ETag checks, ``HF_ENDPOINT``, ``HF_TOKEN`` for gated repositories;
* ``https://...`` (or ``http://``) -- a plain URL, cached under ``$VG3S_CACHE_DIR/weights/url/HOST/PATH``
  (the query string, e.g. the signature of the DINOv3 links Meta e-mails, is not part of the name).

Plain URLs are fetched with ``huggingface_hub``'s ``http_get``: it resumes a cut connection with a
``Range`` request and checks the received size against ``Content-Length`` (``torch.hub.download_url_to_file``
would move a silently truncated file into place). The download goes to a temporary file beside the
destination and is renamed onto it only once complete; a file lock makes concurrent processes (DDP ranks)
wait for the one that downloads. ``huggingface_hub`` does the same for Hugging Face files.

Every file is verified before it is handed to the loader: against the sha256 that names it where there is
one (a Hugging Face LFS blob is named by its sha256, a torch-hub style ``name-<sha256 prefix>.pth`` by a
prefix), and against the sha256 recorded in :data:`LOCK_NAME` (beside the cache) the first time it was
verified. A mismatch moves the file aside (``...sha256-mismatch``); it is never loaded.

Environment: ``VG3S_OFFLINE=1`` or ``HF_HUB_OFFLINE=1`` use the cache only; ``VG3S_WEIGHTS_MIRROR=URL``
fetches the official plain-URL files from ``URL + their path`` (an internal mirror; ``HF_ENDPOINT`` does
this for Hugging Face files); ``VG3S_CACHE_DIR`` moves vg3s's cache.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from vg3s.errors import CheckpointError, ConfigError
from vg3s.fileio import atomic_write_text
from vg3s.system.host import cache_root
from vg3s.weights import sha256_of

from .sources import SOURCES, Source, default_variant, source_for, sources

__all__ = ["OFFICIAL", "LOCK_NAME", "Source", "SOURCES", "sources", "source_for", "default_variant", "is_remote",
           "resolve_weights", "fetch", "parse_hf", "cached_path", "lock_entries", "offline", "weights_dir"]

logger = logging.getLogger(__name__)

#: the ``vfm.weights`` value that asks for the official checkpoint of the configured variant
OFFICIAL = "official"
#: the sha256 lock file, in :func:`weights_dir`
LOCK_NAME = "weights.lock.json"
_TRUE = ("1", "true", "yes", "on")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_HASH_IN_NAME = re.compile(r"-([0-9a-f]{8,64})\.[A-Za-z]+$")  # torch hub's ``name-<sha256 prefix>.pth``
_HF_URI = re.compile(r"hf://(?P<repo>[\w.-]+/[\w.-]+)(?:@(?P<rev>[^/]+))?(?:/(?P<file>.+))?")


def is_remote(weights: str) -> bool:
    """Whether ``vfm.weights`` names something :func:`resolve_weights` downloads."""
    return weights == OFFICIAL or weights.startswith(("hf://", "https://", "http://"))


def resolve_weights(weights: str, family: str, variant: str) -> str:
    """A ``vfm.weights`` value as a local path: ``official`` / ``hf://`` / ``http(s)://`` are downloaded (once)
    and verified; anything else is returned unchanged (a local path, checked by the loader)."""
    if not is_remote(weights):
        return weights
    if weights == OFFICIAL:
        src = source_for(family, variant)
        assert src.uri is not None  # source_for raised otherwise
        return str(fetch(src.uri, name=src.family if variant == default_variant(family) else src.name,
                         official=True, page=src.page))
    return str(fetch(weights))


# --------------------------------------------------------------------------- environment and cache


def offline() -> bool:
    """``VG3S_OFFLINE`` or ``HF_HUB_OFFLINE`` is set: use the caches only (read at each call)."""
    return any(os.environ.get(k, "").strip().lower() in _TRUE for k in ("VG3S_OFFLINE", "HF_HUB_OFFLINE"))


def weights_dir() -> Path:
    """vg3s's weights cache, ``$VG3S_CACHE_DIR/weights`` (plain-URL files and :data:`LOCK_NAME`)."""
    return cache_root() / "weights"


def _hf_cache_dir() -> str | None:
    """``HF_HUB_CACHE`` / ``HF_HOME/hub`` read now (huggingface_hub reads them once, at import)."""
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return str(Path(os.environ["HF_HOME"]) / "hub")
    return None


def _url_path(url: str) -> Path:
    """Where a plain URL's file is cached: ``weights/url/HOST/PATH`` (no query string)."""
    parts = urlsplit(url)
    segments = [s for s in parts.path.split("/") if s and s not in (".", "..")]
    if not segments:
        raise ConfigError(f"vfm.weights={url!r}: the URL names no file")
    return weights_dir() / "url" / parts.netloc.replace(":", "_") / Path(*segments)


def _lock_key(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}{parts.path}"


def parse_hf(uri: str) -> tuple[str, str | None, str]:
    """``hf://ORG/REPO[@REVISION]/FILE`` -> ``(repo, revision or None, file)``; ``FILE`` defaults to
    ``model.safetensors``."""
    m = _HF_URI.fullmatch(uri)
    if m is None:
        raise ConfigError(f"vfm.weights={uri!r} is not of the form hf://ORG/REPO[@REVISION]/FILE "
                          "(e.g. hf://facebook/VGGT-1B/model.pt)")
    return m["repo"], m["rev"], m["file"] or "model.safetensors"


# --------------------------------------------------------------------------- the sha256 lock file


@contextmanager
def _file_lock(path: Path, what: str) -> Iterator[None]:
    """An inter-process lock on ``path`` (``path`` + ``.lock``); logs when it has to wait for another process."""
    from filelock import FileLock, Timeout

    path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(path) + ".lock")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        logger.info("waiting for another process that is %s", what)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def lock_entries() -> dict[str, dict[str, Any]]:
    """The lock file's entries, ``{source: {"sha256", "size", "path", "verified"}}`` (empty without one)."""
    path = weights_dir() / LOCK_NAME
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
        return dict(data["files"])
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"the weights lock file {path} is damaged ({type(e).__name__}: {e}); delete it (the "
                              "files are verified again and recorded anew)") from e


def _record(key: str, path: Path, sha: str) -> None:
    lock = weights_dir() / LOCK_NAME
    with _file_lock(lock, "updating the weights lock file"):
        entries = lock_entries()
        entries[key] = {"sha256": sha, "size": path.stat().st_size, "path": str(path),
                        "verified": time.strftime("%Y-%m-%dT%H:%M:%S")}
        atomic_write_text(lock, json.dumps({"format": 1, "files": dict(sorted(entries.items()))}, indent=1) + "\n")


def _move_aside(path: Path) -> Path:
    """Rename ``path`` (a link's target for a Hugging Face snapshot) to ``...sha256-mismatch``; return the new name."""
    real = path.resolve()
    aside = real.with_name(real.name + ".sha256-mismatch")
    os.replace(real, aside)
    return aside


def _verify(path: Path, key: str, name: str, expected: str | None = None) -> Path:
    """Check ``path`` against ``expected`` (a sha256 or a prefix of it) and the lock file, then record it.

    Raises:
        CheckpointError: a mismatch; the file has been moved aside and is not loaded.
    """
    sha = sha256_of(path)
    recorded = lock_entries().get(key)
    problem = None
    if expected and not sha.startswith(expected):
        problem = f"its sha256 {sha} does not match the {expected} its source names"
    elif recorded is not None and recorded.get("sha256") != sha:
        problem = (f"its sha256 {sha} differs from {recorded.get('sha256')}, recorded when it was first verified "
                   f"({recorded.get('verified')}) in {weights_dir() / LOCK_NAME}: the file was replaced or damaged")
    if problem:
        aside = _move_aside(path)
        raise CheckpointError(f"weights {key} ({path}): {problem}. It was moved aside to {aside} and not loaded; "
                              f"download it again with `python -m vg3s weights download {name}` (if you replaced "
                              f"the file on purpose, delete its entry in {LOCK_NAME})")
    if recorded is None or recorded.get("path") != str(path):
        _record(key, path, sha)
    return path


# --------------------------------------------------------------------------- downloading


def fetch(uri: str, *, name: str | None = None, official: bool = False, page: str = "") -> Path:
    """Download ``uri`` (``hf://`` or ``http(s)://``) unless cached, verify it, return its local path.

    Args:
        name: what ``python -m vg3s weights download`` takes to fetch it (errors name it; default ``uri``).
        official: ``uri`` is an official source: ``VG3S_WEIGHTS_MIRROR`` applies to a plain URL.
        page: the licence page, named when access is refused.
    """
    name = name or uri
    if uri.startswith("hf://"):
        return _fetch_hf(uri, name)
    if uri.startswith(("https://", "http://")):
        return _fetch_url(uri, name, official, page)
    raise ConfigError(f"vfm.weights={uri!r}: not a hf:// or http(s):// address")


def cached_path(uri: str) -> Path | None:
    """The cached file of ``uri`` without any network access, or ``None``."""
    if uri.startswith("hf://"):
        from huggingface_hub import try_to_load_from_cache

        repo, rev, file = parse_hf(uri)
        hit = try_to_load_from_cache(repo, file, cache_dir=_hf_cache_dir(), revision=rev)
        return Path(hit) if isinstance(hit, str) and Path(hit).is_file() else None
    path = _url_path(uri)
    return path if path.is_file() else None


def _no_network(what: str, name: str, reason: str) -> CheckpointError:
    return CheckpointError(f"{what} is not in the cache and {reason}. Run `python -m vg3s weights download {name}` on "
                           "a machine with network access (with the same VG3S_CACHE_DIR / HF_HOME, or copy the "
                           "cache over), then run this again")


def _disk_error(e: OSError, what: str, where: Path) -> CheckpointError:
    if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return CheckpointError(f"could not store {what} in {where} ({e.strerror}): free some space or point "
                               "VG3S_CACHE_DIR (HF_HOME for Hugging Face files) at a larger disk; nothing partial "
                               "was kept")
    return CheckpointError(f"could not download {what} ({type(e).__name__}: {e}); nothing partial was kept -- "
                           "run it again")


def _fetch_url(url: str, name: str, official: bool, page: str) -> Path:
    dest = _url_path(url)
    key = _lock_key(url)
    mirror = os.environ.get("VG3S_WEIGHTS_MIRROR", "").rstrip("/")
    src = mirror + urlsplit(url).path if official and mirror else url
    m = _HASH_IN_NAME.search(dest.name)
    expected = m.group(1) if m else None
    if dest.is_file():
        return _verify(dest, key, name, expected)
    if offline():
        raise _no_network(f"{key}", name, "vg3s is offline (VG3S_OFFLINE / HF_HUB_OFFLINE is set)")
    with _file_lock(dest, f"downloading {dest.name}"):
        if not dest.is_file():  # else another process downloaded it while this one waited
            _download(src, dest, name, page)
    return _verify(dest, key, name, expected)


def _download(src: str, dest: Path, name: str, page: str) -> None:
    """Stream ``src`` into a temporary file beside ``dest``, then rename it onto ``dest`` (caller holds the lock)."""
    from huggingface_hub.errors import HfHubHTTPError
    from huggingface_hub.file_download import http_get

    for stale in dest.parent.glob(f".{dest.name}.*.partial"):  # left by a killed process (we hold the lock)
        stale.unlink(missing_ok=True)
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}.partial")
    logger.info("downloading %s to %s", src, dest)
    try:
        with open(tmp, "wb") as f:
            http_get(src, f, displayed_filename=dest.name)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except HfHubHTTPError as e:
        raise _http_error(src, e.response.status_code, name, page) from None
    except OSError as e:  # disk full, size mismatch after a cut, connection refused
        if e.errno is None and "onsistency" in str(e):
            raise CheckpointError(f"the download of {src} ended early ({e}); nothing partial was kept -- run "
                                  "it again") from None
        raise _disk_error(e, src, dest.parent) from None
    except Exception as e:  # the HTTP client's connection errors are not OSErrors
        raise CheckpointError(f"could not download {src} ({type(e).__name__}: {e}); nothing partial was kept. Check "
                              f"the network and run it again, or run `python -m vg3s weights download {name}` on a "
                              "machine with network access and copy the cache (VG3S_CACHE_DIR)") from None
    finally:
        tmp.unlink(missing_ok=True)


def _http_error(src: str, status: int, name: str, page: str) -> CheckpointError:
    if status in (401, 403):
        where = f"accept the licence at {page} and use the link it gives you" if page else \
            "check that the link has not expired (signed links do) and that you accepted the licence"
        return CheckpointError(f"access to {src} was refused (HTTP {status}): {where}; for a gated Hugging Face "
                               "repository use vfm.weights=hf://ORG/REPO/FILE with HF_TOKEN set")
    if status == 404:
        known = ", ".join(s.uri for s in sources() if s.uri and not s.uri.startswith("hf://"))
        return CheckpointError(f"{src} does not exist (HTTP 404); check the address (official files: {known})")
    return CheckpointError(f"downloading {src} failed (HTTP {status}); try `python -m vg3s weights download {name}` "
                           "again later")


def _fetch_hf(uri: str, name: str) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        GatedRepoError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    repo, rev, file = parse_hf(uri)
    page = f"https://huggingface.co/{repo}"
    try:
        path = Path(hf_hub_download(repo, file, revision=rev, cache_dir=_hf_cache_dir(),
                                    endpoint=os.environ.get("HF_ENDPOINT") or None, local_files_only=offline()))
    except GatedRepoError as e:
        raise _hf_refused(uri, page, e.response.status_code if e.response is not None else 403) from None
    except RevisionNotFoundError:
        raise CheckpointError(f"{uri}: repository {repo} has no revision {rev!r}; use a branch, tag or commit of "
                              f"{page}") from None
    except RepositoryNotFoundError as e:
        code = e.response.status_code if e.response is not None else 404
        hint = "set HF_TOKEN if it is private or gated (after accepting its licence at the page), else check the name"
        raise CheckpointError(f"{uri}: Hugging Face repository {repo} was not found or refused access (HTTP {code}); "
                              f"{hint}") from None
    except (LocalEntryNotFoundError, OfflineModeIsEnabled) as e:
        cause = e.__cause__
        status = cause.response.status_code if isinstance(cause, HfHubHTTPError) and cause.response else None
        if status in (401, 403):
            raise _hf_refused(uri, page, status) from None
        reason = "vg3s is offline (VG3S_OFFLINE / HF_HUB_OFFLINE is set)" if offline() else \
            f"the Hub could not be reached ({type(e.__cause__ or e).__name__})"
        raise _no_network(f"{file} of {repo}", name, reason) from None
    except EntryNotFoundError:
        raise CheckpointError(f"{uri}: repository {repo} has no file {file!r}; it has: {_repo_files(repo, rev)}") \
            from None
    except HfHubHTTPError as e:
        code = e.response.status_code if e.response is not None else "?"
        if code in (401, 403):
            raise _hf_refused(uri, page, code) from None
        raise CheckpointError(f"{uri}: the download failed (HTTP {code}); try again later") from None
    except OSError as e:
        raise _disk_error(e, uri, Path(_hf_cache_dir() or "~/.cache/huggingface/hub")) from None
    blob = path.resolve().name
    parts = path.parts  # .../models--ORG--REPO/snapshots/<commit>/FILE: the lock is per commit
    commit = parts[parts.index("snapshots") + 1] if "snapshots" in parts else (rev or "main")
    key = f"hf://{repo}@{commit}/{file}"
    return _verify(path, key, name, blob if _SHA256.fullmatch(blob) else None)


def _hf_refused(uri: str, page: str, code: int) -> CheckpointError:
    return CheckpointError(f"{uri}: access refused (HTTP {code}): the repository is gated or private. Accept its "
                           f"licence at {page} (logged in), then set HF_TOKEN to a token of that account (or run "
                           "`hf auth login`)")


def _repo_files(repo: str, rev: str | None) -> str:
    """The repository's file names for a 'no such file' message (``unknown`` when they cannot be listed)."""
    from huggingface_hub import HfApi

    try:
        files = HfApi(endpoint=os.environ.get("HF_ENDPOINT") or None).list_repo_files(repo, revision=rev)
    except Exception as e:  # noqa: BLE001 - only for the message
        return f"(could not list them: {type(e).__name__})"
    return ", ".join(files) or "no files"

