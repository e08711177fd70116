"""The ``trackbench`` command line.

Each command is one ``add_parser`` block in ``build_parser`` plus one ``cmd_<name>`` handler that
takes the parsed arguments and returns the exit code. Heavy modules are imported inside the
handlers so that ``trackbench --help`` stays fast.
"""

from __future__ import annotations

import argparse
import getpass
import importlib
import json
import sys
from pathlib import Path
from typing import Any

from app import __version__
from app.settings import Settings, format_address, load_settings, parse_address

DATABASE_HELP = ("database URL (default $TRACKBENCH_DATABASE, else sqlite:///var/trackbench.db); "
                 "PostgreSQL works too")

# Figure name on the command line -> (module, writer function).
FIGURES = {
    "fig6": ("app.figures", "write_fig6"),
    "sec52": ("app.sec52", "write_sec52"),
}


def cmd_figures(args: argparse.Namespace) -> int:
    """Write one of the paper's figures (PNGs and CSV data) into a directory."""
    module_name, function = FIGURES[args.figure]
    # import_module (not `from app import figures`) so that tests can stand in a fake module.
    write = getattr(importlib.import_module(module_name), function)
    options = {"doc": Path(args.doc)} if args.doc else {}
    for path in write(Path(args.out), progress=not args.no_progress, **options):
        print(path)
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """Run a test headless against the emulated bench; exit 0 if its verdict is pass (and it
    completed), 1 for fail or not judged."""
    from app.simulate import simulate
    from core.metrics import json_safe

    out = Path(args.out) if args.out else None
    run, paths = simulate(args.profile, out, cross_coupling=False if args.no_ccc else None,
                          show_progress=not args.no_progress)
    if args.json:
        print(json.dumps(json_safe(run.metrics)))
    else:
        for path in paths:
            print(path)
        verdict = run.metrics["verdict"].upper()
        print(f"{run.profile.name}: {verdict}", *run.metrics["failures"], sep="\n  ",
              file=sys.stderr)
    return 0 if run.metrics["passed"] else 1


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Run the paper's closed-loop cases and write the side-by-side report."""
    from app.reproduce import write_report

    for path in write_report(Path(args.out), progress=not args.no_progress):
        print(path)
    return 0


# --- server, users, database, worker, campaigns -------------------------------------------------

# Options fall back to app/settings.py's environment variables (the defaults below).


def _address_option(option: str, free_port_ok: bool = False) -> Any:
    """An argparse ``type`` for a HOST:PORT option: the parsed (host, port)."""
    def parse(text: str) -> tuple[str, int]:
        try:
            return parse_address(text, option, free_port_ok=free_port_ok)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def cmd_serve(args: argparse.Namespace) -> int:
    """Start the server (REST API, live WebSocket) and its bench workers."""
    from app.server import serve
    from app.storage import check_connection, database_url

    check_connection(database_url(args.database))  # a clear error (exit 2) before anything starts
    serve(args.host, args.port, args.database, worker_address=args.worker_listen,
          authkey=load_settings().worker_key_bytes,
          spawn_local_workers=not args.no_local_workers)
    return 0


def _read_password(from_stdin: bool) -> str:
    if from_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        password = getpass.getpass("password: ")
        if getpass.getpass("again: ") != password:
            raise ValueError("password: the two entries differ")
    if not password:
        raise ValueError("password: empty (pipe it in with --password-stdin)")
    return password


def cmd_users_add(args: argparse.Namespace) -> int:
    """Add a user to the database (migrated first if needed)."""
    import re

    from app.api.schemas import SAFE_NAME_PATTERN
    from app.storage import database_url, make_engine, make_sessionmaker, session_scope, upgrade
    from app.storage.auth import check_password, create_user

    if not re.match(SAFE_NAME_PATTERN, args.name):  # the API's rules for names and passwords
        raise ValueError(f"name: {args.name!r} is not a valid user name (letters, digits, '.', "
                         "'_', '-'; at most 64, starting with a letter or digit)")
    password = check_password(_read_password(args.password_stdin))
    url = database_url(args.database)
    upgrade(url)
    engine = make_engine(url)
    try:
        with session_scope(make_sessionmaker(engine)) as session:
            create_user(session, args.name, args.role, password)
    finally:
        engine.dispose()
    print(f"added user {args.name!r} ({args.role})")
    return 0


