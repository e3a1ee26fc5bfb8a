"""`cell`: the one console script of monopick (sim, bench, monitor, ...).

The top of the stack: the commands, the launcher (`cell run`), the monitor and the camera
calibration command live here, and may import every other layer, each command lazily
(inside its function, so `cell monitor` loads no simulator). Nothing imports `cell.cli`;
other processes start it as `python -m cell.cli`.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from cell.config import CellConfig, ConfigError, load_config

logger = logging.getLogger(__name__)

EXIT_CONFIG = 2


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="TOML file merged over the default")
    parser.add_argument(
        "--set",
        dest="sets",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override one config value (repeatable), e.g. --set sim.pellets=20",
    )
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")


BUS_COMMANDS = ("run", "sim", "perception", "control", "monitor", "calibrate", "router",
                "camera", "record", "replay", "dashboard")


def _bus_flags(parser: argparse.ArgumentParser) -> None:
    """`--connect` / `--listen` / `--mode`: where this process joins the bus (`bus.*`)."""
    parser.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                        help="join the bus that listens here, e.g. tcp/10.0.0.1:7447 (a "
                             "router, another host; repeatable). Without --listen this "
                             "process then binds no well-known endpoint of its own")
    parser.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                        help="listen here (repeatable; bus.listen)")
    parser.add_argument("--mode", choices=["peer", "client"],
                        help="Zenoh mode (bus.mode): a client talks only through the "
                             "peer or router it connects to")


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logger.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def cmd_run(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Start the whole cell and clear the scene into the configured placement."""
    from cell.cli.launcher import main as run_main

    return run_main(cfg, _stop_on_signals(), args.config, _sets_from_flags(args), args.report,
                    args.logs, args.truth, record=args.record)


