"""``lumenpose`` command: demo, simulate, fuse, router, record, replay, smooth, reproduce.

Every process takes ``--mode/--connect/--listen/--no-multicast/--prefix``; with no flags it
uses the embedded default (peer sessions on loopback, no router). ``--config FILE.toml``
supplies defaults for any flag (keys as the long option names, e.g. ``speed = 2.0``).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from .. import __version__
from .session import add_session_args, config_from_args, stop_event


def _increment(text: str) -> int:
    """A niceness increment: 0 or more (an unprivileged process can only lower its own
    priority)."""
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"0 or more (priority can only be lowered), got {n}")
    return n


def _load_toml(path: str, cmd: str) -> dict:
    """Flag defaults from a TOML file: top-level keys, then a table named after the command
    (``[publish-device]``) over them. Keys are flag names, ``-`` or ``_`` alike."""
    import tomllib

    with open(path, "rb") as f:
        doc = tomllib.load(f)
    flat = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    flat.update(doc.get(cmd, {}))
    return {k.replace("-", "_"): v for k, v in flat.items()}


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agent", default="agent1")
    p.add_argument("--sensor", choices=("ccd", "psd"), default="ccd")
    p.add_argument("--scenario", choices=("hover", "walk", "flight"), default="flight")
    p.add_argument("--psd-mode", choices=("fdma", "sequential"), default="fdma")
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speed", type=float, default=1.0, help="x real time")
    p.add_argument("--start-s", type=float, default=0.0, help="skip records before this time")
    p.add_argument("--startup-s", type=float, default=0.5, help="wait before publishing")
    p.add_argument(
        "--imu-batch", type=int, default=1, help="IMU samples per message (IMUBATCH if > 1)"
    )


def build_parser() -> argparse.ArgumentParser:
    from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS

    ap = argparse.ArgumentParser(prog="lumenpose", description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML file with defaults for the flags")
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--version", action="version", version=f"lumenpose {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ap.set_defaults(_commands=sub.choices)  # for --config: defaults go on the command's parser

    p = sub.add_parser("demo", help="the main job: 2 simulated agents, fusion, recorder")
    add_session_args(p)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--out", default="out")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument(
        "--fixed-lag",
        action="store_true",
        help="also run the fixed-lag smoother process (pose/smoothed)",
    )

    p = sub.add_parser("simulate", help="publish a simulated agent's sensor records")
    add_session_args(p)
    _sim_args(p)

    p = sub.add_parser("fuse", help="fusion node: EKF per agent, pose at IMU rate")
    add_session_args(p)
    p.add_argument("--agent", default="*", help="agent name, or * for all")
    p.add_argument("--max-s", type=float, default=0.0, help="stop after (0: never)")
    p.add_argument(
        "--reorder-ms",
        type=float,
        default=None,
        help="records wait this long (record time) to be fused in time order; default "
        "50 for the EKF, 300 for the fixed-lag smoother (which refuses what comes later)",
    )
    p.add_argument(
        "--estimator",
        choices=("ekf", "fixed_lag"),
        default="ekf",
        help="fixed_lag: the 1 s fixed-lag smoother, publishing on pose/smoothed "
        "(run it as its own process beside the EKF node)",
    )
    p.add_argument(
        "--nice",
        type=_increment,
        default=0,
        help="lower this process's CPU priority by N (os.nice): with few cores, run the "
        "smoother below the live EKF (the demo uses 10)",
    )

    p = sub.add_parser("router", help="a zenoh router for several machines")
    add_session_args(p)
    p.set_defaults(mode="router")
    p.add_argument("--max-s", type=float, default=0.0)

    p = sub.add_parser("record", help="write every payload to an MCAP file")
    add_session_args(p)
    p.add_argument("out", help="MCAP file to write")
    p.add_argument("--max-s", type=float, default=0.0)

    p = sub.add_parser("replay", help="play an MCAP log back onto zenoh")
    add_session_args(p)
    p.add_argument("log")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--prefix-from", default="", help="rewrite this prefix to --prefix")
    p.add_argument("--startup-s", type=float, default=0.5)

    p = sub.add_parser("smooth", help="batch-smooth a log: TUM, JSON report, PNG plot")
    p.add_argument("log")
    p.add_argument("--out", default="out")
    p.add_argument("--prefix", default="lumenpose")
    p.add_argument("--no-plot", action="store_true")

    p = sub.add_parser("reproduce", help="the papers' tables (CCD and PSD)")
    p.add_argument("paper", choices=("ccd", "psd"))
    p.add_argument("--json", help="also write the tables to this JSON file")
    p.add_argument("--trials", type=int, help="Monte-Carlo draws (psd; default 100)")

    p = sub.add_parser("relay", help="benchmark baseline: republish <agent>/imu as <agent>/pose")
    add_session_args(p)
    p.add_argument("--max-s", type=float, default=0.0)

    p = sub.add_parser(
        "publish-device",
        help="read a device's raw frame stream, run the front-ends, publish records",
        description="Frame format: transport/device.py and the README.",
    )
    add_session_args(p)
    p.add_argument(  # not argparse-required: a --config TOML may give it
        "--source", help="file:PATH | serial:PORT[@BAUD] | udp:HOST:PORT (required)"
    )
    p.add_argument("--agent", default="device1")
    p.add_argument("--sensor", choices=("ccd", "psd"), default="ccd")
    p.add_argument("--layout", help="anchor layout file (CSV/JSON/TOML); default: the paper's")
    p.add_argument("--imu", choices=("bmi088", "adis16470"), default="bmi088")
    p.add_argument(
        "--imu-semantics",
        choices=IMU_SEMANTICS,
        default=INSTANTANEOUS,
        help="what an IMU sample is: the rate at its time (most IMUs) or the interval's mean",
    )
    p.add_argument("--publish-raw", action="store_true", help="also publish raw/ccd, raw/psd")
    p.add_argument("--speed", type=float, default=1.0, help="file: x real time (0: no pacing)")
    p.add_argument("--max-s", type=float, default=0.0, help="stop after (0: at the end)")
    p.add_argument("--startup-s", type=float, default=0.5)

    p = sub.add_parser(
        "device-frames", help="write a simulated device's raw frame stream (for publish-device)"
    )
    _sim_args(p)
    p.add_argument("out", help="file to write")
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.config:  # the command's own parser: a parent's defaults do not reach its flags
        args._commands[args.cmd].set_defaults(**_load_toml(args.config, args.cmd))
        args = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )

    if args.cmd == "simulate":
        from .publisher import run_simulated_publisher

        return run_simulated_publisher(args)
    if args.cmd == "fuse":
        from .fusion_node import run_fusion_node

        return run_fusion_node(args)
    if args.cmd == "record":
        from .recorder import run_recorder

        return run_recorder(args)
    if args.cmd == "replay":
        from .recorder import run_replay

        return run_replay(args)
    if args.cmd == "relay":
        from .relay import run_relay

        return run_relay(args)
    if args.cmd == "router":
        import zenoh

        stop = stop_event()
        t_end = time.monotonic() + args.max_s if args.max_s else None
        with zenoh.open(config_from_args(args)):
            print(f"router listening on {args.listen or 'the default endpoint'}", flush=True)
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.1)
        return 0
    if args.cmd == "smooth":
        from .smooth import smooth_log

        rep = smooth_log(args.log, args.out, args.prefix, plot=not args.no_plot)
        import json

        print(json.dumps(rep, indent=1))
        return 0
    if args.cmd == "reproduce":
        from importlib import import_module

        paper = import_module(f"lumenpose.fusion.reproduce.{args.paper}_paper")
        argv = ["--json", args.json] if args.json else []
        if args.trials is not None:
            if args.paper != "psd":
                ap.error("--trials is for 'reproduce psd'")
            argv += ["--trials", str(args.trials)]
        return paper.main(argv)
    if args.cmd == "demo":
        from .demo import run_demo

        return run_demo(args)
    if args.cmd == "publish-device":
        from .device import run_device_publisher

        if not args.source:
            ap.error("publish-device needs --source (on the command line or in --config)")

        return run_device_publisher(args)
    if args.cmd == "device-frames":
        from .device import simulated_frames
        from .progress import progress
        from .publisher import scenario_from_args

        sc = scenario_from_args(args)
        frames = progress(simulated_frames(sc, args.seed), desc="device-frames", unit="frame")
        with open(args.out, "wb") as f:
            n = sum(f.write(frame) > 0 for _, frame in frames)
        print(f"wrote {n} frames ({sc.config.duration_s:g} s) to {args.out}")
        return 0
    return 1  # pragma: no cover


if __name__ == "__main__":
    raise SystemExit(main())
