"""Provenance of a dataset: the code version and the config it was generated with.

Both the generator (which records the config in ``jobs/config.yaml`` and checks a resumed run
against it) and the manifest (which stores both) read them from here.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

from sparq.config import code_version  # noqa: F401  (re-exported: the monitor records it too)

# Dataset keys that differ between the jobs of one dataset (job number, progress bar).
JOB_KEYS = ("job", "num_jobs", "progress")


def without_job_keys(cfg: DictConfig) -> DictConfig:
    """The config minus what differs between jobs of one dataset, minus ``hydra``, and minus the
    time base (``time``), whose values are recorded, resolved, where they are used."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for k in JOB_KEYS:
        c.get("dataset", {}).pop(k, None)
    c.pop("hydra", None)
    c.pop("time", None)
    return OmegaConf.create(c)


def config_for_manifest(cfg: DictConfig) -> dict[str, Any]:
    """The dataset's config as the manifest records it (resolved, job keys left out)."""
    return OmegaConf.to_container(without_job_keys(cfg), resolve=True)