def cmd_db_upgrade(args: argparse.Namespace) -> int:
    """Migrate the database to the newest schema (creates a fresh one)."""
    from app.storage import check_connection, current_revision, database_url, upgrade

    url = database_url(args.database)
    check_connection(url)
    upgrade(url)
    print(f"database at revision {current_revision(url)}")
    return 0


def cmd_runs_archive(args: argparse.Namespace) -> int:
    """Write each run that ended before --before as MF4 and report under --to, prune its trace."""
    from app.archive import archive_runs, parse_before
    from app.storage import check_connection, database_url

    before = parse_before(args.before)
    url = database_url(args.database)
    check_connection(url)
    archived = archive_runs(url, before, Path(args.to))
    for item in archived:
        print(f"run {item.run_id}: {item.samples} samples -> {item.directory}")
    print(f"{len(archived)} run(s) archived to {Path(args.to).resolve()}", file=sys.stderr)
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    """Run a bench worker that connects to a server (key from $TRACKBENCH_WORKER_KEY)."""
    from app.worker import run_worker

    return run_worker(args.bench, args.connect, kind=args.kind, config=args.config,
                      reconnect=not args.no_reconnect)


def _client(args: argparse.Namespace) -> Any:  # an app.client.Client
    from app.client import Client

    if not args.server:
        raise ValueError("--server: the server's URL is needed (or $TRACKBENCH_SERVER)")
    if args.user:
        return Client.login(args.server, args.user, _read_password(args.password_stdin))
    token = load_settings().token
    if not token:
        raise ValueError("log in with --user NAME --password-stdin, or set $TRACKBENCH_TOKEN")
    return Client(args.server, token)


def cmd_campaign_run(args: argparse.Namespace) -> int:
    """Queue a campaign from a spec file, follow it, print the metrics table.

    Exit 0 if every run completed and passed, 1 if not."""
    from tqdm import tqdm

    from app.client import ApiError, load_campaign_spec, metrics_table, submit_campaign

    spec = load_campaign_spec(args.spec)
    with _client(args) as client:
        try:
            campaign = submit_campaign(client, spec)
        except ApiError as exc:
            raise ValueError(f"the server refused the campaign: {exc}") from None
        total = len(campaign["runs"])
        print(f"campaign {campaign['id']} {campaign['name']!r}: {total} run(s) queued",
              file=sys.stderr)
        with tqdm(total=total, unit="run", disable=args.no_progress, leave=False,
                  desc=campaign["name"]) as bar:
            def update(state: dict) -> None:
                ended = sum(n for s, n in state["states"].items() if s not in ("queued",
                                                                               "running"))
                bar.update(ended - bar.n)
                bar.set_postfix_str(", ".join(f"{s} {n}" for s, n in state["states"].items()))

            campaign = client.follow_campaign(campaign["id"], update, poll=args.poll)
        if args.report:
            print(client.report("campaigns", campaign["id"], args.report), file=sys.stderr)
    print(metrics_table(campaign))
    ok = all(run["state"] == "completed" and run["passed"] for run in campaign["runs"])
    return 0 if ok else 1


