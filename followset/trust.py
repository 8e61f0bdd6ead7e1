"""Trust store and certificate cache: the one way a shield obtains a certificate it may use.

:func:`trusted_certificate` returns a certificate only if it was *verified from
scratch* (:func:`followset.certificate.verify_certificate`) — now, or earlier on
this machine, as a local trust record proves — or built by :func:`certify` in
this process. Certificate files are shared between researchers; their SHA-256
hashes only detect accidents (anyone can recompute them), so they are never a
reason to trust a file.

## Files (all in the cache folder, default ``$FOLLOWSET_CACHE`` or ``~/.cache/followset``)

* ``trust.key``: 32 random bytes (``os.urandom``), mode 0600, created once,
  atomically (under ``trust.key.lock``). A key file readable or writable by
  group/others, not owned by the user, a symlink, or not exactly 32 bytes is
  refused with :class:`TrustKeyError` naming the fix.
* ``trusted/<digest>.tag``: a JSON record of one verified certificate,
  ``{"format", "verifier", "digest", "map_sha256", "hmac"}`` with
  ``hmac = HMAC-SHA256(key, "followset.trust/1" | VERIFIER_VERSION | digest | map hash)``.
  ``digest`` is :meth:`Certificate.content_digest`, recomputed from the arrays
  *as loaded* and the canonical manifest — never a hash the file claims. A
  record is honoured only if its HMAC verifies under this user's key, for this
  map's content hash and this :data:`VERIFIER_VERSION` (bumped whenever verify
  checks more: old records then lapse and certificates are verified again).
* ``<same name>.refused``: a family member that certify refused (code 5: V empty, the backup does not fit,
  ...), ``{"format", "verifier", "map_sha256", "eps", "cell_size", "reason", "hmac"}`` with ``hmac =
  HMAC-SHA256(key, "followset.refusal/1" | VERIFIER_VERSION | map hash | eps | cell_size | reason)``, so that
  a family build does not retry it every time (:func:`store_refusal`, :func:`cached_refusal`). A refusal
  only ever makes the shield less permissive (the member is not used), never less safe; one that does not
  verify is ignored and the member rebuilt. Delete the file to retry by hand.
* ``<map>-<hash16>-eps<eps>-cell<cell>-v<version>.cert``: cached certificates
  (names portable: characters outside ``[A-Za-z0-9._-]`` become ``_``, so map
  ``islands:3`` gives ``islands_3-…``; the content hash keeps names unique), with
  ``<same>.lock`` lock files.

## Threat model

Defended: a hostile or corrupted certificate file handed to the shield by path,
planted in the cache folder (under the right name, hashes recomputed), or
tag files planted beside it; a certificate object modified after loading (its
digest is recomputed on use; the shield keeps an independent checked copy);
records made by an older verifier; records or keys copied from another
cache folder (another key: the HMAC fails); a key file that others could read.
A file that fails is refused (:class:`~followset.certificate.CertificateError`:
3 wrong map, 4 altered or malformed, 5 re-evaluation failed) or, in the cache,
rebuilt, with the reason logged at WARNING.

Not defended (out of scope): an attacker who can read or write the user's key
file or write as the user (they can forge records — or edit this code); bugs in
the verifier itself (a record means "this verifier accepted it"); the map being
the wrong map (the certificate is checked against the map the user chose);
denial of service by deleting or corrupting cache files (they are verified again
or rebuilt).

## Locking

Building a certificate takes seconds to minutes, so concurrent processes on
one cache must build it once: the builder holds ``fcntl.flock`` on
``<key>.lock`` (exclusive) while it checks, builds and writes; the others wait,
then load the file it wrote. The lock is advisory and POSIX (it only excludes
processes that take it, and may not work across machines on network file
systems); without ``fcntl`` (Windows) the cache works unlocked, and concurrent
builders then each build (the atomic rename keeps the file whole).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import hmac
import json
import logging
import math
import os
import re
import stat
import time
from pathlib import Path
from typing import Iterator

from . import certificate as _cert
from .atomic import AtomicWriteError, atomic_write_bytes, atomic_write_text, check_writable
from .certificate import Certificate, CertificateError
from .parallel import refuse_in_worker_import

__all__ = ["trusted_certificate", "TrustStore", "TrustKeyError", "cache_file_name", "file_lock",
           "store_refusal", "cached_refusal", "VERIFIER_VERSION", "KEY_BYTES"]

log = logging.getLogger(__name__)

#: what a trust record vouches for; bump when verify_certificate checks more
VERIFIER_VERSION = "followset.verify/4"
TRUST_FORMAT = "followset.trust/1"
REFUSAL_FORMAT = "followset.refusal/1"
KEY_BYTES = 32
_MAX_RECORD_BYTES = 4096
_MAX_REASON_CHARS = 4000              # a refusal's reason is cut to this length before it is recorded
_MAX_REFUSAL_BYTES = 4 * _MAX_REASON_CHARS + 1024


class TrustKeyError(OSError):
    """The trust key cannot be created or is unsafe to use (permissions, owner, size)."""


@contextlib.contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive advisory ``fcntl.flock`` on ``path`` (created if missing) for the ``with`` block.

    POSIX only; where ``fcntl`` is missing the block runs unlocked (logged at DEBUG). Refused
    (:class:`followset.parallel.UnguardedMainError`) in a spawned worker that imports its parent's main script:
    the parent may hold this lock while it waits for the worker, a deadlock.
    """
    refuse_in_worker_import(f"file_lock({str(path)!r})")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        log.debug("no fcntl: %s is not locked", path)
        yield
        return
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot open the lock file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


