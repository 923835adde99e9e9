"""Tools that look at a run's database: ``poet status`` (and, later, reports and videos).

This package may use both the coordinator's store and the worker's environment, which
the coordinator and worker packages may not use from each other.
"""
