"""Files of the Hugging Face Hub in the local Hugging Face cache: found there first, else
downloaded where allowed, else one ``OfflineError`` that says what to fetch and where to put it.

The cache is huggingface_hub's own (``HF_HUB_CACHE``, ``~/.cache/huggingface/hub``), laid out
as it lays it out, so weights fetched by ``hf download`` or by another program are found, and
weights fetched here serve them. Offline (``HF_HUB_OFFLINE``), nothing touches the network; online,
one metadata request without retries decides whether the Hub answers before anything is
downloaded: huggingface_hub, asked directly, would retry for a minute and print a stack of
warnings first. A download moves the process's progress mark (:mod:`clipmesh.liveness`) with
every chunk that arrives.

No torch: this is the transport that CLIP weights (``clip_models``), the diffusion prior
(``prior``) and diffusion models (``diffusion_models``, whole folders of a repo) share.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from typing import Any

from huggingface_hub import constants as hf_constants
from huggingface_hub import (
    get_hf_file_metadata,
    hf_hub_download,
    hf_hub_url,
    try_to_load_from_cache,
)
from huggingface_hub.errors import RemoteEntryNotFoundError
from huggingface_hub.file_download import repo_folder_name
from huggingface_hub.utils import tqdm as hub_tqdm

from .. import liveness

__all__ = [
    "HubUnreachable",
    "MarkedBar",
    "OfflineError",
    "cached_hub_file",
    "download_hub_file",
    "fetch_hub_file",
    "fetch_hub_folder",
    "hub_cache",
    "hub_endpoint",
    "offline_message",
    "offline_reason",
]

_logger = logging.getLogger(__name__)

# Seconds the single, retry-free metadata request may take before the Hub counts as unreachable.
PROBE_TIMEOUT_S = 10.0
# How the message names a repo of each type (huggingface_hub's repo_type values).
_REPO_KIND = {"model": "repo", "dataset": "dataset", "space": "Space"}


class OfflineError(RuntimeError):
    """The weights are not cached and cannot be fetched (offline, or the Hub is unreachable).

    The message names what was being loaded, the file to fetch and where to put it.
    """


class HubUnreachable(Exception):
    """The single probe of the Hub failed (no network, DNS, firewall, server)."""


def _is_true(value: str | None) -> bool:
    # huggingface_hub's own reading of its boolean environment variables.
    return (value or "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def offline_reason(offline: bool | None) -> str | None:
    """Why downloads are not allowed, or None if they are.

    ``offline``: True never downloads; None downloads unless HF_HUB_OFFLINE (or
    TRANSFORMERS_OFFLINE) is set; False downloads. The environment is read now, not at import:
    huggingface_hub reads HF_HUB_OFFLINE once when it is imported, and a process (or a test)
    may set it later.
    """
    if offline:
        return "offline=True"
    if offline is None:
        for var in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
            if _is_true(os.environ.get(var)):
                return f"{var}={os.environ[var]} is set"
        if hf_constants.HF_HUB_OFFLINE:
            return "HF_HUB_OFFLINE was set when huggingface_hub was imported"
    return None


def hub_cache(cache_dir: str | os.PathLike[str] | None) -> str:
    """The Hugging Face cache folder: ``cache_dir``, else ``HF_HUB_CACHE`` as the environment
    says it now, else huggingface_hub's (which it read from the environment at its import)."""
    if cache_dir is not None:
        return str(cache_dir)
    return os.environ.get("HF_HUB_CACHE") or str(hf_constants.HF_HUB_CACHE)


def hub_endpoint() -> str | None:
    """HF_ENDPOINT read now (huggingface_hub froze it at import): a mirror set later counts."""
    return os.environ.get("HF_ENDPOINT", "").rstrip("/") or None


def cached_hub_file(
    repo_id: str,
    candidates: Sequence[str],
    cache_dir: str | os.PathLike[str] | None,
    repo_type: str = "model",
) -> str | None:
    """Path of the first candidate already in the cache (its snapshot's link, where
    huggingface_hub put it); touches no network."""
    for filename in candidates:
        path = try_to_load_from_cache(
            repo_id, filename, cache_dir=hub_cache(cache_dir), repo_type=repo_type
        )
        if isinstance(path, str):  # else None (not cached) or _CACHED_NO_EXIST
            return path
    return None


