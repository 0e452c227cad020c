"""Where shards live: a local folder, or object storage (``s3://bucket/prefix``, any pyarrow.fs URI) through
pyarrow's own clients (:func:`filesystem`).

Credentials and endpoint come the way pyarrow and the AWS SDK read them: ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY`` (``AWS_SESSION_TOKEN``), ``AWS_DEFAULT_REGION`` / ``AWS_REGION``, ``~/.aws/credentials``
and ``~/.aws/config`` (``AWS_PROFILE``), ``AWS_ENDPOINT_URL`` for an S3-compatible store (MinIO, Ceph, ...), or the
URI's own query options (``s3://bucket/prefix?endpoint_override=host:9000&scheme=http&region=eu-west-1``).

Every remote operation goes through ``retry``: a transient failure (connection reset, 5xx such as 503 Slow
Down, time-outs) is retried with exponential backoff and counted in ``STATS``; a missing object or a refused
credential is not retried. pyarrow's client may retry some network errors itself first; what reaches this
layer is what is counted. Tuning: ``VISIONPAD_REMOTE_ATTEMPTS`` (default 6) and ``VISIONPAD_REMOTE_BACKOFF_S``
(first delay, default 0.5 s, doubling to at most 8 s, with jitter).

An S3 object appears only once its upload completes, so each object is whole or absent; prep uploads a
shard's tables, then its done-record, and ``index.json`` last.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import random
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from visionpad.io_utils import HASH_CHUNK_BYTES, create_tmp, fsync_dir, private_dir
from visionpad.safe_paths import redact
from visionpad.shards.errors import ShardError

logger = logging.getLogger(__name__)
DEFAULT_ATTEMPTS = 6
DEFAULT_BACKOFF_S = 0.5
MAX_BACKOFF_S = 8.0
# pyarrow reports every S3 failure as OSError; these name failures that another attempt cannot fix
PERMANENT_MARKERS = ("ACCESS_DENIED", "NO_SUCH_BUCKET", "NO_SUCH_KEY", "RESOURCE_NOT_FOUND", "INVALID_ACCESS_KEY_ID",
                     "SIGNATURE_DOES_NOT_MATCH", "HTTP response code: 403", "HTTP response code: 404")

# the query options of an s3:// URI, as pyarrow's S3FileSystem names them, with their types
S3_STR_OPTIONS = ("region", "scheme", "endpoint_override", "access_key", "secret_key", "session_token", "role_arn",
                  "session_name", "external_id", "tls_ca_file_path")
S3_BOOL_OPTIONS = ("allow_bucket_creation", "allow_bucket_deletion", "anonymous", "background_writes",
                   "force_virtual_addressing", "check_directory_existence_before_creation")
S3_FLOAT_OPTIONS = ("request_timeout", "connect_timeout")

STATS = {"retries": 0, "downloads": 0, "downloaded_bytes": 0, "uploads": 0, "uploaded_bytes": 0}


def filesystem(source: Path | str):
    """(pyarrow filesystem, root path without a trailing slash, is it local) of a folder or a URI (s3://...)."""
    source = str(source)
    if source.startswith("s3://"):
        fs, path = s3_filesystem(source)
        return fs, path, False
    if "://" in source:
        try:
            fs, path = pafs.FileSystem.from_uri(source)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError) as e:
            raise ShardError(f"{redact(source)}: not a usable filesystem URI ({str(e).splitlines()[0]})") from None
        return fs, path.rstrip("/"), isinstance(fs, pafs.LocalFileSystem)
    return pafs.LocalFileSystem(), source.rstrip("/"), True


def open_ipc_source(fs, path: str, size: int):
    """A random-access source for an Arrow IPC file: a memory map for a local file, and for a remote one a file
    whose reads are retried (:class:`RetryingFile`)."""
    if isinstance(fs, pafs.LocalFileSystem):
        return pa.memory_map(path, "r")
    return pa.PythonFile(RetryingFile(fs, path, size), mode="r")


