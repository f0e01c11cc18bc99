"""The learning domain: each device's learner thread, its replay and checkpoints, the pruning
of what checkpoints cover, baseline capture and reset on request, and the model and
checkpoint routes.

A learner drives one :class:`engine.monitoring.HordeMonitor` per device (the engine's
pipeline and baseline policy) over the readings log that :mod:`app.ingest` stores; it
persists what learning derives through :mod:`app.monitoring.service` and hands each
snapshot's alert conditions to :func:`app.alerts.service.observe_conditions`. Neither of
those imports this package back.
"""
