"""`hordewatch serve` as a user starts it for the first time."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx

from conftest import REPO, free_port


def test_serve_with_an_admin_token_creates_its_data_folder(tmp_path):
    data_dir = tmp_path / "not" / "there" / "yet"
    port = free_port()
    env = {key: value for key, value in os.environ.items() if not key.startswith("HORDEWATCH_")}
    env.update({"HORDEWATCH_ADMIN_TOKEN": "a-token", "HORDEWATCH_DATA_DIR": str(data_dir),
                "HORDEWATCH_LOG_LEVEL": "info", "PYTHONPATH": str(REPO)})
    server = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port)], cwd=tmp_path,
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and server.poll() is None:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert server.poll() is None, server.stdout.read()[-3000:]
        assert (data_dir / "hordewatch.db").is_file()
        assert not (data_dir / "admin-token").exists()  # the token was given: none generated
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    # Start-up's objects are out of every full collection's walk (app.ops.collector): over 100,000.
    frozen = re.search(r"; (\d+) start-up objects frozen", server.stdout.read())
    assert frozen is not None and int(frozen.group(1)) > 100_000


def test_a_resend_cut_short_keeps_every_unacknowledged_message(tmp_path, mpl_session):
    """The device-side client keeps a message until it is acknowledged, also through a resend
    that the connection drops (before, the resend emptied the list first)."""
    import asyncio

    from app.ingest.client import IngestClient
    from conftest import ServerProcess

    server = ServerProcess(f"sqlite:///{tmp_path / 'hordewatch.db'}", tmp_path / "data")
    server.start()
    try:
        device, token = server.create_device(sensor_spec="mpl-v3")
        frames = mpl_session.frames(0, 40)

        async def scenario():
            client = IngestClient(server.ws_url(device["id"]), token)
            await client.connect()
            server.kill()  # nothing more is acknowledged
            for start in range(0, len(frames), 10):
                try:
                    await client.send(frames[start:start + 10])
                except Exception:
                    pass  # the socket is gone; the message is kept all the same
            await asyncio.sleep(0.5)
            kept = {frame.seq for frame in client.unacked_frames()}
            try:
                await client.resend_unacked()
            except Exception:
                pass  # the connection is closed: the resend stops at its first message
            return kept, {frame.seq for frame in client.unacked_frames()}

        kept_before, kept_after = asyncio.run(scenario())
        assert kept_before and kept_after == kept_before
    finally:
        server.stop()