def s3_filesystem(uri: str):
    """(pyarrow S3FileSystem, "bucket/prefix") for ``s3://bucket/prefix[?option=value&...]``. The SDK's own retries
    are turned off (one attempt per call) so that every transient error reaches ``retry``, which backs off and
    counts it; the endpoint comes from the URI, else ``AWS_ENDPOINT_URL_S3`` / ``AWS_ENDPOINT_URL``."""
    from urllib.parse import parse_qsl, urlsplit

    u = urlsplit(uri)
    if not u.netloc:
        raise ShardError(f"{redact(uri)}: an S3 URI names a bucket: s3://bucket/prefix")
    kw = {}
    for k, v in parse_qsl(u.query, keep_blank_values=True):
        if k in S3_STR_OPTIONS:
            kw[k] = v
        elif k in S3_BOOL_OPTIONS:
            kw[k] = v.lower() in ("1", "true", "yes")
        elif k in S3_FLOAT_OPTIONS:
            kw[k] = float(v)
        else:
            raise ShardError(f"{redact(uri)}: unknown S3 option {k!r} (known: "
                             f"{', '.join(S3_STR_OPTIONS + S3_BOOL_OPTIONS + S3_FLOAT_OPTIONS)})")
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint and "endpoint_override" not in kw:
        kw["endpoint_override"] = endpoint
    fs = pafs.S3FileSystem(retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=1), **kw)
    return fs, f"{u.netloc}{u.path}".rstrip("/")


def is_transient(e: BaseException) -> bool:
    if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    return isinstance(e, OSError) and not any(m in str(e) for m in PERMANENT_MARKERS)


def retry(what: str, fn):
    """``fn()``, retried on transient errors with exponential backoff (each retry counted in STATS)."""
    attempts = max(1, int(os.environ.get("VISIONPAD_REMOTE_ATTEMPTS", DEFAULT_ATTEMPTS)))
    backoff = float(os.environ.get("VISIONPAD_REMOTE_BACKOFF_S", DEFAULT_BACKOFF_S))
    for attempt in range(attempts):
        try:
            return fn()
        except OSError as e:
            if not is_transient(e) or attempt == attempts - 1:
                raise
            STATS["retries"] += 1
            delay = min(MAX_BACKOFF_S, backoff * 2 ** attempt) * random.uniform(0.5, 1.0)
            logger.warning("%s: %s; retry %d of %d in %.2f s", what, str(e).splitlines()[0][:200], attempt + 1,
                           attempts - 1, delay)
            time.sleep(delay)


def remote_error(path: str, e: OSError) -> ShardError:
    """One line for a remote failure that retries did not fix."""
    if isinstance(e, FileNotFoundError):
        return ShardError(f"{path}: object not found (listed in index.json)")
    return ShardError(f"{path}: {str(e).splitlines()[0][:300]}")


class RetryingFile(io.RawIOBase):
    """A seekable read-only file over a remote object whose every read is retried (and the connection reopened)
    on a transient error; wrapped in ``pa.PythonFile`` for the Arrow IPC reader."""

    def __init__(self, fs, path: str, size: int):
        super().__init__()
        self.fs, self.path, self.size, self.pos, self._f = fs, path, size, 0, None

    def readable(self):
        return True

    def seekable(self):
        return True

    def tell(self):
        return self.pos

    def seek(self, pos, whence=0):
        self.pos = {0: pos, 1: self.pos + pos, 2: self.size + pos}[whence]
        return self.pos

    def _read_at(self, pos: int, n: int) -> bytes:
        try:
            if self._f is None:
                self._f = self.fs.open_input_file(self.path)
            return self._f.read_at(n, pos)
        except OSError:
            self._f = None  # a fresh connection for the next attempt
            raise

    def read(self, n=-1):
        n = self.size - self.pos if n is None or n < 0 else min(n, self.size - self.pos)
        if n <= 0:
            return b""
        pos = self.pos
        data = retry(f"read {self.path}", lambda: self._read_at(pos, n))
        self.pos += len(data)
        return data

    def readinto(self, b):
        data = self.read(len(b))
        b[:len(data)] = data
        return len(data)

    def close(self):
        if self._f is not None:
            self._f.close()
            self._f = None
        super().close()


