"""``robotd``: run the daemon (simulator by default), or a tool subcommand.

    robotd                       # the simulator, dashboard on http://127.0.0.1:8080
    robotd --profile burger      # a real TurtleBot3 Burger
    robotd dataset --sim ...     # render a labelled dataset from the simulator
    robotd train DIR --out ...   # train a recogniser (extra: train)
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import sys
from typing import Any

from robotd import __version__
from robotd.config import PROFILES, ConfigError, load_config

# subcommand → module with main(argv) -> int
SUBCOMMANDS = {
    "dataset": ("robotd.perception.dataset", "render a labelled training set from the simulator"),
    "train": ("robotd.perception.train", "train the MobileNetV2 recogniser and export ONNX (extra: train)"),
}


def _replay_speed(text: str) -> float:
    if text.strip().lower() in ("max", "inf", "fast"):
        return 0.0
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a speed: give a number (1 = real time) or 'max'") from None
    if not 0 <= k <= 1000:
        raise argparse.ArgumentTypeError(f"replay speed {k:g} is out of range: 0 (max) to 1000")
    return k


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="robotd",
        description="Semantic navigation daemon for TurtleBot3-class robots (no ROS). "
        "Without arguments it runs the built-in simulator and serves the dashboard on http://127.0.0.1:8080.",
        epilog="subcommands: " + "; ".join(f"robotd {k} ... ({v[1]})" for k, v in SUBCOMMANDS.items()),
    )
    p.add_argument("--config", metavar="FILE", help="TOML config file (default: /etc/robotd/robotd.toml if it exists)")
    p.add_argument("--profile", metavar="NAME", choices=sorted(PROFILES), help="settings profile: sim (default) or burger")
    p.add_argument("--host", help="address to listen on (sim default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8080; 0 picks a free one)")
    p.add_argument("--sim-speed", type=float, metavar="K", help="run the simulator K times faster than real time")
    p.add_argument("--world", help="simulator world: a folder in maps/ (testbed, house) or a world.toml path")
    p.add_argument("--data-dir", metavar="DIR", help="where saved maps and the object database live")
    p.add_argument("--record", metavar="FILE.mcap", help="record the run to an MCAP file (Foxglove opens it)")
    p.add_argument(
        "--replay",
        metavar="FILE",
        help="drive the daemon from a recording (.mcap) or a CARMEN log (.log/.clf, gzipped or not) instead of devices",
    )
    p.add_argument(
        "--replay-speed",
        type=_replay_speed,
        metavar="K",
        help="replay K times faster than real time (default 1); 0 or 'max': as fast as mapping and perception keep up",
    )
    p.add_argument("--foxglove", action="store_true", help="serve the live Foxglove WebSocket on foxglove.port (extra: foxglove)")
    p.add_argument("--insecure", action="store_true", help="allow listening on a network address without an API token")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument("--version", action="version", version=f"robotd {__version__}")
    return p


def config_from_args(args: argparse.Namespace) -> Any:
    over: dict[str, Any] = {}
    api: dict[str, Any] = {}
    if args.host is not None:
        api["host"] = args.host
    if args.port is not None:
        api["port"] = args.port
    if args.insecure:
        api["insecure"] = True
    if api:
        over["api"] = api
    sim: dict[str, Any] = {}
    if args.sim_speed is not None:
        sim["speed"] = args.sim_speed
    if args.world is not None:
        sim["world"] = args.world
    if sim:
        over["sim"] = sim
    if args.data_dir is not None:
        over["data_dir"] = args.data_dir
    if args.record is not None:
        over["record"] = args.record
    if args.replay is not None:
        over["replay"] = args.replay
    if args.replay_speed is not None:
        over["replay_speed"] = args.replay_speed
    if args.foxglove:
        over["foxglove"] = {"enabled": True}
    if args.log_level is not None:
        over["log_level"] = args.log_level
    return load_config(args.config, args.profile, over)


def _first_config_error(exc: BaseException) -> ConfigError | None:
    if isinstance(exc, ConfigError):
        return exc
    if isinstance(exc, BaseExceptionGroup):
        for e in exc.exceptions:
            found = _first_config_error(e)
            if found:
                return found
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in SUBCOMMANDS:
        module = importlib.import_module(SUBCOMMANDS[argv[0]][0])
        return int(module.main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    from robotd.logs import setup_logging

    try:
        cfg = config_from_args(args)
        setup_logging(cfg.log_level)
        from robotd.daemon import Daemon

        daemon = Daemon(cfg)
        asyncio.run(daemon.run())
    except BaseException as e:  # noqa: BLE001 - we unwrap TaskGroup errors to show the user's problem
        err = _first_config_error(e)
        if err is not None:
            print(f"robotd: {err}", file=sys.stderr)
            return 2
        if isinstance(e, KeyboardInterrupt):
            return 130
        raise
    logging.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
