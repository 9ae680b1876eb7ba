"""``lumenpose`` command: demo, simulate, fuse, router, record, replay, smooth, dataset, ...

Every process takes the session flags of :mod:`.session` (``--mode/--connect/--listen/
--discover/--zenoh-config/--prefix``); with none it uses the embedded default (peers on
loopback, no router). ``--config FILE.toml``, anywhere on the line, supplies defaults for any
flag (keys as the long option names, e.g. ``speed = 2.0``; unknown keys and values of the
wrong type are refused).

One error boundary (:func:`main`): bad input or usage is one line on stderr naming the file,
flag or line, exit 2; an internal error exits 1 with a short message (the traceback with
``-v``); SIGINT exits 130.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import traceback

import zenoh

from lumenpose.sensors import registry
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.scenario import MAIN_SENSORS

from .. import __version__
from .configfile import AGENT, TUNING_TABLE, nearest
from .session import RENDEZVOUS, add_session_args, session_from_args, stop_event, zenoh_message

#: a configuration file's tables that are not commands
RESERVED_TABLES = (AGENT, TUNING_TABLE)


class UsageError(LumenposeError, ValueError):
    """A bad command line or ``--config`` file: the message names the flag, file or line."""


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are :class:`UsageError` (one line, exit 2)."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


def _number(kind, low: float, strict: bool, what: str):
    """An argparse ``type``: a ``kind`` number ``> low`` (``strict``) or ``>= low``."""

    def parse(text) -> float:
        try:
            x = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None
        if not (x > low if strict else x >= low) or x != x:
            raise argparse.ArgumentTypeError(f"{what}, got {text!r}")
        return x

    return parse


_positive = _number(float, 0.0, True, "a number > 0")
_nonneg = _number(float, 0.0, False, "a number >= 0")
_count = _number(int, 1, False, "an integer >= 1")
_nonneg_int = _number(int, 0, False, "an integer >= 0")


def _finite(text) -> float:
    try:
        x = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"a finite number, got {text!r}") from None
    if x != x or x in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"a finite number, got {text!r}")
    return x


def _agent_name(text: str) -> str:
    if not text or "/" in text or "*" in text or text != text.strip():
        raise argparse.ArgumentTypeError(f"a word without '/', '*' or spaces, got {text!r}")
    return text


_increment = _number(int, 0, False, "0 or more (priority can only be lowered)")


def _settable(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The options a ``--config`` file may set on this (sub)command, by ``dest``."""
    return {
        a.dest: a
        for a in parser._actions  # argparse has no public list of a parser's options
        if a.option_strings and a.dest not in ("help", "version", "config", "verbose")
    }


def _config_value(path: str, key: str, a: argparse.Action, v):
    """``v`` checked and converted as the flag ``a`` would take it on the command line."""
    where = f"{path}: {key} = {v!r}"
    if a.nargs == 0:  # store_true
        if not isinstance(v, bool):
            raise UsageError(f"{where}: must be true or false")
        return v
    if isinstance(a, argparse._AppendAction):  # a list (or one string) of strings
        v = [v] if isinstance(v, str) else v
        if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            raise UsageError(f"{where}: must be a string or a list of strings")
        return v
    if isinstance(a.nargs, int):  # a fixed-length list of numbers (--body-t-sensor X Y Z)
        numbers = isinstance(v, list) and not any(isinstance(x, bool) for x in v)
        if not (numbers and len(v) == a.nargs):
            raise UsageError(f"{where}: must be a list of {a.nargs} numbers")
        try:
            return [a.type(x) for x in v]
        except (argparse.ArgumentTypeError, TypeError, ValueError) as exc:
            raise UsageError(f"{where}: {exc}") from None
    if isinstance(v, bool) or not isinstance(v, str | int | float):
        raise UsageError(f"{where}: must be a {'string' if a.type is None else 'number'}")
    if a.type is None and not isinstance(v, str):
        raise UsageError(f"{where}: must be a string")
    try:
        v = a.type(v) if a.type is not None else v
    except (argparse.ArgumentTypeError, TypeError, ValueError) as exc:
        raise UsageError(f"{where}: {exc}") from None
    if a.choices is not None and v not in a.choices:
        raise UsageError(f"{where}: must be one of {', '.join(map(str, a.choices))}")
    return v


