"""trackbench core: physics, control, profiles and the two-layer loop. Pure computation."""

from core.kernel_cache import drop_stale_kernel_caches

drop_stale_kernel_caches()  # before any kernel loads from numba's cache (see core/kernel_cache)
