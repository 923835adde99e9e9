"""The root of every error the project raises on purpose: each says, in one line, what is wrong.

A caller that turns failures into one line for the user (the command lines) catches
``PoetError``; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class PoetError(Exception):
    """An input, file, peer or state that this project refuses, with a message naming it."""
