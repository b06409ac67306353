"""Frame arrays in an S3 bucket for the cluster backend (``DSMLOC_OBJECT_STORE=s3://bucket/prefix``;
``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY`` say where and who).

Keys under the prefix::

    scenes/<scene>/frames/<uid>.npz          one object per frame: feats, xyz (+ keypoints), uncompressed
    scenes/<scene>/index/<version>.faiss     the derived retrieval index of that scene version
    uploads/<job>                            an import's archive until a replica has run it

An object PUT is atomic (whole or absent), and the row that makes a frame exist is inserted after it,
so a frame is all-or-nothing across replicas as it is on one disk. An object no row names (a writer
killed between the two steps) is invisible, and :meth:`S3Blobs.sweep` removes it once it is older than
``orphan_age_s`` (younger ones may be a live writer's).

Each replica keeps the frames it reads in a bounded local cache (:class:`FrameCache`): the object of a
uid never changes (a re-triangulated frame is a new object under a new uid, which its row then names),
so a cached copy is never stale and needs no invalidation.
"""
from __future__ import annotations

import io
import logging
import os
import shutil
import threading
import time
import uuid
import zipfile
from collections import OrderedDict
from contextlib import nullcontext
from pathlib import Path

import faiss
import numpy as np
from urllib.parse import urlparse

from pipeline.errors import DamagedSceneError

from .backends import FRAME_FILES, StoreUnavailable, load_npy, remove_folder

log = logging.getLogger("dsmloc.store")
CACHE_BYTES = 2 * 2 ** 30
"""Default local frame cache per replica (DSMLOC_CACHE_BYTES): ~2300 frames of 0.9 MB."""
ORPHAN_AGE_S = 3600.0


class FrameCache:
    """Frames fetched from the object store, as ``<root>/<uid>/*.npy`` folders (memory-mapped by the
    readers like the embedded store's). Bounded by ``max_bytes`` of files; least recently used
    frames are evicted first. The recency order is this process's; on start it is rebuilt from the
    folders' modification times. A frame larger than the whole budget is still served (and evicted
    by the next one)."""

    def __init__(self, root: Path, max_bytes: int):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lru: OrderedDict[str, int] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0
        found = []
        for d in self.root.iterdir():
            if d.name.startswith("."):          # a fetch a crash interrupted
                shutil.rmtree(d, ignore_errors=True)
            elif d.is_dir():
                found.append((d.stat().st_mtime, d.name, sum(f.stat().st_size for f in d.iterdir())))
        for _, uid, size in sorted(found):
            self._lru[uid] = size
        with self._lock:
            self._evict(keep=None)

    @property
    def bytes(self) -> int:
        return sum(self._lru.values())

    def __contains__(self, uid: str) -> bool:
        return uid in self._lru

    def get(self, uid: str, fetch) -> Path:
        """The frame's folder; ``fetch()`` (the object's bytes) is called, outside the lock, on a miss."""
        path = self.root / uid
        with self._lock:
            if uid in self._lru and path.is_dir():
                self._lru.move_to_end(uid)
                self.hits += 1
                return path
        self.misses += 1
        return self.add(uid, fetch())

    def add(self, uid: str, data: bytes) -> Path:
        """Keep a frame object's bytes (a fetched one, or one this replica has just written)."""
        path = self.root / uid
        tmp = self.root / f".{uid}.{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as z:
                names = z.namelist()
                if not names or not set(names) <= FRAME_FILES:
                    raise DamagedSceneError(f"frame object {uid} holds {names}, not a frame's arrays")
                z.extractall(tmp)
        except zipfile.BadZipFile as e:
            shutil.rmtree(tmp, ignore_errors=True)
            raise DamagedSceneError(f"frame object {uid} is unreadable ({e})") from e
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        size = sum(f.stat().st_size for f in tmp.iterdir())
        with self._lock:
            try:
                os.replace(tmp, path)           # atomic; a concurrent fetch of the same frame lost the race
            except OSError:
                shutil.rmtree(tmp, ignore_errors=True)
            self._lru[uid] = size
            self._lru.move_to_end(uid)
            self._evict(keep=uid)
        return path

    def arrays(self, uid: str, fetch) -> dict[str, np.ndarray]:
        """The frame's arrays read whole (a rewrite's source), by file name. Read under the lock that
        eviction takes, so that no other thread's fetch removes the folder halfway and leaves a frame
        rewritten without some of its arrays; from the object itself where the frame was evicted
        before the lock was taken (only a cache smaller than two frames evicts the newest one)."""
        path = self.get(uid, fetch)
        with self._lock:
            if uid in self._lru and path.is_dir():
                return {p.name: load_npy(p) for p in path.glob("*.npy")}
        with np.load(io.BytesIO(fetch())) as z:
            return {f"{name}.npy": z[name] for name in z.files}

    def drop(self, uid: str) -> None:
        with self._lock:
            self._lru.pop(uid, None)
            remove_folder(self.root / uid)

    def _evict(self, keep: str | None) -> None:
        total = sum(self._lru.values())
        for uid in list(self._lru):
            if total <= self.max_bytes:
                break
            if uid == keep:
                continue
            total -= self._lru.pop(uid)
            # readers that memory-mapped these files keep their mappings (unlink, not truncate)
            remove_folder(self.root / uid)


