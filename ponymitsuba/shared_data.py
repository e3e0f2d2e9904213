"""Where the real third-party data lives (read in place, never copied into the repo).

``$PONYMITSUBA_DATA`` if set, else ``../shared/data`` beside the repository
(the layout of the development machines and CI).
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_ENV = "PONYMITSUBA_DATA"


def shared_data_dir() -> Path:
    """The data folder (it may not exist: callers check and say so)."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    return Path(__file__).resolve().parents[2] / "shared" / "data"