def cmd_chamber_emulate(args: argparse.Namespace) -> int:
    """Run the emulated chamber PLC (a Modbus TCP server) in the foreground until Ctrl-C."""
    from drivers.chamber.emulated_plc import ChamberDynamics, ChamberModel, EmulatedChamberPlc
    from drivers.chamber.register_map import load_register_map

    register_map = load_register_map(args.map)  # a RegisterMapError (ValueError) lists problems
    options = {"heating_rate_k_per_min": args.heating_rate,
               "cooling_rate_k_per_min": args.cooling_rate,
               "temperature_time_constant_s": args.time_constant}
    dynamics = ChamberDynamics(**{k: v for k, v in options.items() if v is not None})
    plc = EmulatedChamberPlc(args.host, args.port, register_map, ChamberModel(dynamics))
    try:
        plc.start()
    except OSError as exc:
        raise ValueError(f"--port: {exc}") from None
    print(f"emulated chamber PLC: Modbus TCP on {plc.host}:{plc.port}, map "
          f"{register_map.source} (Ctrl-C stops)", file=sys.stderr, flush=True)
    try:
        plc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        plc.stop()
    print("emulated chamber PLC stopped", file=sys.stderr)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a campaign spec's simulations in parallel on Dask; write DIR/results.parquet.

    Exit 0 when every point ran (whatever the verdicts), 1 if a point raised (or with
    ``--server`` could not be stored), 2 for bad input or a server that cannot take the runs."""
    from app.sweep import INTERRUPTED, run_sweep

    server = _sweep_server(args) if args.server else None
    try:
        path, code = run_sweep(args.spec, Path(args.out), workers=args.workers,
                               scheduler=args.scheduler, progress=not args.no_progress,
                               report=Path(args.report) if args.report else None,
                               server=server, bench=args.bench)
    finally:
        if server is not None:
            server.close()
    if code == INTERRUPTED:
        print("interrupted: the points that finished are written", file=sys.stderr)
    print(path)
    return code


def _sweep_server(args: argparse.Namespace) -> Any:  # an app.client.Client
    """The client of ``--server``, logged in as ``campaign run`` does; ValueError naming the
    URL if it cannot be reached or refuses the log-in."""
    import httpx

    from app.client import ApiError

    try:
        return _client(args)
    except httpx.HTTPError as exc:
        raise ValueError(f"--server {args.server}: unreachable ({exc})") from None
    except ApiError as exc:
        raise ValueError(f"--server {args.server}: {exc}") from None


def cmd_can_check(args: argparse.Namespace) -> int:
    """Check a drive EDS (and a sensor DBC) for everything the CAN bench uses; 1 on problems."""
    from drivers.can.file_check import check_files

    problems = check_files(args.eds, args.dbc, args.mode.upper())
    for problem in problems:
        print(problem)
    checked = f"{args.eds}" + (f" and {args.dbc}" if args.dbc else "")
    print(f"{len(problems)} problem(s) in {checked} for {args.mode.upper()}" if problems
          else f"ok: {checked} offer everything the bench uses in {args.mode.upper()}")
    return 1 if problems else 0


def cmd_can_emulate_nodes(args: argparse.Namespace) -> int:
    """Run the emulated drives and sensor node on a unix channel in the foreground until
    Ctrl-C, for a ``can`` bench on that channel."""
    from app.simulate import resolve_profile
    from drivers.can import protocol as p
    from drivers.can.node_process import NodesSpec, run_nodes

    profile = resolve_profile(args.profile)
    spec = NodesSpec(profile.model_dump(mode="json"), args.channel, bitrate=args.bitrate,
                     plant_timing=args.plant_timing, plant_start="first-torque",
                     options={"node_ids": tuple(args.node_ids), "eds": args.eds or p.DEFAULT_EDS,
                              "dbc": args.dbc or p.DEFAULT_DBC})

    def ready(nodes: object) -> None:
        print(f"emulated CAN nodes: drives {args.node_ids[0]} and {args.node_ids[1]} and the "
              f"sensor node on unix channel {args.channel!r}, plant of {profile.name} "
              f"(Ctrl-C stops)", file=sys.stderr, flush=True)

    run_nodes(spec, ready)
    print("emulated CAN nodes stopped", file=sys.stderr)
    return 0


def build_parser(settings: Settings | None = None) -> argparse.ArgumentParser:
    """The parser; options default to ``settings`` (default: read from the environment, so
    ValueError naming a variable whose value is bad)."""
    env = settings if settings is not None else load_settings()
    parser = argparse.ArgumentParser(
        prog="trackbench",
        description="Test management for a dual-side load-simulation bench for tracked vehicles.",
    )
    parser.add_argument("--version", action="version", version=f"trackbench {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = commands.add_parser("figures", help="reproduce a figure of the paper")
    p.add_argument("figure", choices=sorted(FIGURES), help="which figure")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.add_argument(
        "--doc", metavar="FILE", help="also write the comparison into this Markdown document"
    )
    p.set_defaults(handler=cmd_figures)

    p = commands.add_parser("simulate", help="run a test headless against the emulated bench")
    p.add_argument("profile", metavar="PRESET_OR_FILE",
                   help="a preset name (straight, pulse-disturbance, delay-disturbance, "
                        "ramp-steering, load-steering-test) or a JSON/YAML profile file")
    p.add_argument("--no-ccc", action="store_true", help="switch cross-coupling off")
    p.add_argument("--out", metavar="DIR", help="output directory (default out/<profile name>)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.set_defaults(handler=cmd_simulate)

    p = commands.add_parser(
        "reproduce", help="run the paper's Figure 10A/10B/12/14 and Table 1 cases, write a report"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.set_defaults(handler=cmd_reproduce)

    p = commands.add_parser("serve", help="start the server and its bench workers")
    p.add_argument("--host", default=env.host,
                   help=f"address to listen on (default {env.host}; set by $TRACKBENCH_HOST)")
    p.add_argument("--port", type=int, default=env.port,
                   help=f"HTTP port (default {env.port}; set by $TRACKBENCH_PORT)")
    p.add_argument("--database", metavar="URL", help=DATABASE_HELP)
    p.add_argument("--worker-listen", metavar="HOST:PORT", default=env.worker_listen,
                   type=_address_option("--worker-listen", free_port_ok=True),
                   help="where bench workers connect (default "
                        f"{format_address(env.worker_listen)}, port 0: a free one; set by "
                        "$TRACKBENCH_WORKER_LISTEN)")
    p.add_argument("--no-local-workers", action="store_true", default=not env.local_workers,
                   help="start no worker processes: workers connect on their own "
                        "(or $TRACKBENCH_LOCAL_WORKERS=0)")
    p.set_defaults(handler=cmd_serve)

    p = commands.add_parser("users", help="manage users")
    users = p.add_subparsers(dest="users_command", metavar="ACTION", required=True)
    q = users.add_parser("add", help="add a user")
    q.add_argument("name", help="the user name")
    q.add_argument("--role", required=True, choices=("viewer", "operator", "admin"))
    q.add_argument("--password-stdin", action="store_true",
                   help="read the password (8 to 1024 characters) from the first line of "
                        "standard input")
    q.add_argument("--database", metavar="URL", help=DATABASE_HELP)
    q.set_defaults(handler=cmd_users_add)

    p = commands.add_parser("db", help="manage the database")
    db = p.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    q = db.add_parser("upgrade", help="migrate to the newest schema (creates a fresh database)")
    q.add_argument("--database", metavar="URL", help=DATABASE_HELP)
    q.set_defaults(handler=cmd_db_upgrade)

    p = commands.add_parser("runs", help="manage stored runs")
    runs = p.add_subparsers(dest="runs_command", metavar="ACTION", required=True)
    q = runs.add_parser("archive", help="write the MF4 and report of each run that ended "
                                        "before DATE to DIR, prune its trace from the database")
    q.add_argument("--before", required=True, metavar="DATE",
                   help="runs that finished before this ISO date or date-time (UTC unless "
                        "it names a zone)")
    q.add_argument("--to", required=True, metavar="DIR",
                   help="writes DIR/run-<id>/run-<id>.mf4 and run-<id>-report.html")
    q.add_argument("--database", metavar="URL", help=DATABASE_HELP)
    q.set_defaults(handler=cmd_runs_archive)

    p = commands.add_parser("worker", help="run a bench worker that connects to a server "
                                           "(also: python -m app.worker)")
    p.add_argument("--bench", default=env.bench,
                   help="the bench it drives (or $TRACKBENCH_BENCH)")
    p.add_argument("--connect", metavar="HOST:PORT", default=env.connect,
                   type=_address_option("--connect"),
                   help="the server's worker address (or $TRACKBENCH_CONNECT)")
    p.add_argument("--kind", help="the bench's kind if the server does not say: emulated "
                                  "(default), can or emulated-can")
    p.add_argument("--config", help="the bench's config if the server does not say: a JSON "
                                    "object, or @FILE holding one")
    p.add_argument("--no-reconnect", action="store_true",
                   help="exit when the connection to the server is lost (default: connect "
                        "again, with a backoff, until the server says shut down)")
    p.set_defaults(handler=cmd_worker)

    p = commands.add_parser("campaign", help="scripted campaigns on a server")
    campaign = p.add_subparsers(dest="campaign_command", metavar="ACTION", required=True)
    q = campaign.add_parser("run", help="queue a campaign from SPEC.yaml, follow it, print "
                                        "the metrics table")
    q.add_argument("spec", metavar="SPEC.yaml", help="the campaign (see docs/server.md)")
    q.add_argument("--server", metavar="URL", default=env.server,
                   help="e.g. http://127.0.0.1:8000 (or $TRACKBENCH_SERVER)")
    q.add_argument("--user", help="log in as this user (else the token in $TRACKBENCH_TOKEN)")
    q.add_argument("--password-stdin", action="store_true",
                   help="read the password from standard input")
    q.add_argument("--poll", type=float, default=0.5, help="seconds between status polls")
    q.add_argument("--report", metavar="FILE",
                   help="write the campaign report there (.pdf: PDF, else HTML)")
    q.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    q.set_defaults(handler=cmd_campaign_run)

    p = commands.add_parser("chamber", help="the environmental chamber's PLC (Modbus TCP)")
    chamber = p.add_subparsers(dest="chamber_command", metavar="ACTION", required=True)
    q = chamber.add_parser("emulate", help="run the emulated chamber PLC, a Modbus TCP server, "
                                           "until Ctrl-C (see docs/chamber.md)")
    q.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    q.add_argument("--port", type=int, default=5020, help="Modbus TCP port (default 5020)")
    q.add_argument("--map", metavar="FILE",
                   help="register map YAML (default drivers/chamber/default_map.yaml)")
    q.add_argument("--heating-rate", type=float, metavar="K_PER_MIN",
                   help="largest heating rate (default 3 K/min)")
    q.add_argument("--cooling-rate", type=float, metavar="K_PER_MIN",
                   help="largest cooling rate (default 2 K/min)")
    q.add_argument("--time-constant", type=float, metavar="S",
                   help="first-order time constant of the air temperature (default 120 s)")
    q.set_defaults(handler=cmd_chamber_emulate)
    p = commands.add_parser("sweep", help="run a campaign spec's simulations in parallel on Dask")
    p.add_argument("spec", metavar="SPEC.yaml", help="the campaign (see docs/sweeps.md)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="an existing Dask cluster, e.g. tcp://HOST:8786 (then --workers is unused)")
    p.add_argument("--out", required=True, metavar="DIR", help="writes DIR/results.parquet")
    p.add_argument("--report", metavar="FILE",
                   help="also write the campaign report of the results (PDF if FILE ends in "
                        ".pdf, else HTML)")
    p.add_argument("--server", metavar="URL",
                   help="also store each point as a run of a virtual bench on this server, "
                        "e.g. http://127.0.0.1:8000 (see docs/sweeps.md)")
    p.add_argument("--user", help="with --server: log in as this user (else the token in "
                                  "$TRACKBENCH_TOKEN)")
    p.add_argument("--password-stdin", action="store_true",
                   help="with --server: read the password from standard input")
    p.add_argument("--bench", default="virtual",
                   help="with --server: the virtual bench the runs go on (default virtual; "
                        "created if missing when the user is an admin)")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.set_defaults(handler=cmd_sweep)

    p = commands.add_parser("can", help="the CAN bench's files (see docs/can.md)")
    can = p.add_subparsers(dest="can_command", metavar="ACTION", required=True)
    q = can.add_parser("check", help="check a drive EDS and a sensor DBC for every object, "
                                     "frame and signal the bench uses; lists every problem")
    q.add_argument("--eds", required=True, metavar="FILE", help="the drives' EDS")
    q.add_argument("--dbc", metavar="FILE", help="the sensor node's DBC (default: not checked)")
    q.add_argument("--mode", choices=("cst", "pt", "csv", "pv"), default="cst",
                   help="the drive mode (default cst, what a run uses; pt: profile torque, "
                        "for a drive without cst; csv, pv: the velocity bench, pv profile "
                        "velocity for a drive without csv)")
    q.set_defaults(handler=cmd_can_check)
    q = can.add_parser("emulate-nodes", help="run the emulated drives and sensor node on a unix "
                                             "channel until Ctrl-C (see docs/can.md)")
    q.add_argument("--channel", required=True,
                   help="the unix bus channel (a name, or an absolute directory)")
    q.add_argument("--profile", default="ramp-steering", metavar="PRESET_OR_FILE",
                   help="the profile whose plant the nodes play (default ramp-steering)")
    q.add_argument("--plant-timing", choices=("realtime", "sync"), default="realtime",
                   help="the plant's time: real time, or one period per SYNC")
    q.add_argument("--bitrate", type=int, default=1_000_000)
    q.add_argument("--node-ids", type=int, nargs=2, default=[1, 2], metavar=("LEFT", "RIGHT"))
    q.add_argument("--eds", metavar="FILE", help="the drives' EDS (default the shipped one)")
    q.add_argument("--dbc", metavar="FILE", help="the sensor node's DBC (default the shipped one)")
    q.set_defaults(handler=cmd_can_emulate_nodes)

    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()
    except ValueError as exc:  # a bad environment variable, named in the message
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        # argparse exits on --help, --version and usage errors; return its code instead, so that
        # main() always returns an exit code (the console script passes it to sys.exit).
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return args.handler(args)
    except ValueError as exc:
        # Bad input from the user (a profile, a parameter): a message, not a traceback.
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
