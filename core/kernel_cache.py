"""Keeps numba's on-disk kernel cache in step with the sources it was compiled from.

numba (``cache=True``) recompiles a cached kernel when the file that defines it changes, but
not when a kernel it calls from another file does: ``drivers/emulated.py``'s period kernel
inlines ``core/lower_periods.py`` and ``core/control.py``, ``core/upper_compiled.py`` inlines
``core/road_load.py`` and ``core/terramechanics.py``. After a ``git pull`` that changed only
one of those, the stale kernel would run the old model and nothing would say so. So the
cache files of every kernel module are dropped, once, whenever any of their sources changed
(a SHA-256 of them all, kept beside the cache); ``core/__init__.py`` runs the check before
any kernel is loaded. It reads ~200 kB and costs well under a millisecond.

Where ``__pycache__`` is not writable numba keeps its cache elsewhere (its user-wide
directory); that cache is not checked here (set ``NUMBA_CACHE_DIR`` and clear it on update).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# every module with numba kernels compiled with cache=True (tests/test_kernel_cache.py checks)
KERNEL_MODULES = (
    "core/control.py",
    "core/lower_periods.py",
    "core/road_load.py",
    "core/terramechanics.py",
    "core/upper_compiled.py",
    "drivers/emulated.py",
)
STAMP = "core/__pycache__/kernel-sources.sha256"


def sources_digest(root: Path = ROOT, modules: Sequence[str] = KERNEL_MODULES) -> str:
    digest = hashlib.sha256()
    for module in modules:
        path = root / module
        digest.update(module.encode() + b"\0")
        digest.update(path.read_bytes() if path.exists() else b"")
    return digest.hexdigest()


def drop_stale_kernel_caches(root: Path = ROOT, modules: Sequence[str] = KERNEL_MODULES) -> bool:
    """Delete the cache files (``*.nbi``, ``*.nbc``) of ``modules`` if any of their sources
    changed since the last check; True if it did. Never raises: a cache it cannot clear or
    stamp is numba's to recompile or reload as before."""
    digest = sources_digest(root, modules)
    stamp = root / STAMP
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass  # first check on this machine, or no stamp yet
    for module in modules:
        path = root / module
        for cached in (path.parent / "__pycache__").glob(f"{path.stem}.*.nb[ic]"):
            cached.unlink(missing_ok=True)
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass
    return True
