"""Where caches that outlive a run go: the user's cache directory, never the system temp folder.

    route_library_caches()   # before the first torch.compile / torch._dynamo import

``user_cache_dir()`` is ``$XDG_CACHE_HOME/stillsplat`` (``~/.cache/stillsplat`` by default).
"""

from __future__ import annotations

import os
from pathlib import Path


def user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stillsplat"


def route_library_caches() -> None:
    """Point the caches that libraries keep in the system temp folder by default at
    ``user_cache_dir()``, unless the user set them: torch Inductor's compiled kernels
    (``TORCHINDUCTOR_CACHE_DIR``; torch creates ``<tmp>/torchinductor_<user>`` as soon as
    ``torch._dynamo`` is imported, which the optimisers do). Takes effect before that import."""
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(user_cache_dir() / "torchinductor"))
