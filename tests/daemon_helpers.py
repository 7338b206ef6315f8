"""Shared pieces of the daemon tests: an estimator (the shipped model, or random weights until one is shipped),
short simulated drives, and a live run of the daemon on an in-process virtual bus."""

from __future__ import annotations

import asyncio
import dataclasses
import uuid
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from trfcd.config import Config
from trfcd.estimation.tdnn import DEFAULT_MODEL_FILE, TdnnModel
from trfcd.io.outputs import EstimateRecorder
from trfcd.io.pipeline import build_components
from trfcd.io.sdnotify import SdNotifier
from trfcd.params import load_vehicle

TRFC_IDS = (0x300, 0x301, 0x302, 0x303)
STATUS_ID = 0x310


def random_model(seed: int = 0, taps: int = 50) -> TdnnModel:
    """A small random-weights TDNN (the pipeline needs one before trfcd/models/tdnn.npz is shipped)."""
    rng = np.random.default_rng(seed)
    h = 8
    return TdnnModel(
        W1=rng.normal(0, 0.05, (h, 2 * taps)),
        b1=np.zeros(h),
        W2=rng.normal(0, 0.3, (1, h)),
        b2=np.zeros(1),
        x_mean=np.zeros(2 * taps),
        x_std=np.concatenate([np.full(taps, 0.5), np.full(taps, 0.05)]),
        y_mean=0.8,
        y_std=0.2,
        taps=taps,
    )


def has_real_model() -> bool:
    return DEFAULT_MODEL_FILE.exists()


def make_estimator() -> Any:
    from trfcd.estimation.pipeline import Estimator

    model = TdnnModel.load(DEFAULT_MODEL_FILE) if has_real_model() else random_model()
    return Estimator(load_vehicle(), model=model)


def components(cfg: Config | None = None, **kw: Any):
    return build_components(cfg or Config(), estimator=make_estimator(), **kw)


def short_drive(seconds: float = 6.0, mu: float = 0.8, speed_m_s: float = 10.0, seed: int = 5):
    """A steady left turn (not one of the paper's cases), simulated."""
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    base = load_scenario("constant_steer_case1")
    sc = dataclasses.replace(base, name="e2e_turn", duration_s=seconds, speed_m_s=speed_m_s, seed=seed)
    sc = dataclasses.replace(sc, mu=tuple(((0.0, mu),) for _ in range(4)))
    return simulate(sc)


@dataclass
class LiveRun:
    daemon: Any
    estimates: list
    frames: list[can.Message] = field(default_factory=list)

    def by_id(self, frame_id: int) -> list[can.Message]:
        return [m for m in self.frames if m.arbitration_id == frame_id]


async def publish_frames(frames, bus: can.BusABC, speed: float = 10.0, t_first: float | None = None) -> int:
    """Send frames paced by their timestamps at `speed` x real time, without blocking the loop."""
    loop = asyncio.get_running_loop()
    frames = list(frames)
    if not frames:
        return 0
    t_first = frames[0].timestamp if t_first is None else t_first
    wall0 = loop.time()
    sent = 0
    i = 0
    while i < len(frames):
        due = wall0 + (frames[i].timestamp - t_first) / speed
        await asyncio.sleep(max(0.0, due - loop.time()))
        # one cycle's burst at a time
        t_c = frames[i].timestamp
        while i < len(frames) and frames[i].timestamp - t_c < 0.005:
            bus.send(frames[i])
            sent += 1
            i += 1
    return sent


async def run_live(
    frames,
    *,
    comps=None,
    cfg: Config | None = None,
    speed: float = 10.0,
    during=None,
    tail_s: float = 0.2,
    **daemon_kw: Any,
) -> LiveRun:
    """The Daemon on a fresh virtual channel, `frames` published onto it; returns estimates and output frames.

    during: optional coroutine function (daemon) -> None run concurrently with the publishing (fault injection).
    """
    from trfcd.daemon import Daemon

    cfg = cfg or Config()
    channel = f"t-{uuid.uuid4().hex[:10]}"
    rec = EstimateRecorder()
    daemon = Daemon(
        cfg,
        interface="virtual",
        channel=channel,
        components=comps or components(cfg),
        extra_sinks=[rec],
        notifier=SdNotifier(None),  # no systemd here: a no-op notifier
        **daemon_kw,
    )
    task = asyncio.create_task(daemon.run())
    await asyncio.wait_for(daemon.ready.wait(), 10)
    # no can_filters: python-can's software filter makes recv(0) return None on a non-matching frame
    monitor = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    frames = list(frames)
    bridge = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        pub = publish_frames(frames, bridge, speed)
        if during is not None:
            await asyncio.gather(pub, during(daemon))
        else:
            await pub
        # faster than real time the daemon may be behind: let it drain its queue first (bounded), then the tail
        ids = {f["can_id"] for f in daemon.components.decoder.can_filters()}  # what passes the daemon's filters
        expected = sum(1 for m in frames if not m.is_error_frame and m.arbitration_id in ids) if during is None else 0
        for _ in range(500):
            if daemon.health.frames_in >= expected:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(tail_s)
    finally:
        daemon.stop()
        await asyncio.wait_for(task, 5)
        out = []
        while (m := monitor.recv(0)) is not None:
            if 0x300 <= m.arbitration_id <= 0x31F:
                out.append(m)
        monitor.shutdown()
        bridge.shutdown()
    return LiveRun(daemon, rec.estimates, out)
