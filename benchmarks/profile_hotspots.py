"""Where the time goes in trfcd's hot paths: pyinstrument call trees of the parts `trfcd bench` times.

    .venv/bin/python benchmarks/profile_hotspots.py [step|nls|replay|daemon ...] [--scenario sine_steer]
        [--log out/bench/drive_600s_*.log] [--seconds 20] [--html DIR]

step    Estimator.step over a simulated scenario (the whole chain, as the daemon calls it)
nls     NlsFitter.fit on that scenario's windows with all four wheels excited
replay  trfcd.replay.replay over the bench's recorded drive log (the first --seconds of it)
daemon  the real Daemon on the virtual bus, fed at real time for --seconds (the asyncio loop thread only)

pyinstrument samples the Python stack (1 ms interval by default), so self times of numpy calls show up under the
trfcd function that calls them. Needs pyinstrument (in the venv: `.venv/bin/pip install pyinstrument`).
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path

from trfcd import bench


def _profiler(interval_s: float):
    try:
        from pyinstrument import Profiler
    except ImportError:  # pragma: no cover - tool dependency
        sys.exit("profile_hotspots needs pyinstrument: .venv/bin/pip install pyinstrument")
    return Profiler(interval=interval_s)


def _show(name: str, prof, html: Path | None) -> None:
    text = prof.output_text(unicode=False, color=False, show_all=False)
    sys.stdout.write(f"\n===== {name} =====\n{text}\n")
    if html is not None:
        html.mkdir(parents=True, exist_ok=True)
        (html / f"{name}.html").write_text(prof.output_html())


def profile_step(scenario: str, interval_s: float, html: Path | None) -> None:
    from trfcd.estimation.pipeline import Estimator

    data = bench.load_data([scenario])
    try:
        model = bench.load_model()
    except Exception as exc:  # no shipped model yet: the estimator runs NLS-only
        sys.stdout.write(f"no TDNN model ({exc}); profiling the NLS-only estimator\n")
        model = None
    est = Estimator(data.vehicle, model=model)
    prof = _profiler(interval_s)
    with bench.gc_off():
        prof.start()
        for s in data.samples[0]:
            est.step(s)
        prof.stop()
    _show(f"step_{scenario}", prof, html)


def profile_nls(scenario: str, interval_s: float, html: Path | None) -> None:
    from trfcd.estimation.pipeline import Estimator

    data = bench.load_data([scenario])
    est = Estimator(data.vehicle, model=None)
    fitter = est.nls.fitter
    idx = data.excited_all(est.alpha_threshold_rad)
    prof = _profiler(interval_s)
    with bench.gc_off():
        prof.start()
        for _ in range(3):
            for i in idx:
                fitter.fit(data.alpha[i], data.fy[i], data.fz[i])
        prof.stop()
    _show(f"nls_{scenario}", prof, html)


def _short_log(log: Path, seconds: float, tmp: Path) -> Path:
    """The first `seconds` of a candump log."""
    out = tmp / f"first_{seconds:.0f}s.log"
    n = int(seconds * 700)  # 7 input frames per 10 ms cycle
    with log.open() as src, out.open("w") as dst:
        for i, line in enumerate(src):
            if i >= n:
                break
            dst.write(line)
    return out


def profile_replay(log: Path, seconds: float, interval_s: float, html: Path | None) -> None:
    from trfcd.replay import replay

    _, comp = bench._components()
    with tempfile.TemporaryDirectory() as tmp:
        short = _short_log(log, seconds, Path(tmp))
        prof = _profiler(interval_s)
        prof.start()
        res = replay(short, comp, keep=False, reader_process=False)  # one process: the profile sees every stage
        prof.stop()
    sys.stdout.write(f"replay: {res.bus_s:.1f} s of log in {res.wall_s:.2f} s = {res.x_realtime:.1f}x real time\n")
    _show("replay", prof, html)


def profile_daemon(log: Path, seconds: float, interval_s: float, html: Path | None) -> None:
    sched = bench.make_schedule(log, int(seconds / 0.01), speed=1.0)
    prof = _profiler(interval_s)
    prof.start()
    run = asyncio.run(bench.run_daemon_on_bus(sched))
    prof.stop()
    lat = bench.percentiles_us(run.latency_ns())
    sys.stdout.write(f"daemon: cycle latency {lat} over {run.latency_ns().size} cycles\n")
    _show("daemon", prof, html)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("parts", nargs="*", default=["step", "nls", "replay"], help="step nls replay daemon")
    p.add_argument("--scenario", default="sine_steer")
    p.add_argument("--log", type=Path, default=None, help="candump log (default: the bench's cached 600 s drive)")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of log for replay/daemon")
    p.add_argument("--interval", type=float, default=0.0005, help="sampling interval, s")
    p.add_argument("--html", type=Path, default=None, help="also write pyinstrument HTML reports here")
    args = p.parse_args()
    log = args.log
    if log is None and {"replay", "daemon"} & set(args.parts):
        log, _ = bench.drive_log(bench.DEFAULT_CACHE, 600.0)
    for part in args.parts:
        if part == "step":
            profile_step(args.scenario, args.interval, args.html)
        elif part == "nls":
            profile_nls(args.scenario, args.interval, args.html)
        elif part == "replay":
            profile_replay(log, args.seconds, args.interval, args.html)
        elif part == "daemon":
            profile_daemon(log, args.seconds, args.interval, args.html)
        else:
            p.error(f"unknown part {part!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
