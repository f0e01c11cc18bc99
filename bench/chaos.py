"""Long fault runs: SIGKILL at random moments many times (per database), SIGTERM stop time,
Postgres restart, through tests/test_faults_under_load.py with more kills.

    python bench/chaos.py --kills 100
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
    parser.add_argument("--kills", type=int, default=100, help="SIGKILLs per database")
    args = parser.parse_args()
    env = {**os.environ, "HORDEWATCH_CHAOS_KILLS": str(args.kills)}
    started = time.monotonic()
    code = subprocess.call([sys.executable, "-m", "pytest", "tests/test_faults_under_load.py", "-q", "-s",
                            "-p", "no:cacheprovider"], cwd=REPO, env=env)
    print(f"chaos: exit {code} in {time.monotonic() - started:.1f} s ({args.kills} kills per database)")
    sys.exit(code)


if __name__ == "__main__":
    main()
