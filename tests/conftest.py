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


_RUN_FOLDERS = ("outputs", "multirun", "logs", "data")  # where a stray Hydra run or generate.py would write


def _run_folder_entries() -> set[str]:
    return {f"{d}/{p.name}" for d in _RUN_FOLDERS if (REPO / d).is_dir() for p in (REPO / d).iterdir()}


@pytest.fixture(scope="session", autouse=True)
def no_test_writes_into_the_checkout():
    """A test that runs an entry point without a temporary run folder writes into the checkout
    (outputs/<task>/<time>): refused at the end of the session, naming what appeared."""
    before = _run_folder_entries()
    yield
    new = sorted(_run_folder_entries() - before)
    assert not new, f"tests wrote into the checkout: {new[:5]} (give every entry point hydra.run.dir / out_dir)"
