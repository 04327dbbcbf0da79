"""quadswarm sitl package."""

from protocol.jit_cache import pin_numba_cache

pin_numba_cache()  # before any kernel is decorated (protocol.jit_cache)
