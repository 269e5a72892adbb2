"""The notebooks re-execute headless (nbclient) against fresh runs, so they cannot rot."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))


def test_notebooks_are_stored_executed():
    import nbformat

    assert [p.name for p in NOTEBOOKS] == ["01_data_engine.ipynb", "02_training.ipynb", "03_evaluation.ipynb"]
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and all(c.get("execution_count") for c in code), f"{p.name} is not stored executed"
        assert not [o for c in code for o in c.outputs if o.get("output_type") == "error"], f"{p.name} stored an error"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    import test_evaluate as te

    if path.stem.startswith("02") or path.stem.startswith("03"):
        toy = te._with_rules(te.write_dataset(tmp_path / "toy", {"train": 4, "val": 20, "calib": 20, "test": 4}, groups_per_shard=4,
                                              failures=2, num_plans=16))
        from sparq.models.train import train

        run = tmp_path / "train"
        train(te._compose("train", [f"data.dir={toy}", "data.train_batches_per_epoch=2", "logger=csv",
                                    "callbacks=minimal", "trainer.num_sanity_val_steps=0", "+trainer.limit_val_batches=1",
                                    "test=false", "trainer.max_epochs=1", *te.SMALL], run))
        monkeypatch.setenv("SPARQ_RUN_DIR", str(run))
        if path.stem.startswith("03"):
            ev = tmp_path / "eval"
            te.evaluate(te._compose("evaluate", [f"ckpt={run / 'checkpoints' / 'last.ckpt'}", f"data.dir={toy}",
                                                 *te.FAST], ev))
            monkeypatch.setenv("SPARQ_EVAL_DIR", str(ev))
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(REPO / "notebooks")}}).execute()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert images, f"{path.name} drew no figure"