def cmd_control(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Run the cell controller (the behaviour tree) against peers on the bus."""
    from trees.control import main as control_main

    return control_main(cfg, _stop_on_signals(), args.report, args.events)


def cmd_tree(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Print the configured tree as text and as dot."""
    import py_trees

    from trees.factory import create_root

    root = create_root(cfg)
    print(py_trees.display.unicode_tree(root))
    if args.render:
        print(py_trees.display.dot_tree(root).to_string())
    return 0


def cmd_sim(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Start the simulated cell and its KUKA driver peer."""
    from drivers.bullet.peer import main as sim_main

    return sim_main(cfg, _stop_on_signals())


def cmd_camera(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Serve a real camera (device, stream, video file or photo folder) on the bus."""
    from drivers.camera.peer import main as camera_main
    from drivers.camera.sources import KINDS, SourceError, SourceSpec

    kind = next(k for k in KINDS if getattr(args, k) is not None)
    try:
        return camera_main(cfg, SourceSpec(kind, str(getattr(args, kind))), args.fixed_mount,
                           _stop_on_signals())
    except ConfigError as exc:
        print(f"cell: invalid configuration: {exc}", file=sys.stderr)
    except SourceError as exc:
        print(f"cell: {exc}", file=sys.stderr)
    return EXIT_CONFIG


def cmd_bench(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Run a benchmark and print its figures (optionally also as JSON)."""
    import json
    from pathlib import Path

    if args.suite == "cell":
        from rich.console import Console

        from cell.bench import format_markdown, run_cell_bench

        console = Console(stderr=True)

        def progress(done: int, total: int, run: dict[str, Any]) -> None:
            totals = (run.get("report") or {}).get("totals") or {}
            console.print(f"scene {done}/{total}: {run['mode']} seed {run['seed']}: "
                          f"{totals.get('placed', '?')}/{run['pellets']} placed by the report, "
                          f"{run['wall_s']:.0f} s wall")

        preset = "full" if args.full else "dense" if args.dense else "quick"
        modes = tuple(m.strip() for m in args.modes.split(",")) if args.modes else None
        known = ("bin", "grid", "hole")
        if modes is not None and (not modes or any(m not in known for m in modes)):
            print(f"cell: --modes: {args.modes!r}: give placement modes from "
                  f"{', '.join(known)}, comma-separated", file=sys.stderr)
            return EXIT_CONFIG
        result = run_cell_bench(cfg, preset=preset, seed=args.bench_seed, scenes=args.scenes,
                                out_dir=Path(args.out), config=args.config, sets=args.sets,
                                baselines=not args.no_baselines, modes=modes,
                                progress=progress)
        report = format_markdown(result) + f"\nresults: {args.out}/ (bench.md, bench.json, plots)"
    elif args.suite == "perception" and args.workers:
        from cell.bench.pool import format_report as format_pool
        from cell.bench.pool import run_pool_bench

        try:
            sizes = [int(n) for n in args.workers.split(",")]
        except ValueError:
            sizes = []
        if not sizes or any(n < 1 or n > 8 for n in sizes):
            print(f"cell: --workers: {args.workers!r}: give pool sizes 1-8, comma-separated "
                  "(e.g. 1,2)", file=sys.stderr)
            return EXIT_CONFIG
        result = run_pool_bench(cfg, sizes, seed=args.bench_seed)
        report = format_pool(result)
    elif args.suite == "perception":
        from cell.bench.perception import format_report, run_perception_bench

        scenes = args.scenes if args.scenes is not None else 10 if args.quick else 50
        result = run_perception_bench(cfg, scenes=scenes, seed=args.bench_seed,
                                      dense_scenes=3 if args.quick else 10)
        report = format_report(result)
    elif args.suite == "hosts":
        from cell.bench.hosts import format_report as format_hosts
        from cell.bench.hosts import run_hosts_bench

        result = run_hosts_bench(seeds=args.scenes or 2)
        report = format_hosts(result)
    elif args.suite == "tls":
        from cell.bench.tls import format_report as format_tls
        from cell.bench.tls import run_tls_bench

        result = run_tls_bench(cfg)
        report = format_tls(result)
    elif args.suite == "camera":
        from cell.bench.camera import format_report as format_camera
        from cell.bench.camera import run_camera_bench

        result = run_camera_bench(cfg, seed=args.bench_seed)
        report = format_camera(result)
    else:
        from cell.bench.sim import format_report as format_sim
        from cell.bench.sim import run_sim_bench

        result = run_sim_bench(cfg)
        report = format_sim(result)
    print(report)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        logger.info("wrote %s", args.json)
    return 0


def cmd_perception(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Run one perception worker."""
    from cell.workers.perception import main as perception_main

    return perception_main(cfg, _stop_on_signals(), name=args.name)


def cmd_calibrate(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Calibrate the wrist camera with the robot and the checkerboard, or from photos."""
    if args.images:
        from cell.cli.calibrate import from_photos

        return from_photos(args.images, args.pattern, args.grid, args.spacing, args.out,
                           args.robot_poses, cfg)
    from cell.cli.calibrate import main as calibrate_main

    return calibrate_main(cfg, args.out, args.views)


def cmd_train(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Train the PCA+SVR orientation model on crops the sim renders."""
    from cell.bench.train import main as train_main

    return train_main(cfg, args.out, args.crops, args.seed)


def cmd_record(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Record every sample and token of the cell's bus to an MCAP file."""
    from cell.cli.record import record_main

    return record_main(cfg, _stop_on_signals(), args.out, args.duration)


def cmd_replay(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Republish a recording onto the bus (what a cell publishes to be watched, no command)."""
    from cell.cli.record import replay_main

    return replay_main(cfg, _stop_on_signals(), args.file, args.speed, args.as_id)


def cmd_report(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Rebuild the run report from a recording."""
    from cell.cli.record import report_main

    return report_main(cfg, args.file, args.out)


def cmd_monitor(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Print every message on the cell's bus (read-only)."""
    from cell.cli.monitor import main as monitor_main

    return monitor_main(cfg, _stop_on_signals(), key=args.key, duration=args.duration, raw=args.raw,
                        cell=args.cell)


def cmd_dashboard(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Serve a live web page of the cell (read-only but for the e-stop)."""
    from cell.cli.dashboard import DashboardError
    from cell.cli.dashboard import main as dashboard_main

    try:
        return dashboard_main(cfg, _stop_on_signals(), host=args.host, port=args.port,
                              cell_id=args.cell, frame_hz=args.frame_hz)
    except DashboardError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG


def cmd_router(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Run Zenoh's router on bus.listen, for a site with several hosts."""
    from cell.cli.router import main as router_main

    return router_main(cfg, _stop_on_signals(), admin=args.admin)


def cmd_certs(args: argparse.Namespace, cfg: CellConfig) -> int:
    """Make the cell's CA and a certificate per role in DIR, or show what DIR holds."""
    from pathlib import Path

    from cell.bus.certs import ROLES, CertError, make_certs, show_certs

    folder = Path(args.dir).expanduser()
    try:
        if not args.show:
            made = make_certs(folder, days=args.days, hosts=tuple(args.host) or
                              ("127.0.0.1", "localhost"))
            print(f"wrote {len(made)} files to {folder} (roles: {', '.join(ROLES)}); "
                  f"turn TLS on with --set bus.tls_dir={folder}")
        for info in show_certs(folder):
            state = ("EXPIRED" if info.expired else "valid") if info.signed_by_ca else \
                "NOT SIGNED BY ca.pem"
            print(f"{info.file:16} role {info.role:18} issuer {info.issuer:18} "
                  f"until {info.not_after:%Y-%m-%d}  {state}")
    except (CertError, OSError) as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    return 0


Command = Callable[[argparse.Namespace, CellConfig], int]


def _command(sub: Any, name: str, func: Command, help: str) -> argparse.ArgumentParser:
    """One subcommand: its parser with the common flags, run by `func`."""
    p: argparse.ArgumentParser = sub.add_parser(name, help=help)
    _common(p)
    if name in BUS_COMMANDS:
        _bus_flags(p)
    p.set_defaults(func=func)
    return p


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = argparse.ArgumentParser(
        prog="cell",
        description="monopick: monocular-vision pellet picking cell over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = _command(sub, "run", cmd_run,
                 "run the whole cell: sim, perception, controller (the main job)")
    p.add_argument("--report", metavar="FILE", help="write the run report (JSON) here")
    p.add_argument("--logs", metavar="DIR", help="children's logs (default: a temp dir)")
    p.add_argument("--truth", metavar="FILE", help="sim only: save sim/truth at the end")
    p.add_argument("--record", metavar="FILE",
                   help="also record the run's bus to this MCAP file (as cell record)")

    p = _command(sub, "control", cmd_control, "run the cell controller (behaviour tree) on the bus")
    p.add_argument("--report", metavar="FILE", help="write the run report (JSON) here")
    p.add_argument("--events", metavar="FILE", help="also write every event here (JSON lines)")

    p = _command(sub, "tree", cmd_tree, "print the configured behaviour tree")
    p.add_argument("--render", action="store_true", help="also print it as graphviz dot")

    p = _command(sub, "sim", cmd_sim, "start the simulated cell and its KUKA driver peer")
    p.add_argument("--seed", type=int, help="scene seed (sim.seed)")
    p.add_argument("--pellets", type=int, help="number of pellets (sim.pellets)")
    p.add_argument("--gui", action="store_true", help="open the PyBullet GUI (needs a display)")

    p = _command(sub, "camera", cmd_camera,
                 "serve a real camera on the bus (camera/capture, camera/image)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--device", type=int, metavar="N", help="OpenCV VideoCapture index")
    source.add_argument("--url", metavar="URL", help="a stream OpenCV opens (rtsp://, http://)")
    source.add_argument("--video", metavar="FILE", help="a video file, served in order, looped")
    source.add_argument("--images", metavar="DIR", help="a folder of images, by name, looped")
    p.add_argument("--fixed-mount", action="store_true",
                   help="the camera does not move: every frame's T_world_flange is "
                        "camera_driver.fixed_pose (default: the flange of robot/state)")

    p = _command(sub, "perception", cmd_perception,
                 "run a perception worker (segment, pose, holes)")
    p.add_argument("--name", default="0", help="worker name (liveliness: perception/NAME)")
    p.add_argument("--cell", dest="cells", metavar="ID", action="append", default=[],
                   help="serve this cell (repeatable; perception.cells; default cell.id)")

    p = _command(sub, "calibrate", cmd_calibrate, "calibrate the wrist camera (Zhang + hand-eye)")
    p.add_argument("--out", help="where to write the calibration JSON")
    p.add_argument("--views", type=int, default=30, help="checkerboard views to use")
    p.add_argument("--images", metavar="DIR",
                   help="calibrate from the photos in DIR instead (no robot, no bus): "
                        "writes the intrinsics (default: the state dir's intrinsics.json)")
    p.add_argument("--pattern", choices=["chessboard", "circles", "acircles"],
                   default="chessboard", help="with --images: the printed pattern")
    p.add_argument("--grid", default="9x6",
                   help="with --images: COLSxROWS (inner corners, or circles)")
    p.add_argument("--spacing", type=float, default=0.025,
                   help="with --images: metres between neighbouring corners or circles")
    p.add_argument("--robot-poses", metavar="FILE",
                   help="with --images: JSON {photo name: T_world_flange, 16 numbers}: adds "
                        "the hand-eye mount and writes the perception worker's calibration")

    p = _command(sub, "train", cmd_train, "train the PCA+SVR orientation model from sim crops")
    p.add_argument("--out", help="model file (.npz); default: the packaged model")
    p.add_argument("--crops", type=int, default=1500, help="training crops")
    p.add_argument("--seed", type=int, default=0, help="data set seed")

    _bench_flags(_command(sub, "bench", cmd_bench, "run a benchmark and print its figures"))

    p = _command(sub, "certs", cmd_certs,
                 "make the cell's CA and a certificate per role (mutual TLS, bus.tls_dir)")
    p.add_argument("dir", metavar="DIR", help="folder of ca.pem and ROLE.pem / ROLE.key")
    p.add_argument("--show", action="store_true",
                   help="only print each certificate's role, issuer and expiry")
    p.add_argument("--days", type=int, default=825, help="validity of the role certificates")
    p.add_argument("--host", action="append", default=[],
                   help="address or name the peers are reached at (repeatable; "
                        "default 127.0.0.1 and localhost)")

    p = _command(sub, "router", cmd_router,
                 "run a Zenoh router for several hosts (peers join with --connect)")
    p.add_argument("--admin", action="store_true",
                   help="serve Zenoh's admin space (@/<zid>/router/**) read-only")

    p = _command(sub, "monitor", cmd_monitor, "live view of the cell from its bus (read-only)")
    p.add_argument("--key", default="**", help="key expression under cell/<id>/ (default **)")
    p.add_argument("--cell", metavar="ID",
                   help="watch only this cell (default: every cell on the bus)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after N seconds (0: never)")
    p.add_argument("--raw", action="store_true",
                   help="one whole JSON line per sample, no live view (what a pipe gets)")

    p = _command(sub, "dashboard", cmd_dashboard,
                 "a live web page of the cell: frame, tree, counts, events, e-stop")
    p.add_argument("--port", type=int, default=8080, help="HTTP port of the page (8080)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (127.0.0.1; 0.0.0.0 opens the e-stop to the "
                        "network)")
    p.add_argument("--cell", metavar="ID",
                   help="watch only this cell (default: every cell/*/, cell.id first)")
    p.add_argument("--frame-hz", type=float, default=2.0,
                   help="frames per second sent to each page at most (2)")

    p = _command(sub, "record", cmd_record, "record the cell's bus to an MCAP file")
    p.add_argument("--out", metavar="FILE", required=True, help="the MCAP file to write")
    p.add_argument("--duration", type=float, default=0.0,
                   help="stop after S seconds (0: at Ctrl-C)")

    p = _command(sub, "replay", cmd_replay,
                 "republish a recording onto the bus (state, frames, tree, events; no command)")
    p.add_argument("file", metavar="FILE", help="a recording (cell record, cell run --record)")
    p.add_argument("--speed", type=float, default=1.0, help="times the recorded pace")
    p.add_argument("--as", dest="as_id", metavar="ID",
                   help="play it as cell ID (default: the recorded cell's id)")

    p = _command(sub, "report", cmd_report, "rebuild the run report from a recording")
    p.add_argument("file", metavar="FILE", help="a recording (cell record, cell run --record)")
    p.add_argument("--out", metavar="FILE", help="write the report (JSON) here, not to stdout")
    return parser


def _bench_flags(p: argparse.ArgumentParser) -> None:
    """The flags of `cell bench`."""
    p.add_argument("suite", nargs="?", default="cell",
                   choices=["cell", "sim", "perception", "tls", "hosts", "camera"],
                   help="what to measure: cell (the whole cell end to end, the default), "
                        "sim (physics, render), perception (static frames) or tls (a "
                        "capture and a bin cycle with mutual TLS off and on), camera "
                        "(what cell camera serves from a 640x480 video) or hosts (one "
                        "cell over five network namespaces behind a router, 10 ms links "
                        "against loopback; root)")
    p.add_argument("--scenes", metavar="N", type=int,
                   help="cell: scenes per placement mode; perception: scenes (default 50)")
    p.add_argument("--seed", dest="bench_seed", metavar="S", type=int, default=0,
                   help="first scene seed")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="cell (default): >= 100 pellets in three modes, < 15 min; "
                           "perception: 10 scenes, 3 dense ones")
    size.add_argument("--full", action="store_true", help="cell: >= 1000 pellets")
    size.add_argument("--dense", action="store_true",
                      help="cell: 4 full trays of 30-40 pellets in one layer, many touching, "
                           "into the bin")
    p.add_argument("--modes", metavar="M,M", help="cell: only these placement modes")
    p.add_argument("--out", metavar="DIR", default="bench-results",
                   help="cell: results folder (markdown, JSON, plots, run logs)")
    p.add_argument("--no-baselines", action="store_true",
                   help="cell: skip the perception baselines")
    p.add_argument("--workers", metavar="N,N",
                   help="perception: frames per second with pools of N `cell perception` "
                        "workers on a loopback bus (e.g. 1,2), and the fail-over time")
    p.add_argument("--json", metavar="FILE", help="also write the result as JSON to FILE")


def _sets_from_flags(args: argparse.Namespace) -> list[str]:
    sets = list(args.sets)
    connect, listen = getattr(args, "connect", []), getattr(args, "listen", [])
    if connect:
        sets.append(f"bus.connect={json.dumps(connect)}")
    if listen:
        sets.append(f"bus.listen={json.dumps(listen)}")
    if getattr(args, "cells", None):
        sets.append(f"perception.cells={json.dumps(args.cells)}")
    if getattr(args, "mode", None):
        sets.append(f"bus.mode={json.dumps(args.mode)}")
    for flag, key in (("seed", "sim.seed"), ("pellets", "sim.pellets")):
        value = getattr(args, flag, None)
        if value is not None:
            sets.append(f"{key}={value}")
    if getattr(args, "gui", False):
        sets.append("sim.gui=true")
    return sets


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cell` console script."""
    args = build_parser().parse_args(argv)
    _setup_logging(args.log_level)
    try:
        cfg = load_config(args.config, _sets_from_flags(args))
    except ConfigError as exc:
        print(f"cell: invalid configuration: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if getattr(args, "connect", None) and not getattr(args, "listen", None):
        # joining a bus that listens elsewhere: the well-known endpoint is not ours to bind
        cfg = cfg.model_copy(update={"bus": cfg.bus.model_copy(
            update={"listen": list(cfg.bus.peer_listen)})})
    if cfg.placement.custom and args.func in (cmd_run, cmd_control, cmd_tree):
        from trees.placement import load_custom

        try:  # a plug-in that cannot be loaded is a config error, before anything starts
            load_custom(cfg.placement.custom)
        except ValueError as exc:
            print(f"cell: invalid configuration: {exc}", file=sys.stderr)
            return EXIT_CONFIG
    func: Command = args.func
    from cell.bus.session import BusOpenError

    try:
        return func(args, cfg)
    except BusOpenError as exc:
        print(f"cell: {exc}", file=sys.stderr)
        return EXIT_CONFIG


def _setup_logging(level: str) -> None:
    from rich.console import Console
    from rich.logging import RichHandler

    logging.basicConfig(
        level=level.upper(),
        format="%(name)s: %(message)s",
        handlers=[RichHandler(show_path=False, console=Console(stderr=True))],
    )