def _load_toml(path: str, cmd: str, commands: dict) -> dict:
    """Flag defaults for ``cmd`` from a TOML file: top-level keys (for every command that has
    the flag), then a table named after the command (``[publish-device]``) over them. Keys
    are long flag names, ``-`` or ``_`` alike. Unknown keys or tables and values of the
    wrong type raise :class:`UsageError` naming the file and key. (``[agent]`` and
    ``[tuning]`` are the agent's and the estimators': :mod:`.configfile`.)"""
    import tomllib

    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: {exc}") from None
    for table in RESERVED_TABLES:
        if table in doc and not isinstance(doc[table], dict):
            raise UsageError(f"{path}: {table} must be a table ([{table}])")
    every = {d: a for p in commands.values() for d, a in _settable(p).items()}
    out = {}
    for table, keys in [("", {k: v for k, v in doc.items() if not isinstance(v, dict)})] + [
        (k, v) for k, v in doc.items() if isinstance(v, dict) and k not in RESERVED_TABLES
    ]:
        if table and table not in commands:
            raise UsageError(f"{path}: [{table}] is not a command{nearest(table, commands)}")
        own = _settable(commands[table or cmd])
        for k, v in keys.items():
            d = k.replace("-", "_")
            valid = own if table else every
            if d not in valid:
                names = [n.replace("_", "-") for n in valid]
                raise UsageError(f"{path}: unknown key {k!r}{nearest(k.replace('_', '-'), names)}")
            if table in ("", cmd) and d in own:
                out[d] = _config_value(path, k, own[d], v)
    return out