class MarkedBar(hub_tqdm):
    """huggingface_hub's progress bar, its bytes also the process's progress mark
    (:mod:`clipmesh.liveness`), shown or not: a download moves the mark with every chunk that
    arrives (over HTTP every 10 MiB, huggingface_hub's chunk; over Xet more often)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bytes_so_far = int(kwargs.get("initial") or 0)
        liveness.mark(liveness.DOWNLOADING, self.bytes_so_far)

    def update(self, n: float | None = 1) -> bool | None:
        # Counted here: a bar that is not shown (no terminal) counts nothing itself.
        self.bytes_so_far += int(n or 0)
        liveness.mark(liveness.DOWNLOADING, self.bytes_so_far)
        return super().update(n)


def download_hub_file(
    repo_id: str,
    candidates: Sequence[str],
    cache_dir: str | os.PathLike[str] | None,
    *,
    repo_type: str = "model",
    library_name: str | None = None,
    library_version: str | None = None,
) -> str:
    """Download the first candidate that exists on the Hub into the cache; its path.

    One metadata request per candidate, without retries, decides first: on a dead network
    ``hf_hub_download`` alone would retry with backoff for about a minute per file and log each
    try. A missing file (404) moves on to the next candidate, as open_clip does. Raises
    ``HubUnreachable`` when the Hub does not answer, ``FileNotFoundError`` when no candidate
    exists there.
    """
    endpoint = hub_endpoint()
    for filename in candidates:
        url = hf_hub_url(repo_id, filename, repo_type=repo_type, endpoint=endpoint)
        try:
            get_hf_file_metadata(url, timeout=PROBE_TIMEOUT_S, retry_on_errors=False)
        except RemoteEntryNotFoundError:
            continue
        except Exception as error:  # connection, DNS, timeout, proxy, 5xx, gated repo, ...
            raise HubUnreachable(f"{type(error).__name__}: {error}") from None
        kind = _REPO_KIND.get(repo_type, repo_type)
        _logger.info("Downloading %s from the Hugging Face Hub %s %s", filename, kind, repo_id)
        return hf_hub_download(
            repo_id,
            filename,
            repo_type=repo_type,
            cache_dir=hub_cache(cache_dir),
            endpoint=endpoint,
            library_name=library_name,
            library_version=library_version,
            tqdm_class=MarkedBar,
        )
    raise FileNotFoundError(
        f"None of {list(candidates)} exist in the Hugging Face Hub {repo_type} {repo_id}"
    )


def offline_message(
    what: str,
    files: Sequence[tuple[str, Sequence[str]]],
    cache_dir: str | os.PathLike[str] | None,
    reason: str,
    hint: str,
    repo_type: str = "model",
) -> str:
    """One message: what is missing, why it cannot be fetched, the file(s), where they go.

    ``files``: (repo id, candidate names) per file needed, all of ``repo_type``, or
    ("", [url]) for a plain URL (open_clip fetches those into a flat folder, ``cache_dir`` or
    ``~/.cache/clip``). ``hint``: the last line, another way to give the file.
    """
    cache = hub_cache(cache_dir)
    lines = [
        f"Cannot load {what}: the weights are not in the local cache and cannot be downloaded "
        f"({reason})."
    ]
    type_flag = "" if repo_type == "model" else f" --repo-type {repo_type}"
    for repo_id, candidates in files:
        if not repo_id:
            url = candidates[0]
            folder = cache_dir if cache_dir is not None else os.path.expanduser("~/.cache/clip")
            lines.append(f"Fetch {url}")
            lines.append(f"and put it at {os.path.join(folder, os.path.basename(url))!r}.")
            continue
        first, others = candidates[0], candidates[1:]
        alternatives = "".join(f" (or {name!r})" for name in others)
        kind = _REPO_KIND.get(repo_type, repo_type)
        folder = repo_folder_name(repo_id=repo_id, repo_type=repo_type)
        lines += [
            f"Fetch the file {first!r}{alternatives} of the Hugging Face Hub {kind} {repo_id!r},",
            f"    {hf_hub_url(repo_id, first, repo_type=repo_type, endpoint=hub_endpoint())}",
            f"and put it into the Hugging Face cache {cache!r}: where there is internet, run",
            f"    hf download {repo_id} {first}{type_flag} --cache-dir {cache}",
            f"  (on another machine, then copy its folder {folder!r} into {cache!r} here).",
        ]
    lines.append(hint)
    return "\n".join(lines)


def fetch_hub_file(
    what: str,
    repo_id: str,
    candidates: Sequence[str],
    *,
    hint: str,
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
    repo_type: str = "model",
    library_name: str | None = None,
    library_version: str | None = None,
) -> str:
    """Local path of the first candidate file: from the cache, else downloaded where allowed.

    ``what`` names the thing loaded in the message ("the diffusion prior 'paper'"); ``hint``
    is the message's last line. ``offline`` as in ``offline_reason``. Raises ``OfflineError``
    when the file is not cached and cannot be fetched, at once and before anything is written.
    """
    path = cached_hub_file(repo_id, candidates, cache_dir, repo_type)
    if path is not None:
        return path
    reason = offline_reason(offline)
    if reason is None:
        try:
            return download_hub_file(
                repo_id,
                candidates,
                cache_dir,
                repo_type=repo_type,
                library_name=library_name,
                library_version=library_version,
            )
        except HubUnreachable as error:
            reason = f"the Hugging Face Hub could not be reached: {error}"
    files = [(repo_id, candidates)]
    raise OfflineError(offline_message(what, files, cache_dir, reason, hint, repo_type))


def fetch_hub_folder(
    what: str,
    repo_id: str,
    patterns: Sequence[str],
    *,
    hint: str,
    cache_dir: str | os.PathLike[str] | None = None,
    offline: bool | None = None,
) -> str:
    """Local snapshot folder of the files of model repo ``repo_id`` that match ``patterns``
    (huggingface_hub's glob patterns): from the cache when it holds them, else downloaded
    where allowed. ``what``, ``hint`` and ``offline`` as for ``fetch_hub_file``; one
    retry-free probe of the repo's ``model_index.json`` decides whether the Hub answers.
    Raises ``OfflineError`` when the files are not cached and cannot be fetched."""
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    cache = hub_cache(cache_dir)
    try:
        return snapshot_download(
            repo_id, cache_dir=cache, allow_patterns=list(patterns), local_files_only=True
        )
    except LocalEntryNotFoundError:
        pass
    reason = offline_reason(offline)
    if reason is None:
        endpoint = hub_endpoint()
        url = hf_hub_url(repo_id, "model_index.json", endpoint=endpoint)
        try:
            get_hf_file_metadata(url, timeout=PROBE_TIMEOUT_S, retry_on_errors=False)
        except Exception as error:  # connection, DNS, timeout, 404, gated repo, ...
            reason = f"the Hugging Face Hub could not be reached: {type(error).__name__}: {error}"
        else:
            _logger.info("Downloading %s from the Hugging Face Hub repo %s", what, repo_id)
            return snapshot_download(
                repo_id,
                cache_dir=cache,
                allow_patterns=list(patterns),
                endpoint=endpoint,
                library_name="clipmesh",
                tqdm_class=MarkedBar,
            )
    include = " ".join(f"--include {pattern!r}" for pattern in patterns)
    folder = repo_folder_name(repo_id=repo_id, repo_type="model")
    lines = [
        f"Cannot load {what}: its files are not in the local cache and cannot be downloaded "
        f"({reason}).",
        f"Fetch the files of the Hugging Face Hub repo {repo_id!r},",
        f"    {hub_endpoint() or hf_constants.ENDPOINT}/{repo_id}",
        f"into the Hugging Face cache {cache!r}: where there is internet, run",
        f"    hf download {repo_id} {include} --cache-dir {cache}",
        f"  (on another machine, then copy its folder {folder!r} into {cache!r} here).",
        hint,
    ]
    raise OfflineError("\n".join(lines))