def remote_sha256(fs, path: str, size: int) -> str:
    """sha256 of a remote object, streamed in chunks (each chunk retried on its own)."""
    h = hashlib.sha256()
    f = RetryingFile(fs, path, size)
    try:
        while chunk := f.read(HASH_CHUNK_BYTES):
            h.update(chunk)
    finally:
        f.close()
    return h.hexdigest()


def download_to_cache(fs, path: str, record, cache_dir: Path | str) -> tuple[Path, bool]:
    """(the local copy of a remote shard file in ``cache_dir``, whether it was downloaded now). Named by its index
    sha256 (content-addressed: a changed remote file is a new entry, never a stale hit). Downloaded once (chunked,
    retried), hashed while written, fsynced and renamed into place; a copy whose bytes do not match is an error and
    is not kept, so a fresh download is already verified."""
    cache_dir = private_dir(cache_dir, "shard cache")  # a copy planted there would be memory-mapped
    dest = cache_dir / f"{record.sha256}.arrow"
    if dest.is_file() and not dest.is_symlink() and dest.stat().st_size == record.bytes:
        return dest, False
    fd, tmp = create_tmp(dest)
    h = hashlib.sha256()
    src = RetryingFile(fs, path, record.bytes)
    try:
        with os.fdopen(fd, "wb") as out:
            while chunk := src.read(HASH_CHUNK_BYTES):
                h.update(chunk)
                out.write(chunk)
            out.flush()
            os.fsync(out.fileno())
        if h.hexdigest() != record.sha256:
            raise ShardError(f"{path}: sha256 of the downloaded object does not match index.json (changed or corrupt)")
        os.replace(tmp, dest)
    except OSError as e:
        raise remote_error(path, e) from None
    finally:
        src.close()
        tmp.unlink(missing_ok=True)
    fsync_dir(cache_dir)
    STATS["downloads"] += 1
    STATS["downloaded_bytes"] += record.bytes
    return dest, True


def upload_file(fs, local: Path, path: str) -> None:
    """Upload one local file as one object, retried whole on a transient error; its size is checked after."""
    size = local.stat().st_size

    def put():
        with fs.open_output_stream(path) as out, open(local, "rb") as f:
            while chunk := f.read(HASH_CHUNK_BYTES):
                out.write(chunk)

    try:
        retry(f"upload {path}", put)
        info = retry(f"stat {path}", lambda: fs.get_file_info(path))
    except OSError as e:
        raise remote_error(path, e) from None
    if info.size != size:
        raise ShardError(f"{path}: {info.size} bytes on the store after upload, {size} expected")
    STATS["uploads"] += 1
    STATS["uploaded_bytes"] += size


def read_bytes(fs, path: str, max_bytes: int | None = None) -> bytes | None:
    """A small object's bytes, or None when it does not exist; ValueError, before reading, when it holds more than
    ``max_bytes``."""
    def get():
        try:
            with fs.open_input_stream(path) as f:
                if max_bytes is None:
                    return f.read()
                data = f.read(max_bytes + 1)
        except FileNotFoundError:
            return None
        if len(data) > max_bytes:
            raise ValueError(f"more than {max_bytes} bytes: not a file this toolkit wrote")
        return data
    return retry(f"read {path}", get)


def object_size(fs, path: str) -> int | None:
    """The size of the object ``path``, None when there is none."""
    info = retry("stat", lambda: fs.get_file_info(path))
    return info.size if info.type == pafs.FileType.File else None


def list_names(fs, root: str) -> list[str]:
    """Names of the objects directly under ``root`` (none when the prefix does not exist yet)."""
    infos = retry(f"list {root}", lambda: fs.get_file_info(pafs.FileSelector(root, allow_not_found=True)))
    return [i.base_name for i in infos if i.type == pafs.FileType.File]
