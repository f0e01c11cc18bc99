"""The paper's reproduction: Günther et al. (2020), TIDBD on the Modular Prosthetic Limb.

Not part of the core engine: it brings a command line, a process pool and plotly HTML,
which the library (``engine/*.py``: pure numpy, numba optional) must not. Nothing in the
core engine imports this package.

- :mod:`engine.paper.experiments`: the four experiments' sizes (``TINY``, ``QUICK``,
  ``FULL``), tasks and summaries, and :func:`~engine.paper.experiments.run_all`;
- :mod:`engine.paper.runs`: one task's runs, each learned through :class:`engine.pipeline.HordePipeline`
  (``learn_batch``), cached under ``runs/`` and scheduled on a process pool;
- :mod:`engine.paper.streams`: the simulated (or recorded) stream of a run, its faults and the
  coder's normalisation of it (fixed healthy ranges by default, or per stream);
- :mod:`engine.paper.findings`: each claim of the paper against ours, with its interval and verdict
  (:mod:`engine.paper.verdicts`: the bootstrap, the tolerances' regions, three outcomes);
- :mod:`engine.paper.report`: ``report.html`` (plotly, self-contained; its figures:
  :mod:`engine.paper.figures`), ``report.md``, ``results.json``;
- :mod:`engine.paper.cli`: ``hordewatch reproduce`` (also ``python -m engine.paper``).
"""
