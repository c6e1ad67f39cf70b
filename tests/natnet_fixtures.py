"""Where the real NatNet captures live: ../shared/fixtures/natnet beside the repository, read in place.

PGFLOW_FIXTURES may point at the fixtures root or at its natnet/ folder.
"""

import os
from pathlib import Path


def fixtures_dir() -> Path:
    override = os.environ.get("PGFLOW_FIXTURES")
    if override:
        root = Path(override)
        return root / "natnet" if (root / "natnet").is_dir() else root
    return Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "natnet"
