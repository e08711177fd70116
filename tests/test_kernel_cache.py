"""numba's kernel cache is dropped when any kernel module's source changes (core/kernel_cache)."""

from __future__ import annotations

from pathlib import Path

import pytest

from core.kernel_cache import KERNEL_MODULES, ROOT, STAMP, drop_stale_kernel_caches

pytestmark = pytest.mark.unit

MODULES = ("core/a.py", "drivers/b.py")


def _tree(root: Path) -> list[Path]:
    """Two kernel modules with a cache file each, and one unrelated cache file."""
    caches = []
    for module in MODULES:
        path = root / module
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("x = 1\n")
        cache = path.parent / "__pycache__" / f"{path.stem}.kernel-12.py311.nbi"
        cache.parent.mkdir(exist_ok=True)
        cache.write_bytes(b"index")
        caches.append(cache)
    (root / "core/__pycache__/other.kernel-3.py311.nbc").write_bytes(b"keep")
    return caches


def test_a_changed_source_drops_every_kernel_modules_cache_once(tmp_path: Path) -> None:
    caches = _tree(tmp_path)
    assert drop_stale_kernel_caches(tmp_path, MODULES)  # no stamp yet: dropped, stamped
    assert not any(c.exists() for c in caches) and (tmp_path / STAMP).exists()
    assert (tmp_path / "core/__pycache__/other.kernel-3.py311.nbc").exists()

    for cache in caches:  # numba compiles and caches again; the sources did not change
        cache.write_bytes(b"index")
    assert not drop_stale_kernel_caches(tmp_path, MODULES)
    assert all(c.exists() for c in caches)

    (tmp_path / "core/a.py").write_text("x = 2\n")  # one source changes: both caches go
    assert drop_stale_kernel_caches(tmp_path, MODULES)
    assert not any(c.exists() for c in caches)


def test_every_module_with_cached_kernels_is_listed() -> None:
    cached = {str(path.relative_to(ROOT)) for folder in ("core", "drivers")
              for path in (ROOT / folder).rglob("*.py") if "cache=True" in path.read_text()}
    cached.discard("core/kernel_cache.py")
    assert cached == set(KERNEL_MODULES)
