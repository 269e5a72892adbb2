"""The reachability tables' cache refuses damaged files: wrong shapes or dtypes, non-finite or
impossible values, truncated or empty files are rebuilt with a warning naming the file, or, with
``build=False``, refused by an error naming the file and the problem.

Tiny tables (3 plan steps, coarse grids, first-order scheme) built once per module; each test
damages a copy of a sound file.
"""

import logging
import re
import shutil

import numpy as np
import pytest

from sparq.config import load_conf
from sparq.evaluation.baselines import BaselineConfig, tables

TINY = {"plan_steps": 3, "accuracy": "low", "border_cells": 2, "frt3d.grid": [31, 31, 12], "frt4d.grid": [21, 21, 8, 8],
        "frt4d.speed_edges.pedestrian": [0.0, 3.0], "game.grid": [21, 21, 8], "game.duration": 1.0,
        "game.speed_shares": [0.0, 1.0]}
LOGGER = "sparq.evaluation.baselines.tables"


def tiny_specs(cache_dir) -> dict[str, tables.TableSpec]:
    c = BaselineConfig.from_conf(load_conf("baseline/default", cache_dir=str(cache_dir), **TINY))
    return {"frt3d": tables.frt3d_spec(c, "vehicle"), "frt4d": tables.frt4d_specs(c, "pedestrian")[0],
            "game": tables.game_spec(c, "pedestrian", c.game.extent)}


@pytest.fixture(scope="module")
def sound(tmp_path_factory):
    """Each kind's spec, its freshly built arrays and the bytes of its sound cache file."""
    d = tmp_path_factory.mktemp("sound_tables")
    specs = tiny_specs(d)
    built = tables.load_tables(list(specs.values()), d, progress=False)
    out = {}
    for (kind, spec), t in zip(specs.items(), built):
        with np.load(t.path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "spec"}
        out[kind] = (spec, arrays, t.path.read_bytes())
    return out


# ---------------------------------------------------------------------------------------------
# damages: each rewrites the file at ``path`` in place (the snippets of the fault-injection list)
# ---------------------------------------------------------------------------------------------
def rewrite(path, **change):
    """Rewrite the npz at ``path`` with some arrays replaced (None: removed)."""
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    a.update(change)
    np.savez_compressed(path, **{k: v for k, v in a.items() if v is not None})


