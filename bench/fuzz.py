"""Long fuzzing runs (the suite runs the short ones): schemathesis over the OpenAPI description
and the WebSocket fuzzer, through the same tests with larger sizes.

    python bench/fuzz.py --openapi-examples 500 --ws-messages 200000
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--openapi-examples", type=int, default=500, help="generated cases per operation")
    parser.add_argument("--ws-messages", type=int, default=200_000, help="bad WebSocket messages per database")
    args = parser.parse_args()
    env = {**os.environ, "HORDEWATCH_FUZZ_EXAMPLES": str(args.openapi_examples),
           "HORDEWATCH_FUZZ_WS_MESSAGES": str(args.ws_messages)}
    for test in ("tests/test_fuzz_openapi.py", "tests/test_fuzz_ws.py"):
        started = time.monotonic()
        code = subprocess.call([sys.executable, "-m", "pytest", test, "-q", "-s", "-p", "no:cacheprovider"],
                               cwd=REPO, env=env)
        print(f"{test}: exit {code} in {time.monotonic() - started:.1f} s", flush=True)
        if code:
            sys.exit(code)


if __name__ == "__main__":
    main()