class TrustStore:
    """Trust records under a per-user secret key in ``folder`` (see the module docstring)."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.key_path = self.folder / "trust.key"
        self.records = self.folder / "trusted"
        self._key: bytes | None = None

    def check_paths(self) -> None:
        """Fail early (:class:`followset.atomic.AtomicWriteError`, naming the path) if the store's files
        cannot be written: the folder is a file, ``trusted`` is a file, ``trust.key`` is a folder."""
        check_writable(self.key_path)
        check_writable(self.records / "probe.tag")

    def key(self) -> bytes:
        """The secret key, created on first use; :class:`TrustKeyError` if it is unsafe."""
        if self._key is None:
            if not self.key_path.exists():
                self.check_paths()
                self.folder.mkdir(parents=True, exist_ok=True)
                with file_lock(self.folder / "trust.key.lock"):
                    if not self.key_path.exists():      # another process may have created it meanwhile
                        atomic_write_bytes(self.key_path, os.urandom(KEY_BYTES), mode=0o600)
                        log.info("created the trust key %s", self.key_path)
            self._key = self._read_key()
        return self._key

    def _read_key(self) -> bytes:
        p = self.key_path
        try:
            fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        except OSError as exc:
            raise TrustKeyError(exc.errno, f"trust key {str(p)!r}: cannot open it ({exc.strerror or exc}; "
                                           f"a symlink is refused)") from None
        with os.fdopen(fd, "rb") as fh:
            st = os.fstat(fh.fileno())
            fix = "delete it to create a new key (certificates are then verified again once)"
            if not stat.S_ISREG(st.st_mode):
                raise TrustKeyError(errno.EINVAL, f"trust key {str(p)!r}: not a regular file; {fix}")
            if os.name == "posix":
                if st.st_mode & 0o077:
                    raise TrustKeyError(errno.EPERM, f"trust key {str(p)!r}: mode {stat.S_IMODE(st.st_mode):04o} "
                                                     f"gives group/others access; run 'chmod 600 {p}' or {fix}")
                if hasattr(os, "getuid") and st.st_uid != os.getuid():
                    raise TrustKeyError(errno.EPERM, f"trust key {str(p)!r}: owned by uid {st.st_uid}, not by "
                                                     f"you (uid {os.getuid()}); {fix}")
            if st.st_size != KEY_BYTES:
                raise TrustKeyError(errno.EINVAL, f"trust key {str(p)!r}: {st.st_size} bytes, expected "
                                                  f"{KEY_BYTES}; {fix}")
            key = fh.read(KEY_BYTES + 1)
        if len(key) != KEY_BYTES:
            raise TrustKeyError(errno.EINVAL, f"trust key {str(p)!r}: {len(key)} bytes, expected {KEY_BYTES}")
        return key

    def _sign(self, *fields: str) -> str:
        """HMAC-SHA256 under the key of the fields joined by newlines (every field but the last holds none)."""
        return hmac.new(self.key(), "\n".join(fields).encode(), hashlib.sha256).hexdigest()

    def _mac(self, digest: str, map_sha256: str) -> str:
        return self._sign(TRUST_FORMAT, VERIFIER_VERSION, digest, map_sha256)

    def _record_path(self, digest: str) -> Path:
        if not re.fullmatch(r"[0-9a-f]{64}", digest):
            raise ValueError(f"TrustStore: parameter 'digest' must be 64 hex digits, got {digest!r}")
        return self.records / f"{digest}.tag"

    def is_trusted(self, digest: str, map_sha256: str) -> bool:
        """True if a record for ``digest`` on the map ``map_sha256`` verifies under this store's key."""
        path = self._record_path(digest)
        rec = self._read_record(path, _MAX_RECORD_BYTES, "trust record")
        if rec is None:
            return False
        ok = hmac.compare_digest(rec["hmac"], self._mac(digest, map_sha256))
        if not ok:
            log.warning("trust record %s does not verify under the key %s (another key, another verifier "
                        "version or another map): ignored", path, self.key_path)
        return ok

    def _read_record(self, path: Path, limit: int, kind: str) -> dict | None:
        """The JSON object in ``path`` (at most ``limit`` bytes) with a text ``hmac``, or None: missing, or
        unreadable / malformed (logged at WARNING). Its HMAC is the caller's to check. An unsafe key raises
        first: never a silent "not recorded"."""
        self.key()
        try:
            with open(path, "rb") as fh:
                raw = fh.read(limit + 1)
            rec = json.loads(raw.decode("utf-8")) if len(raw) <= limit else None
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("%s %s unreadable (%s): ignored", kind, path, exc)
            return None
        if not isinstance(rec, dict) or not isinstance(rec.get("hmac"), str):
            log.warning("%s %s malformed: ignored", kind, path)
            return None
        return rec

    def _refusal_mac(self, map_sha256: str, eps: float, cell_size: float, reason: str) -> str:
        # the reason is last: the fields before it (hex, floats) hold no newline, so the message is unambiguous
        return self._sign(REFUSAL_FORMAT, VERIFIER_VERSION, map_sha256, repr(float(eps)), repr(float(cell_size)),
                          reason)

    def record_refusal(self, path: Path, map_sha256: str, eps: float, cell_size: float, reason: str) -> Path:
        """Record at ``path`` that certify refused the map ``map_sha256`` at (eps, cell_size), and why."""
        reason = str(reason)[:_MAX_REASON_CHARS]
        rec = {"format": REFUSAL_FORMAT, "verifier": VERIFIER_VERSION, "map_sha256": map_sha256,
               "eps": float(eps), "cell_size": float(cell_size), "reason": reason,
               "hmac": self._refusal_mac(map_sha256, eps, cell_size, reason)}
        return atomic_write_text(path, json.dumps(rec, sort_keys=True) + "\n")

    def refusal(self, path: Path, map_sha256: str, eps: float, cell_size: float) -> str | None:
        """The recorded reason if ``path`` holds a refusal of this map at (eps, cell_size) that verifies under this
        store's key and verifier version; else None (missing, unreadable, malformed or forged: logged)."""
        rec = self._read_record(path, _MAX_REFUSAL_BYTES, "refusal record")
        if rec is None:
            return None
        if not isinstance(rec.get("reason"), str):
            log.warning("refusal record %s malformed: ignored", path)
            return None
        if not hmac.compare_digest(rec["hmac"], self._refusal_mac(map_sha256, eps, cell_size, rec["reason"])):
            log.warning("refusal record %s does not verify under the key %s (another key, verifier version, map "
                        "or parameters): ignored", path, self.key_path)
            return None
        return rec["reason"]

    def record(self, digest: str, map_sha256: str) -> Path:
        """Record that the certificate with ``digest`` was verified against the map ``map_sha256``."""
        rec = {"format": TRUST_FORMAT, "verifier": VERIFIER_VERSION, "digest": digest, "map_sha256": map_sha256,
               "hmac": self._mac(digest, map_sha256)}
        return atomic_write_text(self._record_path(digest), json.dumps(rec, sort_keys=True) + "\n")


