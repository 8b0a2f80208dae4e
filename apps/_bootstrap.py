"""Make the checkout importable when an app is run as ``python apps/NAME.py`` without installing,
and keep library caches out of the system temp folder (``common.caches``)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.caches import route_library_caches  # noqa: E402

route_library_caches()
