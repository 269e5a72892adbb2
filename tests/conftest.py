"""Test-wide settings. wandb is disabled before anything can import it."""

import os

os.environ["WANDB_MODE"] = "disabled"
os.environ.setdefault("MPLBACKEND", "Agg")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIONET_DIR = Path(os.environ.get("SPARQ_SCENARIONET_DIR", REPO.parent / "shared" / "data" / "scenarionet"))


@pytest.fixture(scope="session")
def scenarionet_dir() -> Path:
    if not SCENARIONET_DIR.is_dir():
        pytest.skip(f"sample logs not found at {SCENARIONET_DIR}")
    return SCENARIONET_DIR
