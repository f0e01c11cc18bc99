"""Graceful shutdown of the server on SIGTERM (or Ctrl-C).

uvicorn's own shutdown closes every WebSocket at once (close 1012): a message being
stored when the signal came would be committed but never acknowledged. This server first
stops accepting connections, then lets each ingest socket finish the message it is
storing and send its ack, closes it with 1012 and a reason, and only then runs uvicorn's
shutdown (the app's lifespan end: the log writer drains, each learner learns what is in
the log and writes its final checkpoint).
"""

from __future__ import annotations

import logging
import time

import uvicorn

log = logging.getLogger("hordewatch")


class GracefulServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, app, drain_seconds: float, after_shutdown=None):
        super().__init__(config)
        self.hordewatch_app = app
        self.drain_seconds = drain_seconds
        self.shutdown_started: float | None = None
        # Called (in a thread) once the app has shut down, before the process exits: uvicorn
        # re-raises a captured SIGTERM when run() returns, so code after run() may never run.
        self.after_shutdown = after_shutdown

    async def shutdown(self, sockets=None) -> None:
        self.shutdown_started = time.monotonic()
        for server in self.servers:  # stop accepting new connections first
            server.close()
        runtime = getattr(self.hordewatch_app.state, "runtime", None)
        if runtime is not None:
            open_sockets = await runtime.ingest.drain(self.drain_seconds)
            log.info("shutdown: ingest drained in %.3f s (%d sockets still open)",
                     time.monotonic() - self.shutdown_started, open_sockets)
        await super().shutdown(sockets)
        if self.after_shutdown is not None:
            import asyncio

            await asyncio.to_thread(self.after_shutdown)
        log.info("shutdown: done in %.3f s", time.monotonic() - self.shutdown_started)
