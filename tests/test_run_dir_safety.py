"""A run directory is used by one process at a time, and an unreadable checkpoint or config is refused with one line
(exit 2) that names the file, leaving the run directory as it was."""

import os
import signal
import subprocess
import sys
import time

import pytest
from recipe_loader import load_recipe, train

from torchrl_cadm.analysis.__main__ import main as analysis_main
from torchrl_cadm.training import checkpoint as ckpt
from torchrl_cadm.training import run_dir as rd
from torchrl_cadm.training.cli import run_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def finished_run(tmp_path):
    """A complete two-iteration tiny run directory."""
    cfg = {"task": "pendulum", "method": "vanilla_dm", "preset": "tiny", "progress": False, "threads": 1,
           "run_dir": str(tmp_path / "run"), "logger": "none"}
    assert train(cfg, verbose=False)["status"] == "complete"
    return str(tmp_path / "run")


def _snapshot(run_dir):
    """Every file of the run directory with its size, modification time and content."""
    out = {}
    for dirpath, _, files in os.walk(run_dir):
        for name in files:
            path = os.path.join(dirpath, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, run_dir)] = (os.path.getsize(path), os.stat(path).st_mtime_ns, f.read())
    return out


def _resume(run_dir, iterations=3):
    return run_config({"resume": run_dir, "protocol": {"iterations": iterations}, "progress": False},
                      load_recipe("vanilla_dm").main, explicit={"resume", "protocol.iterations", "progress"})


def test_a_truncated_checkpoint_is_refused_naming_it_and_nothing_is_written(finished_run, capsys):
    path = os.path.join(finished_run, ckpt.CHECKPOINT_NAME)
    with open(path, "rb") as f:
        head = f.read(1000)
    with open(path, "wb") as f:
        f.write(head)
    before = _snapshot(finished_run)
    with pytest.raises(SystemExit) as exit_info:
        _resume(finished_run)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot read {path!r}: not a complete checkpoint" in err[0] and "1000 bytes" in err[0]
    assert _snapshot(finished_run) == before
    with pytest.raises(ckpt.CorruptCheckpointError):
        ckpt.load_checkpoint(path)


def test_a_config_the_safe_loader_refuses_exits_2_on_resume_and_in_the_analysis(finished_run, capsys):
    config = os.path.join(finished_run, rd.CONFIG_NAME)
    with open(config, "a") as f:
        f.write("extra: !!python/object/apply:os.system ['echo hi']\n")
    before = _snapshot(finished_run)
    with pytest.raises(SystemExit) as exit_info:
        _resume(finished_run)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot read {config!r}: not a plain YAML config" in err[0]
    assert analysis_main([finished_run]) == 2
    assert f"cannot read {config!r}" in capsys.readouterr().err
    assert _snapshot(finished_run) == before


def test_a_second_process_on_a_run_directory_exits_2_naming_the_holder_and_a_dead_one_does_not_block(
        finished_run, capsys):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from torchrl_cadm.training.run_dir import RunDirectoryLock; "
                               f"lock = RunDirectoryLock({finished_run!r}); print('held', flush=True); time.sleep(600)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit) as exit_info:
            _resume(finished_run)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert f"run directory {finished_run!r} is in use by process {holder.pid}" in err
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    out = _resume(finished_run)  # the holder died without releasing anything: its lock is gone with it
    assert out["status"] == "complete" and len(out["iterations"]) == 3
    with pytest.raises(rd.RunDirectoryInUse):  # the resumed run released the lock when it ended, so this one holds it
        held = rd.RunDirectoryLock(finished_run)
        rd.RunDirectoryLock(finished_run)
    held.release()


def test_two_resumes_at_once_one_runs_and_one_is_refused(finished_run):
    """The race of a requeued job beside a manual resume: the one holding the run directory runs on, the other
    exits 2 naming it (then the first is stopped with Ctrl-C, which saves and exits 130)."""
    cmd = [sys.executable, os.path.join(ROOT, "recipes", "vanilla_dm.py"), f"resume={finished_run}",
           "protocol.iterations=500", "progress=false"]
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and first.poll() is None:
            with open(os.path.join(finished_run, rd.LOCK_NAME)) as f:
                if f"process {first.pid} " in f.read():
                    break
            time.sleep(0.2)
        second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    finally:
        first.send_signal(signal.SIGINT)
        out, err = first.communicate(timeout=300)
    assert second.returncode == 2 and f"is in use by process {first.pid}" in second.stderr, second.stderr[-2000:]
    assert first.returncode == 130, err[-2000:]