def _frame_object(arrays: dict[str, np.ndarray]) -> bytes:
    """A frame's arrays as one uncompressed ``.npz`` (its members the ``.npy`` files of a folder)."""
    buf = io.BytesIO()
    np.savez(buf, **{name.removesuffix(".npy"): a for name, a in arrays.items()})
    return buf.getvalue()


def _unavailable(e: Exception) -> StoreUnavailable:
    return StoreUnavailable(f"object store unavailable: {type(e).__name__}: {str(e)[:200]}")


class S3Blobs:
    """The cluster backend's :class:`scene_store.backends.Blobs`."""

    shared = True             # other hosts read and write the same bucket
    index_on_append = False   # an index PUT per added frame would be O(n^2) bytes; readers build it per version

    def __init__(self, url: str, cache_dir: Path, cache_bytes: int = CACHE_BYTES, timeout_s: float = 5.0,
                 orphan_age_s: float = ORPHAN_AGE_S):
        import boto3
        from botocore.config import Config

        u = urlparse(url)
        if u.scheme != "s3" or not u.netloc:
            raise ValueError(f"DSMLOC_OBJECT_STORE must look like s3://bucket/prefix, got {url!r}")
        self.bucket = u.netloc
        self.prefix = u.path.strip("/") + "/" if u.path.strip("/") else ""
        self.orphan_age_s = orphan_age_s
        self.s3 = boto3.client(
            "s3", endpoint_url=os.environ.get("AWS_ENDPOINT_URL") or None,
            region_name=os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1",
            config=Config(connect_timeout=timeout_s, read_timeout=timeout_s,
                          retries={"max_attempts": 2, "mode": "standard"}, s3={"addressing_style": "path"}))
        self.cache = FrameCache(Path(cache_dir), cache_bytes)
        try:
            self._ensure_bucket()
        except StoreUnavailable as e:   # start anyway: reads of cached frames and all metadata still serve
            log.warning("object store unreachable at start: %s", e)

    # -- plumbing ---------------------------------------------------------------------------
    def _call(self, op: str, **kw):
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return getattr(self.s3, op)(Bucket=self.bucket, **kw)
        except ClientError as e:
            status = e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0)
            if status >= 500 or status == 0:
                raise _unavailable(e) from e
            raise
        except BotoCoreError as e:   # connection refused, timeouts, DNS: the server is not there
            raise _unavailable(e) from e

    def _ensure_bucket(self) -> None:
        from botocore.exceptions import ClientError

        try:
            self._call("head_bucket")
        except ClientError as e:
            if e.response["Error"]["Code"] not in ("404", "NoSuchBucket", "NotFound"):
                raise
            try:
                self._call("create_bucket")
            except ClientError as e2:
                if e2.response["Error"]["Code"] not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                    raise

    def key(self, *parts: str) -> str:
        return self.prefix + "/".join(parts)

    def _frame_key(self, scene_id: str, uid: str) -> str:
        return self.key("scenes", scene_id, "frames", f"{uid}.npz")

    def put(self, key: str, data: bytes) -> None:
        self._call("put_object", Key=key, Body=data)

    def get(self, key: str) -> bytes | None:
        """The object's bytes, or None when there is no such object."""
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            body = self._call("get_object", Key=key)["Body"]
            return body.read()
        except ClientError as e:
            if e.response["Error"]["Code"] in ("NoSuchKey", "404"):
                return None
            raise
        except BotoCoreError as e:    # a connection lost while reading the body
            raise _unavailable(e) from e

    def delete(self, key: str) -> None:
        self._call("delete_object", Key=key)

    def listing(self, prefix: str):
        """(key, age in seconds) of every object under ``prefix``, paged."""
        token = None
        now = time.time()
        while True:
            page = self._call("list_objects_v2", Prefix=prefix, **({"ContinuationToken": token} if token else {}))
            for o in page.get("Contents", []):
                yield o["Key"], now - o["LastModified"].timestamp()
            if not page.get("IsTruncated"):
                return
            token = page["NextContinuationToken"]

    def _delete_quietly(self, keys) -> None:
        try:
            for k in keys:
                self.delete(k)
        except StoreUnavailable as e:
            log.warning("could not delete objects now (the sweep will): %s", e)

    # -- Blobs ------------------------------------------------------------------------------
    def create_scene(self, scene_id):
        pass   # prefixes need no creating

    def put_frame(self, scene_id, uid, arrays):
        self.put(self._frame_key(scene_id, uid), _frame_object(arrays))

    def derive_frame(self, scene_id, uid, new_uid, arrays):
        """A whole new object (S3 has no partial writes), kept in this replica's cache too: the
        frames a re-triangulated one is read with next are its neighbours, rewritten in turn."""
        kept = {n: a for n, a in self.cache.arrays(uid, self._fetcher(scene_id, uid)).items() if n not in arrays}
        data = _frame_object({**kept, **arrays})
        self.put(self._frame_key(scene_id, new_uid), data)
        self.cache.add(new_uid, data)

    def discard_frame(self, scene_id, uid):
        self.cache.drop(uid)
        self._delete_quietly([self._frame_key(scene_id, uid)])

    def _fetcher(self, scene_id, uid):
        def fetch() -> bytes:
            data = self.get(self._frame_key(scene_id, uid))
            if data is None:
                raise DamagedSceneError(f"scene {scene_id}: frame object {uid} is missing from the object store")
            return data

        return fetch

    def frame_dir(self, scene_id, uid):
        return self.cache.get(uid, self._fetcher(scene_id, uid))

    def delete_scene(self, scene_id):
        try:
            keys = [k for k, _ in self.listing(self.key("scenes", scene_id) + "/")]
        except StoreUnavailable as e:
            log.warning("scene %s deleted; its objects are left to the sweep: %s", scene_id, e)
            return
        self._delete_quietly(keys)

    def damage(self, scene_id, rows):
        return None   # not checked per listing (a HEAD per frame); a missing or bad object is a 409 when read

    def _index_prefix(self, scene_id):
        return self.key("scenes", scene_id, "index") + "/"

    def save_index(self, scene_id, version, index):
        prefix = self._index_prefix(scene_id)
        self.put(f"{prefix}{version:012d}.faiss", faiss.serialize_index(index).tobytes())
        self._delete_quietly([k for k, _ in self.listing(prefix) if k < f"{prefix}{version:012d}.faiss"])

    def load_index(self, scene_id, version):
        data = self.get(f"{self._index_prefix(scene_id)}{version:012d}.faiss")
        if data is None:
            raise KeyError(f"no index object for version {version}")
        return faiss.deserialize_index(np.frombuffer(data, np.uint8))

    def drop_index(self, scene_id):
        try:
            self._delete_quietly([k for k, _ in self.listing(self._index_prefix(scene_id))])
        except StoreUnavailable:
            pass

    def writer(self):
        return nullcontext()

    def sweep(self, meta) -> None:
        """Reconcile the bucket with the database: delete frame objects no row names, indexes of old
        versions, and uploads of finished jobs, each only when older than ``orphan_age_s``. Run on
        start; an unreachable object store postpones it, never the start."""
        try:
            known, uids = meta.known()
            versions = meta.versions()
            uploads = meta.uploads_in_use()
            doomed = []
            for key, age in self.listing(self.key("scenes") + "/"):
                if age < self.orphan_age_s:
                    continue
                parts = key[len(self.prefix):].split("/")   # scenes/<scene>/(frames|index)/<name>
                if len(parts) != 4 or parts[1] not in known:
                    doomed.append(key)
                elif parts[2] == "frames" and (parts[1], parts[3].removesuffix(".npz")) not in uids:
                    doomed.append(key)
                elif parts[2] == "index" and parts[3] != f"{versions[parts[1]]:012d}.faiss":
                    doomed.append(key)
            doomed += [k for k, age in self.listing(self.key("uploads") + "/")
                       if age >= self.orphan_age_s and k not in uploads]
            self._delete_quietly(doomed)
            if doomed:
                log.info("sweep removed %d orphaned object(s)", len(doomed))
        except StoreUnavailable as e:
            log.warning("sweep postponed: %s", e)