def cache_file_name(map_spec, eps: float, cell_size: float) -> str:
    """Portable cache file name of a map's certificate: ``[A-Za-z0-9._-]`` only, unique by content hash."""
    from . import __version__

    def clean(s: str) -> str:
        return re.sub(r"[^A-Za-z0-9._-]", "_", s)

    name = clean(str(map_spec.name))[:64] or "map"
    if name.startswith("."):
        name = "_" + name[1:]        # not a hidden file
    return f"{name}-{map_spec.certificate_hash()[:16]}-eps{eps:g}-cell{cell_size:g}-v{clean(__version__)}.cert"


def _positive(v, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"trusted_certificate: parameter {name!r} must be a finite number > 0, got {v!r}")
    return float(v)


def trusted_certificate(source: Certificate | str | os.PathLike | None, map_spec,
                        cache_dir: str | os.PathLike | None = None, eps: float = 0.1, cell_size: float = 0.5,
                        progress: bool | None = True) -> Certificate:
    """The certificate of ``map_spec`` the shield may use, verified or trusted (module docstring).

    ``source``:

    * None: the cache in ``cache_dir`` (default :func:`followset.certificate.default_cache_dir`),
      certificate of resolution ``eps`` / ``cell_size``. A cached file is used only if
      its trust record verifies; otherwise it is verified from scratch (or rebuilt
      when it fails), the reason logged at WARNING. Missing: built (``progress``
      bar), written atomically, recorded as trusted. Concurrent callers build once.
    * a path: loaded (:meth:`Certificate.load`), then trusted by its record or
      verified from scratch (and recorded).
    * a :class:`Certificate`: an independent checked copy of the object *as it is
      now* (digest recomputed), trusted by its record or because :func:`certify`
      built it in this process, else verified from scratch. The copy is returned.

    Raises :class:`CertificateError` (code 3 wrong map, 4 altered or malformed, 5
    re-evaluation failed), :class:`TrustKeyError` for an unsafe key file, an
    ``OSError`` naming the path when the cache's files have the wrong type.
    """
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    if source is None:
        return _from_cache(map_spec, store, _positive(eps, "eps"), _positive(cell_size, "cell_size"), progress)
    if isinstance(source, Certificate):
        where = f"certificate object of map {source.manifest.get('map_name')!r}"
        cert = source.checked_copy(map_spec, where)
    elif isinstance(source, (str, os.PathLike)):
        where = str(source)
        cert = Certificate.load(source, map_spec)
    else:
        raise ValueError(f"trusted_certificate: parameter 'source' must be None, a path or a Certificate, "
                         f"got {type(source).__name__}")
    return _establish(cert, map_spec, store, where, warn=False)


