"""The contact listener: whether the hull touched the ground, and each lower leg's contact.

Box2D calls a listener's PreSolve and PostSolve for every touching contact on every
step, about 2.7 times each per walker-step here.  Through pybox2d's SWIG director each
call crosses into Python and wraps two pointers in new Python objects: about 1 us a
call, 5.5 us of a ~70 us walker-step (measured).  The flags need only the Begin and
End events, which must stay in Python because their order decides a leg's flag.

So each listener's C++ object is given a copy of its class's virtual table in which
the PreSolve and PostSolve entries point to b2ContactListener's own empty methods:
Box2D then calls those C++ no-ops and never enters Python for them, while Begin and
End reach Python exactly as before.  The physics is untouched (PreSolve and PostSolve
had no effect).  The table layout is the Itanium C++ ABI's (Linux, macOS, the BSDs);
it is checked entry by entry and the result is then probed on a small world.  Where a
check fails the listener keeps its Python no-ops: slower, the same episodes.
"""

from __future__ import annotations

import ctypes
import operator
import os
from functools import cache

import Box2D
import numpy as np
from Box2D.b2 import contactListener

HULL_TAG = -1
# The columns of a listener's ``flags``: each lower leg's ground contact, then the hull's.
LEG_FLAGS, HULL_FLAG = (0, 1), 2

_WORD = ctypes.sizeof(ctypes.c_void_p)
# A vtable pointer points past two words (offset to top, type info); then come the
# virtual functions in declaration order: two destructors, BeginContact, EndContact,
# PreSolve, PostSolve, and SWIG's director adds two of its own.
_HEADER = 2
_PRE_SOLVE, _POST_SOLVE = 4, 5
_BASE_ENTRIES = 6
_DIRECTOR_ENTRIES = 8


class ContactFlags(contactListener):
    """Records hull contact (a fall) and the lower legs' ground contact, as gymnasium does.

    Bodies are told apart by ``userData``: HULL_TAG for the hull, 0 and 1 for the lower
    legs, None for everything else.  A leg's flag is set by its last Begin or End event
    (gymnasium's semantics: with two touching fixtures, the end of one clears it).  The
    flags are three floats (LEG_FLAGS, HULL_FLAG), written where they are read: a
    lockstep passes each listener a row of one array for all its walkers
    (``worker.environment.walker_rows``).
    """

    # Only called where the virtual table could not be patched (see the module's docstring):
    # a C builtin with the same two arguments and no effect costs less than a Python no-op.
    PreSolve = PostSolve = staticmethod(operator.is_)

    def __init__(self, flags: np.ndarray | None = None) -> None:
        contactListener.__init__(self)
        self.flags = np.zeros(3) if flags is None else flags
        table = _table_without_solve_callbacks()
        if table is not None:
            _set_vtable(self, table)

    def _mark(self, contact: Box2D.b2Contact, touching: float) -> None:
        for tag in (contact.fixtureA.body.userData, contact.fixtureB.body.userData):
            if tag == HULL_TAG:
                if touching:
                    self.flags[HULL_FLAG] = 1.0
            elif tag is not None:
                self.flags[tag] = touching

    def BeginContact(self, contact: Box2D.b2Contact) -> None:  # noqa: N802 (Box2D's name)
        self._mark(contact, 1.0)

    def EndContact(self, contact: Box2D.b2Contact) -> None:  # noqa: N802 (Box2D's name)
        self._mark(contact, 0.0)


def _word(address: int) -> int:
    return ctypes.c_ssize_t.from_address(address).value


def _vtable_words(listener: contactListener, count: int) -> list[int]:
    """``count`` words of the listener's C++ virtual table, its two header words first."""
    vptr = _word(int(listener.this))
    return [_word(vptr + (i - _HEADER) * _WORD) for i in range(count)]


def _set_vtable(listener: contactListener, table: ctypes.Array) -> None:
    ctypes.c_ssize_t.from_address(int(listener.this)).value = ctypes.addressof(table) + _HEADER * _WORD


class _Probe(contactListener):
    """Counts the callbacks it gets, to check that a patched table does what it should."""

    def __init__(self) -> None:
        contactListener.__init__(self)
        self.calls = {"begin": 0, "pre": 0, "post": 0}

    def BeginContact(self, contact: Box2D.b2Contact) -> None:  # noqa: N802 (Box2D's name)
        self.calls["begin"] += 1

    def PreSolve(self, contact: Box2D.b2Contact, manifold: Box2D.b2Manifold) -> None:  # noqa: N802
        self.calls["pre"] += 1

    def PostSolve(self, contact: Box2D.b2Contact, impulse: Box2D.b2ContactImpulse) -> None:  # noqa: N802
        self.calls["post"] += 1


def _probe_calls(table: ctypes.Array | None) -> dict[str, int]:
    """Callbacks made into Python while a box lands on an edge, with or without the table."""
    listener = _Probe()
    if table is not None:
        _set_vtable(listener, table)
    world = Box2D.b2World(contactListener=listener)
    world.CreateStaticBody(shapes=Box2D.b2EdgeShape(vertices=[(-5, 0), (5, 0)]))
    box = Box2D.b2FixtureDef(shape=Box2D.b2PolygonShape(box=(0.5, 0.5)))
    world.CreateDynamicBody(position=(0, 0.6), fixtures=box)
    for _ in range(30):
        world.Step(1 / 50, 6, 2)
    return listener.calls


@cache
def _table_without_solve_callbacks() -> ctypes.Array | None:
    """The director's virtual table with C++ no-ops for PreSolve and PostSolve, or None."""
    if os.name == "nt":  # another C++ ABI: different table layout
        return None
    size = _HEADER + _DIRECTOR_ENTRIES
    base = _vtable_words(contactListener(), _HEADER + _BASE_ENTRIES)
    # One word more: the director's table is followed by the one of its second base
    # (SWIG's Director), whose first word, its offset to top, is minus one word.
    director = _vtable_words(_Probe(), size + 1)
    overridden = all(director[_HEADER + i] != base[_HEADER + i] for i in range(2, _BASE_ENTRIES))
    layout_as_expected = base[0] == 0 and director[0] == 0 and director[size] == -_WORD
    if not (overridden and layout_as_expected):
        return None
    table = (ctypes.c_ssize_t * size)(*director[:size])
    for entry in (_PRE_SOLVE, _POST_SOLVE):
        table[_HEADER + entry] = base[_HEADER + entry]
    before, after = _probe_calls(None), _probe_calls(table)
    works = before["pre"] > 0 and before["post"] > 0 and after == {**before, "pre": 0, "post": 0}
    return table if works else None


def solve_callbacks_skip_python() -> bool:
    """Whether PreSolve and PostSolve run as C++ no-ops on this platform (for tests, benchmarks)."""
    return _table_without_solve_callbacks() is not None