def _global_flags(argv: list[str]) -> tuple[list[str], str | None, bool]:
    """``argv`` without ``--config FILE`` and ``-v``, which may stand anywhere on the line."""
    rest, config, verbose = [], None, False
    it = iter(argv)
    for a in it:
        if a == "--config":
            config = next(it, None)
            if config is None:
                raise UsageError("lumenpose: --config: expected a file")
        elif a.startswith("--config="):
            config = a.partition("=")[2]
        elif a in ("-v", "--verbose"):
            verbose = True
        else:
            rest.append(a)
    return rest, config, verbose


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agent", type=_agent_name, default="agent1")
    p.add_argument("--sensor", choices=MAIN_SENSORS, default="ccd")
    p.add_argument("--scenario", choices=("hover", "walk", "flight"), default="flight")
    p.add_argument("--psd-mode", choices=("fdma", "sequential"), default="fdma")
    p.add_argument(
        "--with-sensor", action="append", metavar="KIND", choices=registry.simulated(),
        help=f"also carry a sensor of this kind, simulated in a room about the start "
        f"(repeatable; {', '.join(registry.simulated())})",
    )  # fmt: skip
    p.add_argument("--duration", type=_positive, default=30.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speed", type=_positive, default=1.0, help="x real time")
    p.add_argument("--start-s", type=_nonneg, default=0.0, help="skip records before this time")
    p.add_argument("--startup-s", type=_nonneg, default=0.5, help="wait before publishing")
    p.add_argument(
        "--imu-batch", type=_count, default=1, help="IMU samples per message (IMUBATCH if > 1)"
    )
    _mounting_args(p)


def _mounting_args(p: argparse.ArgumentParser) -> None:
    """Where the main sensor sits on the body (the IMU frame), and its clock against the
    IMU's: into the anchor map (over ``--config`` and ``--calibration``)."""
    p.add_argument(
        "--body-t-sensor", type=_finite, nargs=3, metavar=("X", "Y", "Z"),
        help="the sensor's origin in the body frame, m (default 0 0 0)",
    )  # fmt: skip
    p.add_argument(
        "--body-rpy-sensor-deg", type=_finite, nargs=3, metavar=("R", "P", "Y"),
        help="the sensor's attitude in the body frame: roll, pitch, yaw about fixed x, y, z "
        "(as in URDF), degrees (default 0 0 0)",
    )  # fmt: skip
    p.add_argument(
        "--time-offset-ms", type=_finite, default=None, metavar="MS",
        help="a reading stamped t was taken at t + MS on the IMU's clock (default 0)",
    )  # fmt: skip
    p.add_argument(
        "--estimate-time-offset", action="store_true", default=None,
        help="the fusion node estimates the sensor-IMU time offset (from --time-offset-ms)",
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    from lumenpose.sensors.imu import IMU_SEMANTICS, INSTANTANEOUS

    ap = _Parser(prog="lumenpose", description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML file with defaults for the flags (anywhere on the line)")
    ap.add_argument("-v", "--verbose", action="store_true", help="log more; tracebacks")
    ap.add_argument("--version", action="version", version=f"lumenpose {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ap.set_defaults(_commands=sub.choices)  # for --config: defaults go on the command's parser

    p = sub.add_parser("demo", help="the main job: 2 simulated agents, fusion, recorder")
    add_session_args(p)
    p.set_defaults(prefix=None)  # a random one of its own (transport/demo.py)
    p.add_argument("--duration", type=_positive, default=30.0)
    p.add_argument("--out", default="out")
    p.add_argument("--speed", type=_positive, default=1.0)
    p.add_argument(
        "--fixed-lag",
        action="store_true",
        help="also run the fixed-lag smoother process (pose/smoothed)",
    )
    p.add_argument(
        "--lighthouse", action="store_true",
        help="also fly a simulated Lighthouse agent (lh1: two base stations)",
    )  # fmt: skip

    p = sub.add_parser("simulate", help="publish a simulated agent's sensor records")
    add_session_args(p)
    _sim_args(p)

    p = sub.add_parser("fuse", help="fusion node: EKF per agent, pose at IMU rate")
    add_session_args(p)
    p.add_argument("--agent", default="*", help="agent name, or * for all")
    p.add_argument("--max-s", type=_nonneg, default=0.0, help="stop after (0: never)")
    p.add_argument(
        "--reorder-ms",
        type=_nonneg,
        default=None,
        help="records wait this long (record time) to be fused in time order; default "
        "0 for the EKF (a late record is re-fused at its own time), 300 for the fixed-lag "
        "smoother (which refuses what comes later)",
    )
    p.add_argument(
        "--estimator",
        choices=("ekf", "fixed_lag"),
        default="ekf",
        help="fixed_lag: the 1 s fixed-lag smoother, publishing on pose/smoothed "
        "(run it as its own process beside the EKF node)",
    )
    p.add_argument(
        "--anchors",
        metavar="FILE",
        help="the anchor map (JSON, as on <agent>/anchors) every agent runs on; without it "
        "each agent's first map is pinned. Either way a different map is refused and counted",
    )
    _calibration_arg(p)
    p.add_argument("--max-agents", type=_count, default=64, help="agents beyond are refused")
    p.add_argument(
        "--converged-mm",
        type=_positive,
        default=5.0,
        help="position sigma under which an agent's poses are published after a (re)start",
    )
    p.add_argument(
        "--lost-mm",
        type=_positive,
        default=None,
        help="position sigma over which its poses are withheld until back under "
        "--converged-mm (default: the agent's lost_sigma_m, where its filter restarts: "
        "100 mm unless its map's tuning says otherwise)",
    )
    p.add_argument("--idle-s", type=_positive, default=60.0, help="forget an agent idle this long")
    p.add_argument(
        "--ros2", action="store_true", help="also publish every pose for ROS 2 (rmw_zenoh)"
    )
    _ros2_args(p)
    p.add_argument(
        "--nice",
        type=_increment,
        default=0,
        help="lower this process's CPU priority by N (os.nice): with few cores, run the "
        "smoother below the live EKF (the demo uses 10)",
    )

    p = sub.add_parser(
        "ros2-bridge",
        help="lumenpose poses as ROS 2 topics, and a ROS 2 sensor_msgs/Imu topic as an "
        "agent's IMU (rmw_zenoh's wire; needs the [ros2] extra)",
    )
    add_session_args(p)
    _ros2_args(p)
    p.add_argument("--imu-topic", help="a ROS 2 sensor_msgs/msg/Imu topic to take, e.g. /imu")
    p.add_argument("--imu-agent", type=_agent_name, help="the agent whose IMU it is")
    p.add_argument("--max-s", type=_nonneg, default=0.0, help="stop after (0: never)")

    p = sub.add_parser(
        "view", help="the live pipeline in Foxglove (WebSocket on loopback; the [viz] extra)"
    )
    add_session_args(p)
    p.add_argument("--host", default="127.0.0.1", help="the WebSocket server's address")
    p.add_argument("--port", type=_nonneg_int, default=8765, help="its port (0: any free one)")
    p.add_argument("--max-s", type=_nonneg, default=0.0, help="stop after (0: never)")

    p = sub.add_parser("router", help="a zenoh router for several machines")
    add_session_args(p)
    p.set_defaults(mode="router")
    p.add_argument("--max-s", type=_nonneg, default=0.0)

    p = sub.add_parser("record", help="write every payload to an MCAP file")
    add_session_args(p)
    p.add_argument("out", help="MCAP file to write")
    p.add_argument("--max-s", type=_nonneg, default=0.0)

    p = sub.add_parser("replay", help="play an MCAP log back onto zenoh")
    add_session_args(p)
    p.set_defaults(prefix=None)  # the log's own
    p.add_argument("log")
    p.add_argument("--speed", type=_positive, default=1.0)
    p.add_argument(
        "--prefix-from",
        default=None,
        help="the log's prefix to replay (default: its only one), published under --prefix",
    )
    p.add_argument("--startup-s", type=_nonneg, default=0.5)

    p = sub.add_parser("smooth", help="batch-smooth a log: TUM, JSON report, PNG plot")
    p.add_argument("log", help="a lumenpose MCAP log, or a Crazyflie uSD log")
    p.add_argument(
        "--system-config", default=None, metavar="YAML",
        help="a uSD log's Lighthouse stations (default: system-config.yaml beside it)",
    )  # fmt: skip
    p.add_argument("--out", default="out")
    p.add_argument("--prefix", default=None, help="the agents' prefix (default: the log's)")
    _calibration_arg(p)
    p.add_argument("--no-plot", action="store_true")
    p.add_argument(
        "--rate",
        type=_nonneg,
        default=200.0,
        help="Hz of the output between the smoothed states (IMU-predicted; 0: states only)",
    )

    p = sub.add_parser("info", help="what a log holds: agents, channels, counts, rates, span")
    p.add_argument("log")

    sub.add_parser(
        "sensors",
        help="the sensor kinds this install knows (built-in and plugins): name, wire id, record",
        description="lumenpose.sensors.registry; plugins load through the lumenpose.sensors "
        "entry-point group (docs/sensors.md).",
    )

    p = sub.add_parser(
        "recover", help="rewrite a log a killed recorder left, with the index readers need"
    )
    p.add_argument("log")
    p.add_argument("-o", "--out", help="the file to write (default: LOG's name + -recovered)")

    p = sub.add_parser("export", help="a log as a ROS 2 bag (needs the [ros2] extra)")
    p.add_argument("log")
    p.add_argument("--ros2", required=True, metavar="DIR", help="the bag to write (new)")
    p.add_argument("--prefix", default=None, help="the agents' prefix (default: the log's)")
    p.add_argument("--frame-id", default="map", help="the parent frame of every pose")
    p.add_argument("--child-frame", default="{agent}/base_link", help="each agent's body frame")

    p = sub.add_parser("dataset", help="run and score the estimators on a public dataset")
    p.add_argument("name", choices=("bitcraze",), help="bitcraze: the positioning dataset")
    p.add_argument("dir", help="a folder with logNN, mocapNN.npy and system-config.yaml")
    p.add_argument("--log", type=_nonneg_int, default=0, help="NN of logNN")
    p.add_argument("--out", default="out", help="where the TUM files, report and plot go")
    p.add_argument(
        "--estimators", nargs="+", default=["ekf", "fixed_lag", "batch", "onboard"],
        choices=("ekf", "ekf_stations", "fixed_lag", "batch", "batch_stations",
                 "batch_calibrated", "onboard", "live", "live_smoothed"),
        help="ekf, fixed_lag, batch, onboard (default); ekf_stations, batch_stations: the "
        "EKF, the batch refining the stations; batch_calibrated: the batch refining the "
        "stations and each sweep's phase and tilt; live: what `lumenpose fuse` publishes "
        "on pose (the node itself, default settings), live_smoothed: on pose/smoothed "
        "(--estimator fixed_lag)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report")
    p.add_argument("--no-plot", action="store_true")
    _calibration_arg(p)
    p.add_argument(
        "--lever-arm", action="store_true",
        help="also fit the lever arm from the deck to the mocap markers (report, with sigma)",
    )  # fmt: skip

    p = sub.add_parser("reproduce", help="the papers' tables (CCD and PSD)")
    p.add_argument("paper", choices=("ccd", "psd"))
    p.add_argument("--json", help="also write the tables to this JSON file")
    p.add_argument("--trials", type=_count, help="Monte-Carlo draws (psd; default 100)")

    sub.add_parser(
        "warm-up",
        help="compile the estimators' kernels into their cache once (after an install)",
        description="numba's cache: beside the package, or where the install is read-only "
        "the user cache folder numba falls back to (NUMBA_CACHE_DIR chooses one); a node "
        "started after it loads the kernels in about a second instead of compiling them "
        "(about a minute on 2 cores).",
    )

    for cmd, what, link, default, link_help in (
        ("mavlink", "PX4/ArduPilot as MAVLink ODOMETRY", "--url", "udpout:127.0.0.1:14540",
         "pymavlink URL: udpout:HOST:PORT, /dev/ttyACM0,921600, ..."),
        ("crazyflie", "a Crazyflie as its external pose", "--uri", "radio://0/80/2M/E7E7E7E7E7",
         "cflib link URI: radio://..., usb://0, udp://HOST:PORT"),
    ):  # fmt: skip
        p = sub.add_parser(cmd, help=f"an agent's pose to {what} (transport/vehicle.py)")
        add_session_args(p)
        p.add_argument("--agent", type=_agent_name, required=True)
        p.add_argument(link, default=default, help=link_help)
        p.add_argument("--rate", type=_positive, default=30.0, help="Hz (the newest pose)")
        p.add_argument("--max-s", type=_nonneg, default=0.0)
        if cmd == "mavlink":
            p.add_argument("--system-id", type=int, default=1)
            p.add_argument("--component-id", type=int, default=197,
                           help="197: MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY")  # fmt: skip
        else:
            p.add_argument("--max-age-ms", type=_nonneg, default=100.0,
                           help="a pose older than this at its turn is not sent")  # fmt: skip

    p = sub.add_parser("relay", help="benchmark baseline: republish <agent>/imu as <agent>/pose")
    add_session_args(p)
    p.add_argument("--max-s", type=_nonneg, default=0.0)

    p = sub.add_parser(
        "publish-device",
        help="read a device's raw frame stream, run the front-ends, publish records",
        description="Frame format: transport/device.py and the README.",
    )
    add_session_args(p)
    p.add_argument(  # not argparse-required: a --config TOML may give it
        "--source",
        help="file:PATH | serial:PORT[@BAUD] | udp:HOST:PORT (required); "
        "usdlog:PATH, a Crazyflie uSD log (IMU and Lighthouse sweeps) as if live",
    )
    p.add_argument(
        "--system-config", metavar="YAML",
        help="usdlog: the Lighthouse stations (default: system-config.yaml beside the log)",
    )  # fmt: skip
    p.add_argument("--agent", type=_agent_name, default="device1")
    # the agent: [agent] of --config, under --calibration, then these (None: not given)
    p.add_argument("--sensor", choices=("ccd", "psd"), default=None,
                   help="the device's sensor (default: [agent]'s first, else ccd)")  # fmt: skip
    p.add_argument("--layout", help="anchor layout file (CSV/JSON/TOML); default: the paper's")
    p.add_argument(
        "--imu", default=None,
        help="bmi088 (default) | adis16470 (datasheet specs), or a JSON file of ImuSpec fields",
    )  # fmt: skip
    p.add_argument(
        "--imu-semantics",
        choices=IMU_SEMANTICS,
        default=None,
        help=f"what an IMU sample is: the rate at its time (most IMUs: {INSTANTANEOUS}, the "
        "default) or the interval's mean",
    )
    _calibration_arg(p)
    p.add_argument("--publish-raw", action="store_true", help="also publish raw/ccd, raw/psd")
    p.add_argument(
        "--sensor-model", help="JSON file: the CCD unit geometry or PSD intrinsics and "
        "distortion (anchors.py; default: the paper's)",
    )  # fmt: skip
    _mounting_args(p)
    p.add_argument("--speed", type=_nonneg, default=1.0, help="file: x real time (0: no pacing)")
    p.add_argument("--max-s", type=_nonneg, default=0.0, help="stop after (0: at the end)")
    p.add_argument("--startup-s", type=_nonneg, default=0.5)

    p = sub.add_parser(
        "device-frames", help="write a simulated device's raw frame stream (for publish-device)"
    )
    _sim_args(p)
    p.add_argument("out", help="file to write")
    return ap


def _calibration_arg(p) -> None:
    p.add_argument(
        "--calibration", metavar="TOML",
        help="a calibration ([agent] and [tuning], e.g. from lumenpose calibrate) over "
        "--config; the flags go over both (docs/configuration.md)",
    )  # fmt: skip


def _ros2_args(p) -> None:
    p.add_argument("--ros-domain", type=_nonneg_int, default=0, help="ROS_DOMAIN_ID")
    p.add_argument("--frame-id", default="map", help="the parent frame of every pose")
    p.add_argument("--child-frame", default="{agent}/base_link", help="each agent's frame")


def main(argv=None) -> int:
    """The ``lumenpose`` command, inside its error boundary (module docstring)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    verbose = "-v" in argv or "--verbose" in argv
    try:
        return _run(argv)
    except KeyboardInterrupt:
        return 130
    except (LumenposeError, zenoh.ZError) as exc:  # bad input, usage, or an endpoint
        msg = str(exc)
        if not isinstance(exc, LumenposeError):  # zenoh's, less the Rust source locations
            msg = f"zenoh session: {zenoh_message(exc)}"
        print(msg if msg.startswith("lumenpose") else f"lumenpose: {msg}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:
            raise
        print(f"lumenpose: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the boundary: one line, or the traceback
        if verbose:
            traceback.print_exc()
        msg = f"lumenpose: internal error: {type(exc).__name__}: {exc}"
        print(msg + ("" if verbose else " (-v for the traceback)"), file=sys.stderr)
        return 1


def _settings(args):
    """The ``--config`` and ``--calibration`` files' settings (:mod:`.configfile`)."""
    from .configfile import Settings

    return Settings.load(args.config, getattr(args, "calibration", None))


def parse(argv: list[str]) -> argparse.Namespace:
    """The command line, with ``--config``'s flag defaults (:func:`_load_toml`); the
    values given on the line itself and in the file are kept apart
    (``flags_on_line``, ``flags_in_config``) for the agent flags' place in the order of
    precedence (:mod:`.configfile`)."""
    argv, config, verbose = _global_flags(argv)
    ap = build_parser()
    args = ap.parse_args(argv)
    on_line = vars(args).copy()  # the command line's own values (the files': below)
    from_file: dict = {}
    if config:  # the command's own parser: a parent's defaults do not reach its flags
        commands = args._commands
        from_file = _load_toml(config, args.cmd, commands)
        commands[args.cmd].set_defaults(**from_file)
        args = ap.parse_args(argv)
    args.verbose, args.config = verbose, config
    args.flags_on_line, args.flags_in_config = on_line, from_file
    return args


def _run(argv: list[str]) -> int:
    args = parse(argv)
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
    if args.cmd == "warm-up":
        from .fusion_node import warm_up_estimators

        print(f"lumenpose: estimator kernels ready in {warm_up_estimators():.1f} s")
        return 0
    if args.cmd in ("mavlink", "crazyflie"):
        from . import vehicle

        extra = {"mavlink": ("pymavlink", "mavlink"), "crazyflie": ("cflib", "crazyflie")}
        module, name = extra[args.cmd]
        try:
            __import__(module)
        except ImportError:
            raise LumenposeError(f"lumenpose {args.cmd} needs {module}: "
                                 f"pip install 'lumenpose[{name}]'") from None  # fmt: skip
        return vehicle.run_mavlink(args) if args.cmd == "mavlink" else vehicle.run_crazyflie(args)
    if args.cmd == "relay":
        from .relay import run_relay

        return run_relay(args)
    if args.cmd == "view":
        from .view import run_view

        return run_view(args)
    if args.cmd == "ros2-bridge":
        from .ros2 import run_ros2_bridge

        if bool(args.imu_topic) != bool(args.imu_agent):
            raise UsageError("lumenpose: ros2-bridge: --imu-topic and --imu-agent go together")
        return run_ros2_bridge(args)
    if args.cmd == "router":
        stop = stop_event()
        t_end = time.monotonic() + args.max_s if args.max_s else None
        with session_from_args(args):
            print(f"router listening on {', '.join(args.listen) or RENDEZVOUS}", flush=True)
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                time.sleep(0.1)
        return 0
    if args.cmd == "smooth":
        from .smooth import is_usd_log, smooth_log, smooth_usd_log

        if is_usd_log(args.log):
            rep = smooth_usd_log(args.log, args.out, args.system_config, not args.no_plot,
                                 args.rate, _settings(args))  # fmt: skip
            if rep["truncated_at"] is not None or not rep["crc_ok"]:
                print(f"{args.log}: damaged at byte {rep['truncated_at']} (CRC "
                      f"{'ok' if rep['crc_ok'] else 'wrong'}): the records before it were "
                      "read", file=sys.stderr)  # fmt: skip
            import json

            print(json.dumps(rep, indent=1))
            return 0
        rep = smooth_log(args.log, args.out, args.prefix, plot=not args.no_plot, rate_hz=args.rate,
                         settings=_settings(args))  # fmt: skip
        if rep["read"]["truncated"]:
            print(
                f"{args.log}: truncated, {rep['read']['bytes_lost']} bytes lost after "
                f"{rep['read']['messages']} messages",
                file=sys.stderr,
            )
        import json

        print(json.dumps(rep, indent=1))
        return 0
    if args.cmd == "sensors":
        from lumenpose.fusion.models.registry import model_classes

        fused = {c.kind for c in model_classes()}
        for kind, line in zip(registry.kinds(), registry.describe(), strict=True):
            print(line + ("" if kind.name in fused else "  (no estimator model)"))
        return 0
    if args.cmd in ("info", "recover"):
        import json
        from pathlib import Path

        from .logs import log_info, recover

        if args.cmd == "info":
            print(json.dumps(log_info(args.log), indent=1))
            return 0
        src = Path(args.log)
        out = Path(args.out) if args.out else src.with_name(f"{src.stem}-recovered.mcap")
        if out.resolve() == src.resolve():
            raise UsageError(f"recover: --out {out} is the log itself")
        rep = recover(src, out)
        print(json.dumps({"out": str(out), **rep}))
        return 0
    if args.cmd == "export":
        import json
        from pathlib import Path

        from .ros2 import export_ros2_bag

        if Path(args.ros2).exists():
            raise UsageError(f"export: --ros2 {args.ros2} exists (a bag is written new)")
        rep = export_ros2_bag(args.log, args.ros2, args.prefix, args.frame_id, args.child_frame)
        print(json.dumps(rep))
        return 0
    if args.cmd == "dataset":
        import json

        from .dataset import evaluate

        rep = evaluate(
            args.dir,
            args.log,
            args.out,
            args.estimators,
            plot=not args.no_plot,
            lever=args.lever_arm,
            settings=_settings(args),
        )
        if args.json:
            print(json.dumps(rep, indent=1))
        else:
            for name, r in rep["estimators"].items():
                for subset in ("dataset", "all"):
                    s = r[subset]
                    print(f"{name:8s} {subset:7s} mean {s['mean_mm']:.1f} mm, median "
                          f"{s['median_mm']:.1f}, RMSE {s['rmse_mm']:.1f}, p95 {s['p95_mm']:.1f}, "
                          f"max {s['max_mm']:.1f}; coverage {s['coverage']:.1%}")  # fmt: skip
        return 0
    if args.cmd == "reproduce":
        from importlib import import_module

        paper = import_module(f"lumenpose.fusion.reproduce.{args.paper}_paper")
        argv = ["--json", args.json] if args.json else []
        if args.trials is not None:
            if args.paper != "psd":
                raise UsageError("lumenpose: --trials is for 'reproduce psd'")
            argv += ["--trials", str(args.trials)]
        return paper.main(argv)
    if args.cmd == "demo":
        from .demo import run_demo

        return run_demo(args)
    if args.cmd == "publish-device":
        from .device import run_device_publisher

        if not args.source:
            raise UsageError(
                "lumenpose: publish-device needs --source (on the command line or in --config)"
            )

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
