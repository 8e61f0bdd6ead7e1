"""Forging certificate files the way an attacker who reads the format can (shared by the certificate tests)."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from followset.certificate import ARRAY_NAMES
from followset.paving import arrays_digest


def forge(src, dst, edit, rehash: bool = True):
    """Copy the certificate ``src`` to ``dst`` with ``edit(arrays, manifest)`` applied in place.

    With ``rehash``, both hashes are recomputed from the format alone (sha256 of the arrays and of
    the canonical manifest), as anyone can: the hashes then match and prove nothing.
    """
    with np.load(src, allow_pickle=False) as data:
        d = {k: data[k].copy() for k in data.files}
    man = json.loads(bytes(d["manifest"]).decode())
    edit(d, man)
    if rehash:
        man["arrays_sha256"] = arrays_digest({k: d[k] for k in ARRAY_NAMES if k in d})
        body = {k: v for k, v in man.items() if k != "manifest_sha256"}
        man["manifest_sha256"] = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    d["manifest"] = np.frombuffer(json.dumps(man, sort_keys=True).encode(), np.uint8)
    with open(dst, "wb") as fh:
        np.savez(fh, **d)
    return dst
