"""POET over Zenoh as a library: run, step and read POET runs from Python (the public API).

Everything a user may import is named in ``__all__`` of this package and of its
modules; the command lines are thin layers over it.
"""

__all__: list[str] = []
