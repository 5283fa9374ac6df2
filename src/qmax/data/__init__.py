"""The offline dataset, hashed into the run identity: the transition batch and the random
policy's collection (``transitions``), the sources the config names (``sources``), a controller's
data (``behaviour``), a user's file or Minari dataset (``user_data``) and the checked file cache
(``cache``)."""

from qmax.data.transitions import (
    CACHE_FORMAT,
    Transitions,
    cache_metadata,
    cache_paths,
    collect,
    episode_starts,
    load_or_collect,
)

__all__ = [
    "CACHE_FORMAT", "Transitions", "cache_metadata", "cache_paths", "collect", "episode_starts",
    "load_or_collect",
]  # fmt: skip
