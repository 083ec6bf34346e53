"""When the plant node sends each of its frames: the DBC's cycle times, staggered within the period.

One home for the schedule, so the plant node and MIL's copy of its trip frames
(``btms_hil.mil.TripFrames``) send the same frames at the same plant times.  A message goes out
``STAGGER_LEAD`` plant steps before each boundary of its cycle (capped by the cycle's steps), so
that the period's frames fall on consecutive steps ending with PLANT_STATUS on the boundary and
no step carries more than one frame where the period has room (docs/contract.md, staggered
frames); step 0 sends every message (the start-up burst).  Pure: no bus, no clock.
"""
from __future__ import annotations

import math

from dbc import message_names

#: the frames whose place in the period is chosen (docs/contract.md): PLANT_STATUS on the boundary,
#: the measurements right before it (one step old at the ECU's sample), then the trip frames and DIAG
PLACED = ("PLANT_STATUS", "PLANT_MEASUREMENTS", "PLANT_BATTERY", "TRIP_PREVIEW", "TRIP_HORIZON", "PLANT_DIAG")


def stagger_lead(plant_messages) -> dict[str, int]:
    """Steps before its period's boundary each frame goes out on: PLACED's order, then every other
    frame the DBC gives the plant one step earlier each, in DBC order (so a new plant message
    needs no line here: the DBC and its frame in plant_sim/node.py)."""
    names = list(plant_messages)
    order = [n for n in PLACED if n in names] + [n for n in names if n not in PLACED]
    return {n: i for i, n in enumerate(order)}


#: steps before its period's boundary each frame the DBC gives the plant goes out on
STAGGER_LEAD = stagger_lead(message_names(sender="PLANT"))
#: the plant's frames in the order they go out within one step: earliest placed first, STATUS last
SEND_ORDER = tuple(sorted(STAGGER_LEAD, key=lambda n: (n == "PLANT_STATUS", STAGGER_LEAD[n])))


class FrameSchedule:
    """The frames due on each plant step for cycle times ``cycles_us`` (message -> us, each a
    multiple of ``step_us``), in ``order`` (a sub-sequence of SEND_ORDER)."""

    def __init__(self, step_us: int, cycles_us: dict[str, int], order=SEND_ORDER):
        self.step_us = int(step_us)
        self.order = tuple(n for n in order if n in cycles_us)
        phase = {}
        for name in self.order:
            cyc = cycles_us[name]
            phase[name] = (cyc - min(STAGGER_LEAD[name], cyc // self.step_us - 1) * self.step_us) % cyc
        self.phase_us = phase
        hyper = math.lcm(*(cycles_us[n] for n in self.order)) // self.step_us if self.order else 1
        self._table = tuple(tuple(n for n in self.order if (j * self.step_us) % cycles_us[n] == phase[n])
                            for j in range(hyper))

    def due(self, k: int) -> tuple[str, ...]:
        """The frames step ``k`` sends (step 0: every message)."""
        return self.order if k == 0 else self._table[k % len(self._table)]
