"""Local worker pools: a stage killed with SIGTERM takes its workers with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _children(pid: int) -> set[int]:
    """Live processes whose parent is ``pid`` (from /proc)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
        if fields.get("PPid", "").strip() == str(pid) and not fields.get("State", "").startswith("Z"):
            found.add(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = Path(f"/proc/{pid}/status")
    return not (status.is_file() and "State:\tZ" in status.read_text())


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_a_pool_killed_with_sigterm_takes_its_workers_with_it():
    # Two jobs that would run for a minute each, in two spawned workers.
    code = ("import time; from npmp_studio.parallel import run_jobs; "
            "run_jobs(time.sleep, [60, 60], workers=2, desc='jobs', progress=False)")
    stage = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.time() + 60
        while len(_children(stage.pid)) < 3 and time.time() < deadline:  # two workers and the resource tracker
            time.sleep(0.2)
        workers = _children(stage.pid)
        assert len(workers) >= 2
        time.sleep(1.0)  # the workers have taken their jobs
        stage.send_signal(signal.SIGTERM)
        assert stage.wait(timeout=30) == 128 + signal.SIGTERM
        deadline = time.time() + 30
        while any(_alive(pid) for pid in workers) and time.time() < deadline:
            time.sleep(0.2)
        assert not [pid for pid in workers if _alive(pid)]
    finally:
        if stage.poll() is None:
            stage.kill()
