"""Publish a simulated scenario onto a python-can bus, paced by simulated time, without blocking an event loop."""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

import can

from sim_bridge.frames import iter_cycles, tracked_cycles
from sim_bridge.scenario import Scenario, load_scenario
from sim_bridge.simulate import SimResult, simulate
from trfcd.params import VehicleParams

log = logging.getLogger(__name__)


async def publish(
    scenario: Scenario | SimResult | str | Path,
    bus: can.BusABC,
    speed: float | None = 1.0,
    vehicle: VehicleParams | None = None,
) -> int:
    """Simulate `scenario` (in a worker thread) and send its frames on `bus`, cycle by cycle; returns frames sent.

    speed: 1.0 = real time, K = K times real time, None = as fast as possible (still yielding to the event loop
    after every 10 ms cycle). Frames carry their bus-clock timestamps (a virtual bus created with
    preserve_timestamps=True delivers them unchanged). Pacing follows simulated time from the first cycle.
    """
    if isinstance(scenario, SimResult):
        result = scenario
    else:
        sc = load_scenario(scenario) if isinstance(scenario, str | Path) else scenario
        result = await asyncio.to_thread(simulate, sc, vehicle)
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0 or None, got {speed!r}")
    loop = asyncio.get_running_loop()
    sent = 0
    t_first = float(result.t[0]) if result.n else 0.0
    wall0 = loop.time()
    for frames in iter_cycles(result):
        if speed is not None:
            due = wall0 + (frames[0].timestamp - t_first) / speed
            delay = due - loop.time()
            await asyncio.sleep(max(delay, 0.0))
        else:
            await asyncio.sleep(0)
        for msg in frames:
            bus.send(msg)
            sent += 1
    return sent


def publish_blocking(
    result: SimResult, bus: can.BusABC, speed: float | None = 1.0, progress: bool = False, without: int = 0
) -> int:
    """Send a SimResult's frames on `bus` from this thread, paced by simulated time (speed as in publish; without:
    as frames.iter_cycles)."""
    sent = 0
    t_first = float(result.t[0]) if result.n else 0.0
    wall0 = time.perf_counter()
    for frames in tracked_cycles(result, "publish", progress, without):
        if speed is not None:
            delay = wall0 + (frames[0].timestamp - t_first) / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        for msg in frames:
            bus.send(msg)
            sent += 1
    return sent
