"""The paper's reproduction: Günther et al. (2020), TIDBD on the Modular Prosthetic Limb.

Not part of the core engine: it brings a command line, a process pool and plotly HTML,
which the library (``engine/*.py``: pure numpy, numba optional) must not. Nothing in the
core engine imports this package.

- :mod:`engine.paper.experiments`: the four experiments' sizes (``TINY``, ``QUICK``,
  ``FULL``), tasks and summaries, and :func:`~engine.paper.experiments.run_all`;
- :mod:`engine.paper.runs`: one task's runs, learned with :class:`engine.pipeline.HordePipeline`'s
  normaliser and coder, cached under ``runs/`` and scheduled on a process pool;
- :mod:`engine.paper.streams`: the simulated (or recorded) stream of a run and its faults;
- :mod:`engine.paper.findings`: each claim of the paper against ours;
- :mod:`engine.paper.report`: ``report.html`` (plotly, self-contained), ``report.md``, ``results.json``;
- :mod:`engine.paper.cli`: ``hordewatch reproduce`` (also ``python -m engine.paper``).
"""
