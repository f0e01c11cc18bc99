"""Local workers: ``hordewatch serve`` on SQLite starting and supervising its own ``hordewatch worker``
processes, so that one command uses the machine's cores (learning in one interpreter tops out
near one core: the GIL).

The workers are ordinary ``hordewatch worker`` processes (:mod:`app.fleet.worker`) on the
server's database and settings: they claim the devices through leases like any other worker,
every derived write fenced. The :class:`LocalWorkers` supervisor

- starts ``count`` of them (the server then learns nothing itself: external learners);
- restarts one that exited (killed, crashed) after a pause that grows while it keeps dying
  (1 s, doubling up to 30 s; back to 1 s after a minute alive); its devices move to the
  others meanwhile (lease expiry) and come back as leases balance;
- stops them with SIGTERM when the server stops (each writes its final checkpoints and
  releases its leases, within ``worker_stop_seconds``), SIGKILL after a grace period.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("hordewatch.fleet")

#: The folder holding the ``app`` package (put on the workers' PYTHONPATH: ``python -m app.cli worker``
#: runs in the server's working directory, so that it reads the same ``.env``).
PACKAGE_ROOT = Path(__file__).resolve().parent.parent.parent
RESTART_PAUSE_S = 1.0
RESTART_PAUSE_MAX_S = 30.0
#: Alive this long, a worker's restart pause is back to the first one.
HEALTHY_AFTER_S = 60.0
#: A worker writes every thread's stack to its stderr on this signal (``app.fleet.worker``); the
#: supervisor sends it to one that did not stop in time, before killing it.
DUMP_STACKS_SIGNAL = signal.SIGUSR1


def _terminate_with_parent() -> None:
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # not Linux: the server's stop() still ends them
        pass


def worker_environment(base: dict[str, str], database_url: str, niceness: int) -> dict[str, str]:
    """The server's environment for its local workers: the same database (resolved), external
    learners, the niceness each takes (:func:`local_worker_niceness`), the ``app`` package importable."""
    path = base.get("PYTHONPATH")
    return {**base, "HORDEWATCH_DATABASE_URL": database_url, "HORDEWATCH_LEARNERS": "external",
            "HORDEWATCH_WORKER_NICENESS": str(niceness),
            "PYTHONPATH": str(PACKAGE_ROOT) + (os.pathsep + path if path else "")}


#: The niceness ``HORDEWATCH_WORKER_NICENESS=auto`` gives each of two or more local workers.
SHARED_HOST_NICENESS = 10


def local_worker_niceness(setting: int | str, count: int) -> int:
    """The niceness of each of ``count`` workers on the server's host: the setting, or for 'auto'
    :data:`SHARED_HOST_NICENESS` from two workers on and 0 for one.

    Two workers and a server on two cores want more than the cores: at 0 the server's event loop waited
    its turn behind the learners and the acknowledgements' p99 went past 100 ms; at 10 the kernel runs
    it first and the learners take what is left (their lag stays within a second or two). A single
    worker has one chunk slot, whose wall time is the fleet's learning rate: niced, it lags about 3 x
    more (Postgres, 400 devices: 16 s against 5 to 7 s)."""
    if setting != "auto":
        return int(setting)
    return SHARED_HOST_NICENESS if count >= 2 else 0


def local_worker_count(setting: int | None, cpu_count: int | None = None) -> int:
    """The number of local workers a setting asks for: ``None`` or a negative value means one per
    core (``os.cpu_count()``), 0 none, N that many."""
    if setting is None or setting < 0:
        return max(1, cpu_count or os.cpu_count() or 1)
    return setting


@dataclass
class _Slot:
    index: int
    process: subprocess.Popen | None = None
    started_at: float = 0.0
    pause_s: float = RESTART_PAUSE_S
    restart_at: float | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)


class LocalWorkers:
    """``count`` supervised ``hordewatch worker`` subprocesses with the environment ``env``."""

    def __init__(self, count: int, env: dict[str, str], stop_seconds: float, poll_seconds: float = 0.5,
                 command: list[str] | None = None):
        self.count = count
        self.env = env
        self.stop_seconds = stop_seconds
        self.poll_seconds = poll_seconds
        self.command = command or [sys.executable, "-m", "app.cli", "worker"]
        self.slots = [_Slot(index) for index in range(count)]
        self._stopping = threading.Event()
        self._stopped = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="local-workers", daemon=True)

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        with self._lock:
            for slot in self.slots:
                self._spawn(slot)
        self._thread.start()
        log.info("started %d local worker(s): pids %s", self.count, self.pids())

    def pids(self) -> list[int]:
        return [slot.process.pid for slot in self.slots if slot.process is not None]

    def restarts(self) -> int:
        return sum(slot.restarts for slot in self.slots)

    def stop(self) -> None:
        """SIGTERM every worker (final checkpoints, leases released), wait ``stop_seconds`` plus a
        grace period, then SIGKILL whatever is left."""
        if self._stopped:
            return
        self._stopped = True
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()
        with self._lock:
            running = [slot.process for slot in self.slots if slot.process is not None and slot.process.poll() is None]
            for process in running:
                try:
                    process.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.stop_seconds + 5.0
            for process in running:
                try:
                    process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("local worker %s did not stop in %.1f s: its threads' stacks follow, then it is "
                                "killed", process.pid, self.stop_seconds + 5.0)
                    try:
                        process.send_signal(DUMP_STACKS_SIGNAL)
                        process.wait(1.0)  # the dump is written from a signal handler: at once
                    except (ProcessLookupError, subprocess.TimeoutExpired):
                        pass
                    process.kill()
                    process.wait()

    # ------------------------------------------------------------------ the supervisor thread
    def _spawn(self, slot: _Slot) -> None:
        # Its own session: a terminal's Ctrl-C reaches the server only (which then stops the
        # workers in order); and SIGTERM when the server dies (Linux: PR_SET_PDEATHSIG), so that a
        # killed server leaves no orphan learning on.
        slot.process = subprocess.Popen(self.command, env=self.env, stdin=subprocess.DEVNULL,
                                        start_new_session=True, preexec_fn=_terminate_with_parent)
        slot.started_at = time.monotonic()
        slot.restart_at = None

    def _run(self) -> None:
        while not self._stopping.wait(self.poll_seconds):
            with self._lock:
                if self._stopping.is_set():
                    return
                now = time.monotonic()
                for slot in self.slots:
                    self._check(slot, now)

    def _check(self, slot: _Slot, now: float) -> None:
        process = slot.process
        if process is not None and process.poll() is None:
            if now - slot.started_at >= HEALTHY_AFTER_S:
                slot.pause_s = RESTART_PAUSE_S
            return
        if slot.restart_at is None:  # it just exited: schedule its restart
            code = process.returncode if process is not None else None
            slot.exits.append(code)
            slot.restart_at = now + slot.pause_s
            log.warning("local worker %s exited with %s: restarting it in %.0f s",
                        process.pid if process else "?", code, slot.pause_s)
            slot.pause_s = min(RESTART_PAUSE_MAX_S, slot.pause_s * 2)
            return
        if now >= slot.restart_at:
            self._spawn(slot)
            slot.restarts += 1
            log.info("local worker restarted: pid %s", slot.process.pid)