def arrays_of(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def sdf_wrong_shape(path):
    rewrite(path, sdf=arrays_of(path)["sdf"][:, :, :-1])  # one y column short


def sdf_nan(path):
    sdf = arrays_of(path)["sdf"]
    sdf[2, 5, 7] = np.nan
    rewrite(path, sdf=sdf)


def sdf_inf(path):
    sdf = arrays_of(path)["sdf"]
    sdf[1, 0, 0] = np.inf
    rewrite(path, sdf=sdf)


def sdf_absurd(path):
    rewrite(path, sdf=arrays_of(path)["sdf"] * 1e6)  # finite, far beyond the grid's diagonal


def sdf_float64(path):
    rewrite(path, sdf=arrays_of(path)["sdf"].astype(np.float64))


def sdf_missing(path):
    rewrite(path, sdf=None)


def sdf_empty_set(path):
    rewrite(path, sdf=np.abs(arrays_of(path)["sdf"]) + 0.1)  # no position reachable


def bbox_swapped(path):
    rewrite(path, bbox=arrays_of(path)["bbox"][:, [1, 0, 2, 3]])  # xmin > xmax


def bbox_shifted(path):
    bbox = arrays_of(path)["bbox"]
    bbox[3, 1] += 2.0  # ordered and finite, but not the box of the sdf's set
    rewrite(path, bbox=bbox)


def lo_shifted(path):
    rewrite(path, lo=arrays_of(path)["lo"] + 1.0)  # another grid than the spec's


def truncated(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def empty(path):
    path.write_bytes(b"")


def not_npz(path):
    path.write_bytes(b"not a table")


def game_value_nan(path):
    v = arrays_of(path)["value"]
    v[1, 3, 4, 2] = np.nan
    rewrite(path, value=v)


def game_value_absurd(path):
    v = arrays_of(path)["value"]
    v[0, 10, 10, 0] = -50.0  # a closest approach below zero
    rewrite(path, value=v)


def game_shares_changed(path):
    rewrite(path, shares=np.array([0.0, 0.5]))


def frt4d_speed_interval(path):
    rewrite(path, speed_interval=np.array([0.0, 30.0]))


# (kind, damage, what the message says)
DAMAGES = [
    ("frt3d", sdf_wrong_shape, r"array 'sdf' has shape \(4, 31, 30\), expected \(4, 31, 31\)"),
    ("frt3d", sdf_nan, r"array 'sdf' has 1 non-finite values \(nan at index \(2, 5, 7\)\)"),
    ("frt3d", sdf_inf, r"array 'sdf' has 1 non-finite values \(inf at index \(1, 0, 0\)\)"),
    ("frt3d", sdf_absurd, r"array 'sdf' has .* beyond the grid's diagonal"),
    ("frt3d", sdf_float64, r"array 'sdf' has dtype float64, expected float32"),
    ("frt3d", sdf_missing, r"array 'sdf' missing"),
    ("frt3d", sdf_empty_set, r"array 'sdf' at step 0 does not hold the reported position"),
    ("frt3d", bbox_swapped, r"array 'bbox' at step 0 is not ordered"),
    ("frt3d", bbox_shifted, r"array 'bbox' at step 3 is .* the sdf's set spans"),
    ("frt3d", lo_shifted, r"array 'lo' is .* the spec's grid implies"),
    ("frt3d", truncated, r"unreadable npz, truncated or corrupt \(BadZipFile"),
    ("frt3d", empty, r"empty file \(0 bytes\)"),
    ("frt3d", not_npz, r"not an npz archive"),
    ("frt4d", frt4d_speed_interval, r"array 'speed_interval' is \[0.0, 30.0\], the spec says \[0.0, 3.0\]"),
    ("game", game_value_nan, r"array 'value' has 1 non-finite values \(nan at index \(1, 3, 4, 2\)\)"),
    ("game", game_value_absurd, r"array 'value' has 1 values outside \[max\(0, \|p\| - T\), \|p\|\]"),
    ("game", game_shares_changed, r"array 'shares' is \[0.0, 0.5\], the spec says \[0.0, 1.0\]"),
    ("game", truncated, r"unreadable npz, truncated or corrupt"),
    ("game", empty, r"empty file \(0 bytes\)"),
]
IDS = [f"{kind}-{damage.__name__}" for kind, damage, _ in DAMAGES]


def damaged_copy(sound, kind, damage, cache_dir):
    spec, arrays, data = sound[kind]
    path = cache_dir / spec.filename
    path.write_bytes(data)
    damage(path)
    return spec, arrays, path


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind, damage, problem", DAMAGES, ids=IDS)
def test_damaged_table_is_rebuilt_with_a_warning(sound, kind, damage, problem, tmp_path, caplog):
    """(a) wrong shapes, (b) NaN / impossible values, (c) truncated, (d) empty: rebuilt, the
    warning naming the file and the problem; the rebuilt table is the fresh build."""
    spec, fresh, path = damaged_copy(sound, kind, damage, tmp_path)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        table = tables.load_tables([spec], tmp_path, progress=False)[0]
    warned = [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warned) == 1, warned
    assert warned[0].startswith(f"{path}: ") and re.search(problem, warned[0]) and "rebuilding" in warned[0], warned[0]
    assert table.path == path
    rebuilt = arrays_of(path)
    assert set(rebuilt) - {"spec"} == set(fresh)
    for k, v in fresh.items():
        np.testing.assert_array_equal(rebuilt[k], v, err_msg=k)
    np.testing.assert_array_equal(table.value if kind == "game" else table.sdf, fresh["value" if kind == "game" else "sdf"])
    assert not list(tmp_path.glob(".*.tmp"))
    # and the rebuilt file loads without a rebuild
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        tables.load_tables([spec], tmp_path, build=False)
    assert not caplog.records


@pytest.mark.parametrize("kind, damage, problem", DAMAGES, ids=IDS)
def test_damaged_table_is_refused_without_build(sound, kind, damage, problem, tmp_path):
    """(e) ``build=False``: an error naming the file and the problem; the file is left as it is."""
    spec, _, path = damaged_copy(sound, kind, damage, tmp_path)
    before = path.read_bytes()
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": " + problem) as e:
        tables.load_tables([spec], tmp_path, build=False)
    assert isinstance(e.value, tables.TableCacheError) and e.value.path == path
    assert "python -m sparq.evaluation.baselines.build" in str(e.value)
    assert path.read_bytes() == before


def test_sound_tables_pass_validation(sound):
    """The checks accept what the solvers build (no table would be rebuilt at every use)."""
    for spec, arrays, _ in sound.values():
        tables.validate_table(spec, arrays, "fresh.npz")


def test_interrupted_write_keeps_the_old_file(sound, tmp_path, monkeypatch):
    """Writes go to a temporary file renamed over the table: a write that fails midway leaves the
    previous file whole and no temporary file behind."""
    spec, arrays, data = sound["frt3d"]
    path = tmp_path / spec.filename
    path.write_bytes(data)

    def fail(f, **kw):
        f.write(b"PK\x03\x04partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail)
    with pytest.raises(OSError, match="disk full"):
        tables._save(path, arrays, spec)
    assert path.read_bytes() == data and not list(tmp_path.glob(".*.tmp"))
