"""Keeping the arrival path in the CPU's caches while the loop waits for its next deadline.

On a machine whose other work evicts this process's code and data from the caches while
it sleeps (the 2-core virtual machine of docs/benchmarks.md), the first location after a
long wait is decoded and accepted many times slower than one that follows another closely:
``decode_payload`` of one location takes 7 µs back to back, 14–22 µs after 1 ms asleep,
22–40 µs after 10 ms and 106–255 µs after 100 ms. At 10 Hz every location comes after such
a wait, and its way from Zenoh's callback into the cycle took 0.53 ms at the median (0.15 ms
of it decoding, 0.20 ms accepting; docs/benchmarks.md, session 8), against a target of 1 ms
for all of put → in the planner's window.

:class:`ArrivalWarmer` runs the same code on a canned location, now and then while the
loop is idle (:class:`~scand.daemon.loop.Loop` calls it every ``warm_every_s`` of an idle
wait): :func:`~scand.toolpath.decode_payload` of a JSON and a msgpack location, and
:meth:`Cycle.accept <scand.daemon.cycle.Cycle.accept>` of one of them into a scratch cycle of
the same cell (a fresh one every ``RENEW_AFTER`` locations, so it stays small). Nothing it
does reaches the daemon's cycle, planner, links or bus. A warm-up costs ~50 µs warm;
every 5 ms that is about 1 % of a core.
"""

from __future__ import annotations

import msgspec

from scand.cell import Cell
from scand.daemon.cycle import Cycle
from scand.toolpath import Location, Rejection, decode_payload, encode_location

__all__ = ["RENEW_AFTER", "ArrivalWarmer"]

RENEW_AFTER = 1000
"""Locations a scratch cycle takes before it is replaced by a fresh one."""

_PATH = "warm-up"  # the scratch path's id


class ArrivalWarmer:
    """One call: the arrival path's code once, on a canned location (see the module
    docstring). ``cell``: the daemon's (its Δt decodes, its map extends)."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        loc = Location(seq=0, xyz=[0.0, 0.0, 0.0], ypr=[0.0, 0.0, 0.0], path=_PATH)
        self._payloads = [(enc, encode_location(loc, enc)) for enc in ("json", "msgpack")]
        self._cycle = Cycle(cell, "warm-up")
        self._seq = 0
        self.calls = 0  # warm-ups run

    def __call__(self) -> None:
        if self._seq >= RENEW_AFTER:
            self._cycle, self._seq = Cycle(self.cell, "warm-up"), 0
        items: list[Location | Rejection] = []
        for encoding, payload in self._payloads:
            items = decode_payload(payload, encoding, dt=self.cell.dt)
        fed = [msgspec.structs.replace(item, seq=self._seq) for item in items
               if isinstance(item, Location)]
        self._seq += len(fed)
        self._cycle.accept(fed, checked=True)
        self.calls += 1

    @property
    def scratch(self) -> Cycle:
        """The scratch cycle the warm-ups feed (for tests: never the daemon's)."""
        return self._cycle
