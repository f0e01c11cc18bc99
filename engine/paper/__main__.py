"""``python -m engine.paper``: the same as ``hordewatch reproduce``."""

from engine.paper.cli import main

raise SystemExit(main())
