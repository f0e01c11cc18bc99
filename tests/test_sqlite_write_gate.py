"""The SQLite write gate (app.database.SqliteWriteGate): one holder at a time across threads and
processes, each thread keeping its own handle open between transactions."""

from __future__ import annotations

import subprocess
import sys
import threading

from app.database import SqliteWriteGate


def enter_in_a_thread(gate: SqliteWriteGate) -> tuple[threading.Thread, threading.Event]:
    entered = threading.Event()

    def enter() -> None:
        with gate:
            entered.set()

    thread = threading.Thread(target=enter, daemon=True)
    thread.start()
    return thread, entered


def test_the_gate_excludes_another_thread_and_is_taken_again_with_the_same_handle(tmp_path):
    gate = SqliteWriteGate(str(tmp_path / "x.db"))
    with gate:
        handle = gate._local.handle
        other, entered = enter_in_a_thread(gate)
        assert not entered.wait(0.5)  # held here: the other thread waits
    assert entered.wait(10)  # and enters once this one is out
    other.join(10)
    with gate:  # this thread's next transaction: the handle it kept, not a new one
        assert gate._local.handle is handle and not handle.closed


def test_the_gate_excludes_another_process(tmp_path):
    database = str(tmp_path / "x.db")
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom app.database import SqliteWriteGate\n"
         f"with SqliteWriteGate({database!r}):\n    print('held', flush=True)\n    sys.stdin.readline()\n"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        _, entered = enter_in_a_thread(SqliteWriteGate(database))
        assert not entered.wait(0.5)  # the other process holds it
        holder.stdin.write("release\n")
        holder.stdin.flush()
        assert entered.wait(10)
    finally:
        holder.kill()
        holder.wait(10)
