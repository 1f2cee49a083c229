"""The state of a ``manyhands deploy`` run for a monitor (the web console's page): phase, episode, step, safety events."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable

LAST_EVENTS = 8  # safety events in each state (the newest)


class DeployStatus:
    """The run's state for a monitor (the web console's page): phase, episode, step, the safety events.

    Each :meth:`update` hands the monitor a new JSON-ready dict. The safety layer's event
    counts are recounted at most :attr:`EVENT_PERIOD` apart (they may number thousands).
    """

    EVENT_PERIOD = 0.1  # s

    def __init__(self, options, monitor: Callable[[dict], None] | None, slow: bool) -> None:
        """``options``: the run's DeployOptions; ``slow``: whether the safety layer is in slow mode."""
        self.monitor = monitor
        o = options
        self.state: dict = {"phase": "starting", "robot": o.robot, "task": o.task, "object": o.object,
                            "episodes": 1 if o.dry_run else o.episodes, "dry_run": o.dry_run, "slow": slow,
                            "episode": None, "step": None, "steps": None, "elapsed_s": None, "stopped": None,
                            "event_counts": {}, "last_events": []}
        self._counted = -math.inf

    def update(self, phase: str | None = None, safe=None, **values) -> None:
        """Change ``phase`` and ``values``, recount the events of ``safe`` (a SafeRobot; when due), hand it over."""
        if self.monitor is None:
            return
        state = {**self.state, **values}
        if phase is not None:
            state["phase"] = phase
        now = time.monotonic()
        if safe is not None and (now - self._counted >= self.EVENT_PERIOD or phase is not None):
            self._counted = now
            events = list(safe.events)
            state["event_counts"] = dict(Counter(e.kind for e in events))
            state["last_events"] = [event_row(e) for e in events[-LAST_EVENTS:]]
        self.state = state
        self.monitor(state)


def event_row(event) -> dict:
    """A safety event as JSON-ready values."""
    return {"t": round(float(event.t), 4), "kind": event.kind, "detail": event.detail}