def _establish(cert: Certificate, map_spec, store: TrustStore, where: str, warn: bool) -> Certificate:
    """Return ``cert`` once it is trusted: by its record, built here, or verified from scratch now."""
    digest, map_hash = cert.content_digest(), map_spec.certificate_hash()
    if store.is_trusted(digest, map_hash):
        log.info("%s: trusted (record %s)", where, store.records / f"{digest}.tag")
        return cert
    if _cert.built_in_this_process(cert):
        log.info("%s: built in this process; recorded as trusted", where)
    else:
        (log.warning if warn else log.info)("%s: no valid trust record; verifying it from scratch", where)
        t0 = time.perf_counter()
        _cert.verify_certificate(cert, map_spec, where)
        log.info("%s: verified from scratch in %.1f s", where, time.perf_counter() - t0)
    try:
        store.record(digest, map_hash)
    except OSError as exc:      # a read-only cache: still verified, just again next time
        log.warning("could not record trust for %s (%s); it will be verified again next time", where, exc)
    return cert


def _built_for(cert: Certificate, eps: float, cell_size: float) -> bool:
    """The certificate is one certify builds when asked for (eps, cell_size): the same eps, and a V of that cell
    size or of the tail proof's finer one (:func:`followset.certificate.certified_cell_sizes`)."""
    return cert.manifest["eps"] == eps and cert.manifest["viable"]["cell_size"] in _cert.certified_cell_sizes(cell_size)


def cached_trusted(map_spec, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5) -> Certificate | None:
    """The cached certificate of ``map_spec`` if it is there, for these parameters, and its trust record
    verifies; else None (nothing is built or verified: the family builder then certifies it in a worker)."""
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    path = _cache_entry(store, map_spec, eps, cell_size)
    if not path.is_file():
        return None
    try:
        cert = Certificate.load(path, map_spec)
    except CertificateError as exc:
        log.warning("cached certificate %s rejected (%s); it will be rebuilt", path, exc)
        return None
    if not _built_for(cert, eps, cell_size):
        return None
    return cert if store.is_trusted(cert.content_digest(), map_spec.certificate_hash()) else None


