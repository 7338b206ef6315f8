"""sim-bridge: simulate scenarios, record them as candump logs + truth CSV, or publish them onto a CAN bus.

sim-bridge list
sim-bridge record SCENARIO --log X.log[.gz] --truth X_truth.csv [--without gnss_velocity,suspension]
sim-bridge run SCENARIO --interface virtual --channel NAME [--realtime | --speed K | --fast] [--without ...]
sim-bridge info SCENARIO          per-wheel ranges of alpha, Fy, Fz and where each wheel saturates
sim-bridge bench                  speed of record and of the batch API
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from trfcd.errors import InterfaceError, TrfcdError

log = logging.getLogger("sim_bridge")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name (configs/scenarios/NAME.toml) or path to a .toml")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's noise seed")
    p.add_argument("--noise-scale", type=float, default=None, help="override the scenario's noise scale")
    p.add_argument("--vehicle", type=Path, default=None, help="base vehicle TOML (default configs/vehicle.toml)")


def _add_without(p: argparse.ArgumentParser) -> None:
    from trfcd.argtypes import optional_inputs

    p.add_argument(
        "--without",
        type=optional_inputs,
        default=0,
        metavar="INPUT[,INPUT]",
        help="a car without these sensors, their messages not sent: suspension, gnss_velocity, wheel_speed, torque",
    )


def _load(args: argparse.Namespace):
    import dataclasses

    from sim_bridge.scenario import load_scenario
    from trfcd.params import load_vehicle

    sc = load_scenario(args.scenario)
    changes = {}
    if args.seed is not None:
        if args.seed < 0:
            raise TrfcdError(f"--seed: must be >= 0, got {args.seed}")
        changes["seed"] = args.seed
    if args.noise_scale is not None:
        if not 0 <= args.noise_scale <= 100:  # NaN fails too
            raise TrfcdError(f"--noise-scale: must be a number in [0, 100], got {args.noise_scale}")
        changes["noise_scale"] = args.noise_scale
    if changes:
        sc = dataclasses.replace(sc, **changes)
    vehicle = load_vehicle(args.vehicle) if args.vehicle else None
    return sc, vehicle


def cmd_list(args: argparse.Namespace) -> int:
    from sim_bridge.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:<28} {sc.duration_s:6.1f} s  {sc.speed_m_s:5.1f} m/s  {sc.description}")
    return 0


def record(
    scenario, vehicle, log_path: Path | None, truth_path: Path | None, progress: bool = True, without: int = 0
) -> dict:
    """Simulate and write the candump -L log and the truth CSV; returns timing figures (s). without: Input bits of
    sensors the car lacks (their messages not logged)."""
    import can

    from sim_bridge.frames import tracked_cycles, write_truth_csv
    from sim_bridge.simulate import simulate
    from trfcd.io.codec import INPUT_MESSAGES

    t0 = time.perf_counter()
    result = simulate(scenario, vehicle)
    t_sim = time.perf_counter() - t0
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with can.Logger(str(log_path), channel="vcan0") as writer:
            for frames in tracked_cycles(result, "record", progress, without):
                for msg in frames:
                    writer.on_message_received(msg)
    if truth_path is not None:
        truth_path.parent.mkdir(parents=True, exist_ok=True)
        write_truth_csv(result, truth_path)
    total = time.perf_counter() - t0
    per_cycle = sum(1 for bit, _ in INPUT_MESSAGES.values() if not bit & without)  # one message per input
    return {"simulate_s": t_sim, "total_s": total, "duration_s": scenario.duration_s, "frames": per_cycle * result.n}


def cmd_record(args: argparse.Namespace) -> int:
    from trfcd.io.outputs import check_output_paths

    if args.log is None and args.truth is None:
        raise TrfcdError("record: give --log and/or --truth")
    check_output_paths(
        {"the scenario": args.scenario, "--vehicle": args.vehicle},
        {"--log": args.log, "--truth": args.truth},
        logs=("--log",),
    )
    sc, vehicle = _load(args)
    figs = record(
        sc, vehicle, args.log, args.truth, progress=not args.quiet and sys.stderr.isatty(), without=args.without
    )
    print(
        f"{sc.name}: {sc.duration_s:.1f} s simulated, {figs['frames']} frames, {figs['total_s']:.2f} s wall "
        f"({sc.duration_s / figs['total_s']:.0f}x real time)"
        + (f" -> {args.log}" if args.log else "")
        + (f", {args.truth}" if args.truth else "")
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    import can

    from sim_bridge.bridge import publish_blocking
    from sim_bridge.simulate import simulate

    sc, vehicle = _load(args)
    speed: float | None = 1.0
    if args.fast:
        speed = None
    elif args.speed is not None:
        if not args.speed > 0:
            raise TrfcdError(f"--speed: must be > 0, got {args.speed}")
        speed = args.speed
    result = simulate(sc, vehicle)
    kwargs: dict = {"preserve_timestamps": True} if args.interface == "virtual" else {}
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise InterfaceError(f"cannot open {args.interface} channel {args.channel!r}: {exc}") from None
    try:
        t0 = time.perf_counter()
        sent = publish_blocking(result, bus, speed, progress=sys.stderr.isatty(), without=args.without)
        wall = time.perf_counter() - t0
    finally:
        bus.shutdown()
    print(f"{sc.name}: sent {sent} frames on {args.interface}:{args.channel} in {wall:.1f} s")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from sim_bridge.simulate import simulate
    from sim_bridge.summary import summarize

    sc, vehicle = _load(args)
    print(summarize(simulate(sc, vehicle)))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from sim_bridge.bench import run_bench

    if not 0 < args.batch_s <= 1e6:  # NaN fails too
        raise TrfcdError(f"--batch-s: must be in (0, 1e6] vehicle seconds, got {args.batch_s}")
    print(run_bench(json_out=args.json, batch_s=args.batch_s))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sim-bridge", description="trfcd vehicle simulator and CAN bridge")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("list", help="list the shipped scenarios")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("record", help="write a candump -L log and the truth CSV")
    _add_common(p)
    p.add_argument("--log", type=Path, default=None, help="candump -L output (.log or .log.gz)")
    p.add_argument("--truth", type=Path, default=None, help="truth CSV output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_without(p)
    p.set_defaults(func=cmd_record)
    p = sub.add_parser("run", help="publish onto a python-can bus, paced by simulated time")
    _add_common(p)
    p.add_argument("--interface", default="virtual", help="python-can interface (virtual, slcan, socketcan, ...)")
    p.add_argument("--channel", default="vcan0", help="python-can channel")
    p.add_argument("--bitrate", type=int, default=None, help="bus bitrate, for interfaces that need one (slcan)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", action="store_true", help="pace at real time (default)")
    g.add_argument("--speed", type=float, default=None, help="pace at K times real time")
    g.add_argument("--fast", action="store_true", help="as fast as possible")
    _add_without(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("info", help="per-wheel ranges of alpha, Fy, Fz and saturation")
    _add_common(p)
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("bench", help="measure simulator speed")
    p.add_argument("--json", action="store_true")
    p.add_argument("--batch-s", type=float, default=2000.0, help="vehicle seconds for the batch figure")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2), format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except TrfcdError as exc:
        print(f"sim-bridge: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
