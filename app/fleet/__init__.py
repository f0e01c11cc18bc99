"""The fleet domain: which worker process learns which device.

Leases in the database (``leases``: per device an owner, a fencing epoch and an expiry) and a
small heartbeat table of the workers (``workers``) are the whole coordination: the database
already holds the log, so it is the coordinator too (no protocol of our own). A worker claims
free or expired leases (each claim increments the device's epoch), renews those it holds and
releases them when it stops; every write a learner derives checks, inside its own
transaction, that the lease is still the writer's epoch (:func:`app.fleet.service.check_fence`).
The services know nothing of HTTP; :mod:`app.fleet.worker` is the ``hordewatch worker`` process.
"""
