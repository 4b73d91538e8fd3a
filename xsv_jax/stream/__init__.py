"""Streaming inference: a video through the model a chunk of frames at a time.

``core``: the stream's state, its one chunk step and the compiled programs of every entry point
(its names are re-exported here: ``xsv_jax.stream.stream_scan`` is ``xsv_jax.stream.core.stream_scan``).
``hostmem``: host memory handed
back to the system between long runs.
"""

from xsv_jax.stream.core import *  # noqa: F403  (the names of core.__all__, listed once there)
from xsv_jax.stream.core import __all__ as __all__
