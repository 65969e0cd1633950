"""What a fresh Python compiles and reads from the kernel cache: :data:`PRELUDE`, the start of a
child's ``python -c`` script, counts Numba's compilations and cache loads into the dict ``n``
(``{"compiled": ..., "loaded": ...}``); the script then does its work and prints ``json.dumps(n)``.
Cache loads are counted at ``numba.core.caching.Cache._load_overload``, which Numba's own load
and :func:`fvr_numba._jit.njit`'s (without the context refresh) both call."""

PRELUDE = """
import json, sys
from numba.core import caching, event
n = {"compiled": 0, "loaded": 0}
class L(event.Listener):
    def on_start(self, ev):
        n["compiled"] += 1
    def on_end(self, ev):
        pass
event.register("numba:compile", L())
orig = caching.Cache._load_overload
def load(self, *a):
    n["loaded"] += 1
    return orig(self, *a)
caching.Cache._load_overload = load
"""
