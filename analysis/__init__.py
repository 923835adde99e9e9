"""The ``poet`` command: tools that look at a run's database, running or finished.

Its rooms: ``report`` (one run's page), ``paper`` (the paper's experiments over several
runs), ``video`` (``poet render``) and ``evaluation`` (``poet eval``); here, the command
line, one consistent read-only view of a run (``run``) and ``poet export``.
This package may use both the coordinator's store and the worker's environment, which
the coordinator and worker packages may not use from each other.
"""
