"""`indoornav serve` ends what it started: on SIGTERM and SIGINT within 10 s, and when it
is killed (its children die with it), leaving no process running; `Embedded.stop` ends a
child that ignores SIGTERM and the processes that child started."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest

from indoornav.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
# What the brief of `serve` promises: everything it started is gone this long after it was
# told to stop.
STOP_BUDGET_S = 10.0


def _running(p: psutil.Process) -> bool:
    """Alive and not a zombie (a zombie runs nothing; its parent or init reaps it)."""
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _left_running(procs: list[psutil.Process], budget: float) -> list[str]:
    deadline = time.monotonic() + budget
    while True:
        alive = [p for p in procs if _running(p)]
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    out = []
    for p in alive:
        try:
            out.append(f"{p.pid} {' '.join(p.cmdline())[:120]}")
        except psutil.Error:
            out.append(str(p.pid))
    return out


def _start_serve(tmp_path: Path) -> tuple[subprocess.Popen, Path, int]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("INDOORNAV_")}
    env["INDOORNAV_HOME"] = str(tmp_path)
    env["RAY_AUTH_MODE"] = "disabled"
    err = tmp_path / "serve.err"
    with open(err, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "indoornav", "serve", "--port", str(port)],
            cwd=ROOT, env=env, stderr=f, stdout=subprocess.DEVNULL,
        )  # fmt: skip
    deadline = time.monotonic() + 90
    while True:
        assert proc.poll() is None, err.read_text()
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, err.read_text()
        time.sleep(0.3)
    return proc, err, port


def _tree(pid: int) -> list[psutil.Process]:
    """The process and every descendant, waiting until the worker is up (it is started
    before the gateway listens, but give its own children a moment)."""
    root = psutil.Process(pid)
    kids = root.children(recursive=True)
    names = {" ".join(k.cmdline()) for k in kids}
    assert any("redis-server" in n for n in names), names
    assert any("celery" in n for n in names), names
    return [root, *kids]


needs_redis = pytest.mark.skipif(
    shutil.which("redis-server") is None, reason="redis-server not installed"
)


@needs_redis
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_serve_stops_everything_it_started_on_a_signal(tmp_path, sig):
    proc, err, port = _start_serve(tmp_path)
    try:
        tree = _tree(proc.pid)
        t0 = time.monotonic()
        proc.send_signal(sig)
        left = _left_running(tree, STOP_BUDGET_S)
        took = time.monotonic() - t0
        assert not left, f"still running {took:.1f} s after {sig.name}: {left}\n{err.read_text()}"
        code = proc.wait(1)
        # SIGTERM: 128 + 15 as the shell reports a process ended by it; SIGINT: 130.
        assert code == {signal.SIGTERM: 143, signal.SIGINT: 130}[sig], err.read_text()
        with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), 1):
            pass
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@needs_redis
def test_children_die_with_a_killed_serve(tmp_path):
    """SIGKILL leaves serve no chance to stop anything: its children go with it
    (PR_SET_PDEATHSIG), so a killed serve leaves no orphaned Redis or worker."""
    proc, err, _port = _start_serve(tmp_path)
    try:
        tree = _tree(proc.pid)
        proc.kill()
        proc.wait(5)
        left = _left_running(tree[1:], STOP_BUDGET_S)
        assert not left, f"orphaned after SIGKILL: {left}"
    finally:
        for p in _tree_alive(tree):
            p.kill()


def _tree_alive(procs: list[psutil.Process]) -> list[psutil.Process]:
    return [p for p in procs if _running(p)]


# A child that ignores SIGTERM (as a Celery worker in warm shutdown waits for its task)
# and has started a grandchild in its own session that ignores SIGTERM too (as a local Ray
# cluster's processes would outlive it).
_STUBBORN = r"""
import signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
grandchild = subprocess.Popen(
    [sys.executable, "-c",
     "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(600)"],
    start_new_session=True)
print(grandchild.pid, flush=True)
time.sleep(600)
"""


def test_stop_escalates_and_ends_the_descendants(monkeypatch):
    from indoornav.commands import serve

    embedded = serve.Embedded()
    child = embedded.launch("stubborn", [sys.executable, "-c", _STUBBORN],
                            stdout=subprocess.PIPE)  # fmt: skip
    grandchild = psutil.Process(int(child.stdout.readline()))
    tree = [psutil.Process(child.pid), grandchild]
    t0 = time.monotonic()
    embedded.stop()
    took = time.monotonic() - t0
    try:
        assert not _left_running(tree, 1.0), "stop() left a process running"
        assert took < STOP_BUDGET_S, f"stop() took {took:.1f} s"
        assert embedded.procs == []
    finally:
        for p in _tree_alive(tree):
            p.kill()
        child.stdout.close()
