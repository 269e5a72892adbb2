"""Build (or check) every table of the reachability baselines into the cache.

    python -m sparq.evaluation.baselines.build [--only frt3d,frt4d,game] [key=value ...]

``key=value`` overrides ``conf/baseline/default.yaml`` (e.g. ``cache_dir=/data/tables`` or
``frt3d.grid=[81,81,24]``). Tables already cached under the same settings are reused. Prints each
table's file, size and the total build time and peak memory.
"""

from __future__ import annotations

import argparse
import resource
import time

import yaml

from sparq.config import load_conf
from sparq.evaluation.baselines.config import BaselineConfig
from sparq.evaluation.baselines.tables import KINDS, all_specs, load_tables


def config_from_overrides(overrides: list[str]) -> BaselineConfig:
    """:class:`BaselineConfig` of ``conf/baseline/default.yaml`` with ``key=value`` overrides
    (values parsed as YAML)."""
    over = {}
    for o in overrides:
        if "=" not in o:
            raise SystemExit(f"override {o!r} is not key=value")
        key, value = o.split("=", 1)
        over[key] = yaml.safe_load(value)
    return BaselineConfig.from_conf(load_conf("baseline/default", **over))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(KINDS), help=f"comma-separated kinds among {KINDS}")
    ap.add_argument("overrides", nargs="*", help="key=value overrides of conf/baseline/default.yaml")
    args = ap.parse_args(argv)
    kinds = tuple(k for k in args.only.split(",") if k)
    for k in kinds:
        if k not in KINDS:
            ap.error(f"--only: unknown kind {k!r} (kinds: {KINDS})")
    cfg = config_from_overrides(args.overrides)
    specs = all_specs(cfg, kinds)
    t0 = time.perf_counter()
    tables = load_tables(specs, cfg.cache_path)
    dt = time.perf_counter() - t0
    total = 0
    for s, t in zip(specs, tables):
        size = t.path.stat().st_size
        total += size
        print(f"{s.label:40s} {t.path.name}  {size / 2**20:6.2f} MiB on disk, {t.nbytes / 2**20:6.1f} MiB in memory")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10
    print(f"{len(specs)} tables in {cfg.cache_path}: {total / 2**20:.1f} MiB on disk; "
          f"built/loaded in {dt:.1f} s; peak RSS {peak:.0f} MiB")


if __name__ == "__main__":
    main()
