"""A real HTTP webhook receiver for the tests: records every POST body it gets, answers 200."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class HookReceiver:
    """Records every POST body it gets; answers 200."""

    def __init__(self):
        self.bodies: list[dict] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with receiver.lock:
                    receiver.bodies.append(body)
                self.send_response(200)
                self.send_header("Content-Length", "0")
                self.end_headers()

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"

    def for_device(self, name: str) -> list[tuple[str, dict]]:
        """(status, alert) of every notified alert of this device, in order."""
        with self.lock:
            return [(alert["status"], alert) for body in self.bodies for alert in body["alerts"]
                    if alert["labels"]["device"] == name]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
