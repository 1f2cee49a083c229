"""manyhands: teleoperate once with your own hand, train many robot hands.

Importing the package registers the Gymnasium environments
``manyhands/Relocate-v0``, ``manyhands/FlipMug-v0`` and ``manyhands/OpenDoor-v0``
(by entry-point strings: MuJoCo and the task code load on ``gymnasium.make``),
and points numba's cache under the user's cache folder (see
:mod:`manyhands.user_cache`), before any module imports numba.
"""

from manyhands.user_cache import set_numba_cache_dir as _set_numba_cache_dir

_set_numba_cache_dir()

# Imported after the cache folder is set: nothing below may import numba before that.
from manyhands.sim.registration import register_envs as _register_envs

__version__ = "0.1.0"

_register_envs()
