"""``python simulate.py`` and its output folder: one run per folder (claimed by a recorded config,
``resume=true`` only with the same config), SIGTERM ending the worker processes as SIGINT does,
and a filmstrip of an episode that is not run refused up front (issue 29, item 6)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError
from sparq.evaluation.closed_loop import run as run_mod
from sparq.evaluation.closed_loop.config import SimulateConfig
from sparq.evaluation.closed_loop.run import simulate

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
OUTPUTS = ["closed_loop.md", "closed_loop.csv", "closed_loop.json", "episodes.json", "filmstrip.png", "chunks"]
TINY = ["arms.sparq=false", "arms.baselines=[]", "episodes.count=1", "episodes.duration=1.0", "workers=1",
        "figures.filmstrip=false", "metrics.replicates=10"]


def _cfg(out_dir: Path | str, *overrides: str) -> DictConfig:
    """A one-episode, one-second, one-process run without checkpoint, tables or filmstrip."""
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("simulate", overrides=["paths.output_dir=.", "paths.root_dir=.", f"out_dir={out_dir}",
                                              *TINY, *overrides])


@pytest.mark.parametrize("name", [*OUTPUTS, "simulate_config.yaml"])
def test_a_folder_holding_simulate_output_is_refused_naming_it(tmp_path: Path, name: str) -> None:
    out = tmp_path / "run_a"
    out.mkdir()
    (out / name).write_text("run A")
    with pytest.raises(ConfigError, match=rf"out_dir: {out}.*{name}.*resume=true"):
        simulate(_cfg(out))
    assert (out / name).read_text() == "run A"
    assert sorted(p.name for p in out.iterdir()) == [name]  # nothing written beside run A's file


def test_the_config_is_recorded_before_any_work_and_hydra_files_do_not_count(tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "run"
    (out / ".hydra").mkdir(parents=True)  # Hydra makes these in its run folder before the app runs
    (out / ".hydra" / "config.yaml").write_text("{}")
    (out / "simulate.log").write_text("")

    def fail(*args, **kwargs):
        raise RuntimeError("episodes")

    monkeypatch.setattr(run_mod, "run_episodes", fail)
    with pytest.raises(RuntimeError, match="episodes"):
        simulate(_cfg(out, "episodes.seed=3"))
    recorded = OmegaConf.load(out / "simulate_config.yaml")
    assert recorded.episodes.seed == 3 and recorded.out_dir == str(out) and recorded.resume is False


def test_an_interrupted_run_resumes_to_the_same_table_as_an_uninterrupted_one(tmp_path: Path, monkeypatch) -> None:
    more = ["episodes.count=4", "chunk=1", "episodes.duration=2.0", "metrics.replicates=200"]
    whole = tmp_path / "whole"
    simulate(_cfg(whole, *more))
    # the same run, killed during its third chunk
    out = tmp_path / "cut"
    real, calls = run_mod._worker_run, []

    def dies_on_the_third(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(run_mod, "_worker_run", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        simulate(_cfg(out, *more))
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["00000.json", "00001.json"]
    assert not any((out / n).exists() for n in OUTPUTS[:4])  # an unfinished run never looks finished
    monkeypatch.setattr(run_mod, "_worker_run", real)
    with pytest.raises(ConfigError, match="resume=true"):
        simulate(_cfg(out, *more))
    ran = []
    monkeypatch.setattr(run_mod, "_worker_run", lambda *a, **k: ran.append(a[1]) or real(*a, **k))
    agg = simulate(_cfg(out, *more, "resume=true"))
    assert ran == [[2], [3]] and agg["episodes_run_now"] == 2  # the finished chunks were not run again
    assert (out / "episodes.json").read_text() == (whole / "episodes.json").read_text()
    assert (out / "closed_loop.csv").read_text() == (whole / "closed_loop.csv").read_text()


@pytest.mark.parametrize("edit", ["garbled", "other_episodes", "other_arms", "missing_metric"])
def test_a_chunk_file_that_is_not_the_chunks_is_refused_naming_it(tmp_path: Path, edit: str) -> None:
    import json

    out = tmp_path / "run"
    simulate(_cfg(out))
    chunk = out / "chunks" / "00000.json"
    rows = json.loads(chunk.read_text())
    if edit == "garbled":
        chunk.write_text(chunk.read_text()[:40])
    else:
        if edit == "other_episodes":
            rows["episodes"][0][0] = 7
        elif edit == "other_arms":
            rows["episodes"][0][1].pop("oracle")
        else:
            rows["episodes"][0][1]["perfect"].pop("progress")
        chunk.write_text(json.dumps(rows))
    before = (out / "episodes.json").read_text()
    with pytest.raises(ConfigError, match=rf"resume: {chunk}: .*delete it"):
        simulate(_cfg(out, "resume=true"))
    assert (out / "episodes.json").read_text() == before  # nothing written over the finished run


def test_resume_redoes_a_run_with_the_same_config_and_refuses_another_naming_the_keys(tmp_path: Path) -> None:
    out = tmp_path / "run"
    simulate(_cfg(out))
    written = {p.name for p in out.iterdir()}
    assert {"closed_loop.md", "closed_loop.json", "episodes.json", "simulate_config.yaml"} <= written
    with pytest.raises(ConfigError, match="resume=true"):  # the same config, without resume
        simulate(_cfg(out))
    (out / "closed_loop.md").write_text("stale")
    # the same folder spelt another way, other threads: the same run
    simulate(_cfg(f"{out}/", "resume=true", "monitor.threads=2"))
    assert (out / "closed_loop.md").read_text() != "stale"  # the outputs are replaced
    before = (out / "episodes.json").read_text()
    with pytest.raises(ConfigError, match=r"resume: .*another config \(episodes\.seed: 0 -> 1, "
                                          r"perception_failure\.onset: 0\.0 -> 0\.5\)"):
        simulate(_cfg(out, "resume=true", "episodes.seed=1", "perception_failure.onset=0.5"))
    assert (out / "episodes.json").read_text() == before
    assert OmegaConf.load(out / "simulate_config.yaml").episodes.seed == 0


def test_resume_refuses_output_without_a_recorded_config(tmp_path: Path) -> None:
    out = tmp_path / "old"
    out.mkdir()
    (out / "closed_loop.json").write_text("{}")  # e.g. a run from before the claim
    with pytest.raises(ConfigError, match=rf"resume: {out} holds simulate output .*no simulate_config\.yaml"):
        simulate(_cfg(out, "resume=true"))


@pytest.mark.parametrize("episode", [1, 7, -1])
def test_a_filmstrip_of_an_episode_not_run_is_refused_up_front(tmp_path: Path, episode: int) -> None:
    pattern = rf"figures\.episode: episode {episode} is not run: episodes\.count=1 runs episodes 0\.\.0"
    with pytest.raises(ConfigError, match=pattern):
        SimulateConfig.from_conf(_cfg(tmp_path, f"figures.episode={episode}"), 0.1)
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=pattern):
        simulate(_cfg(out, "figures.filmstrip=true", f"figures.episode={episode}"))
    assert not (out / "simulate_config.yaml").exists()  # a refused config claims nothing
    assert SimulateConfig.from_conf(_cfg(tmp_path, "figures.episode=0"), 0.1).figures.episode == 0


def _alive(procs: list[psutil.Process]) -> list[psutil.Process]:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def test_sigterm_ends_the_worker_processes_and_resource_trackers(tmp_path: Path) -> None:
    """simulate.py with 2 loky workers, SIGTERM once they exist: nothing of it may run on."""
    cmd = [sys.executable, str(REPO / "simulate.py"), *[o for o in TINY if not o.startswith("workers")],
           "episodes.count=1000", "workers=2", "chunk=1", f"out_dir={tmp_path / 'out'}",
           f"hydra.run.dir={tmp_path / 'run'}"]
    log = open(tmp_path / "stderr", "w+")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=log)
    parent = psutil.Process(proc.pid)
    family: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            family = parent.children(recursive=True)
            workers = [p for p in family if "loky" in " ".join(p.cmdline()) and "resource_tracker" not in
                       " ".join(p.cmdline())]
            if len(workers) >= 2:
                break
            time.sleep(0.2)
        else:
            err = (tmp_path / "stderr").read_text()[-2000:]
            pytest.fail(f"no 2 loky workers within 60 s (rc {proc.poll()}): {err}")
        time.sleep(1.0)
        family = parent.children(recursive=True)
        assert any("resource_tracker" in " ".join(p.cmdline()) for p in family)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        assert rc != 0
        _, alive = psutil.wait_procs(_alive(family), timeout=10)
        left = [(p.pid, " ".join(p.cmdline())[-80:]) for p in _alive(alive)]
        assert not left, f"still running after SIGTERM: {left}"
    finally:
        for p in _alive([*family, parent]):
            p.kill()
        proc.wait(timeout=10)
        log.close()