@contextlib.contextmanager
def cache_locks(map_specs, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5) -> Iterator[None]:
    """Hold the cache locks of several maps' certificates (the locks :func:`trusted_certificate` takes, in
    file-name order, so two holders of overlapping sets never deadlock). The family builder holds its
    members' locks while it checks the cache, builds and stores: two processes asking for the same family
    build it once; the second finds it cached."""
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    names = sorted({_cache_entry(store, m, eps, cell_size).name for m in map_specs})
    with _locked(store, names):
        yield


@contextlib.contextmanager
def _locked(store: TrustStore, names) -> Iterator[None]:
    """The cache-lock protocol, in one place: refuse wrong file types before a build of seconds to minutes
    (a cache entry that is not a writable file, a lock that is a folder), create the cache folder and its
    key, then hold the ``.lock`` of every entry in ``names`` (in the order given)."""
    for name in names:
        check_writable(store.folder / name)
    store.check_paths()
    for name in names:
        lock = (store.folder / name).with_suffix(".lock")
        if lock.is_dir():
            raise AtomicWriteError(errno.EISDIR, f"cannot lock {str(lock)!r}: it is a folder")
    store.key()                     # creates the cache folder (and its key) if missing
    with contextlib.ExitStack() as stack:
        for name in names:
            stack.enter_context(file_lock((store.folder / name).with_suffix(".lock")))
        yield


def store_built(cert: Certificate, map_spec, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5,
                locked: bool = False) -> Path:
    """Write ``cert`` (built here: :func:`followset.certificate.built_in_this_process`) to the cache atomically,
    under the cache lock (``locked``: the caller holds it, :func:`cache_locks`), and record it as trusted;
    returns its path. Refuses a certificate not built here."""
    if not _cert.built_in_this_process(cert):
        raise CertificateError(f"store_built: the certificate of map {cert.manifest.get('map_name')!r} was not "
                               f"built in this process; use trusted_certificate to verify it", 4)
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    path = _cache_entry(store, map_spec, eps, cell_size)
    check_writable(path)
    store.check_paths()
    store.key()
    with contextlib.nullcontext() if locked else file_lock(path.with_suffix(".lock")):
        cert.save(path)
        store.record(cert.content_digest(), map_spec.certificate_hash())
    return path


def _cache_entry(store: TrustStore, map_spec, eps: float, cell_size: float) -> Path:
    """The cached certificate's path of ``map_spec`` at (eps, cell_size) in ``store`` (parameters checked)."""
    return store.folder / cache_file_name(map_spec, _positive(eps, "eps"), _positive(cell_size, "cell_size"))


def _refusal_path(store: TrustStore, map_spec, eps: float, cell_size: float) -> Path:
    return _cache_entry(store, map_spec, eps, cell_size).with_suffix(".refused")


def store_refusal(map_spec, reason: str, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5) -> Path:
    """Record (atomically, HMAC under this user's key) that certify refused ``map_spec`` at (eps, cell_size)
    with code 5, so that family builds do not retry it; the caller holds the map's cache lock
    (:func:`cache_locks`). Returns the record's path."""
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    path = _refusal_path(store, map_spec, eps, cell_size)
    check_writable(path)
    return store.record_refusal(path, map_spec.certificate_hash(), eps, cell_size, reason)


def cached_refusal(map_spec, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5) -> str | None:
    """The reason certify refused ``map_spec`` at (eps, cell_size), if this user's cache records it (and the
    record verifies); else None. Nothing is built."""
    store = TrustStore(cache_dir if cache_dir is not None else _cert.default_cache_dir())
    path = _refusal_path(store, map_spec, eps, cell_size)
    if not path.is_file():
        return None
    return store.refusal(path, map_spec.certificate_hash(), float(eps), float(cell_size))


def _from_cache(map_spec, store: TrustStore, eps: float, cell_size: float, progress) -> Certificate:
    path = _cache_entry(store, map_spec, eps, cell_size)
    with _locked(store, [path.name]):
        if path.exists():
            try:
                cert = Certificate.load(path, map_spec)
                if _built_for(cert, eps, cell_size):
                    return _establish(cert, map_spec, store, str(path), warn=True)
                log.warning("cached certificate %s has other parameters; rebuilding", path)
            except CertificateError as exc:
                log.warning("cached certificate rejected (%s); rebuilding", exc)
        log.info("building the certificate of map %r (cached at %s)", map_spec.name, path)
        cert = _cert.certify(map_spec, eps=eps, cell_size=cell_size, progress=progress)
        cert.save(path)
        store.record(cert.content_digest(), map_spec.certificate_hash())
        return cert
