"""The `condt` command: the core's commands (`condt.cli`: train, presets, data) plus those
that use the service's code: `serve` and `demo` (which start it), `db upgrade`, `results`
(bundles: `service.bundles.commands`) and `sweep` (`lab.sweep`, a client of the REST API that
reads the estimate through the service's model). The service is imported only when one of them
runs, so `condt --help` stays instant."""

from __future__ import annotations

import argparse

from condt.cli import build_parser as core_parser
from condt.cli import lazy_command
from lab.sweep import add_sweep_commands


def cmd_serve(args: argparse.Namespace) -> int:
    from lab.server import serve

    return serve(args.host, args.port, insecure=args.insecure)


def add_results_commands(sub) -> None:
    """`condt results export|import|list|remove`: results bundles on $CONDT_HOME's own database and
    MLflow store (docs/results.md)."""
    here = "service.bundles.commands"
    p = sub.add_parser("results", help="results bundles: carry finished sweeps to another instance")
    results = p.add_subparsers(dest="results_command", required=True)
    p = results.add_parser("export", help="write finished sweeps, their runs and curves to one file")
    p.add_argument("--sweep", type=int, action="append", required=True, metavar="N",
                   help="a finished sweep's id (repeatable)")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="e.g. results.condt.zip")
    p.add_argument("--name", help="the bundle's name (default: the sweeps and this instance)")
    p.set_defaults(func=lazy_command(here, "cmd_export"))
    p = results.add_parser("import", help="import a bundle as read-only sweeps")
    p.add_argument("file", metavar="FILE")
    p.set_defaults(func=lazy_command(here, "cmd_import"))
    p = results.add_parser("list", help="the imported bundles")
    p.add_argument("--json", action="store_true", help="as GET /api/bundles answers")
    p.set_defaults(func=lazy_command(here, "cmd_list"))
    p = results.add_parser("remove", help="remove an imported bundle with its sweeps and runs")
    p.add_argument("id", type=int, metavar="ID")
    p.set_defaults(func=lazy_command(here, "cmd_remove"))


def add_service_commands(sub) -> None:
    """`condt serve`, `condt db upgrade`, `condt results`, `condt sweep` and `condt demo` on the
    `condt` command's subparsers."""
    add_sweep_commands(sub)  # beside the core's, where `condt --help` has always listed it
    p = sub.add_parser("serve", help="the API, the dashboard and the scheduler in one process "
                       "(an embedded Ray unless RAY_ADDRESS is set)")
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address (default %(default)s; any other needs CONDT_API_TOKEN or --insecure)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--insecure", action="store_true",
                   help="serve a non-loopback address without CONDT_API_TOKEN (an open API)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("db", help="the service's database (CONDT_DATABASE_URL)")
    db = p.add_subparsers(dest="db_command", required=True)
    p = db.add_parser("upgrade", help="migrate it to this version's tables, keeping every sweep and "
                      "run (`condt serve` does this at start)")
    p.set_defaults(func=lazy_command("service.db", "cmd_upgrade"))

    add_results_commands(sub)

    p = sub.add_parser("demo", help="the README's demo: the service and a sweep of the five variants")
    p.add_argument("--steps", type=int, default=300, help="main-phase steps per run")
    p.add_argument("--seeds", type=int, default=2, help="training seeds per variant")
    p.add_argument("--transitions", type=int, default=20_000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.set_defaults(func=lazy_command("lab.demo", "cmd_demo"))


def build_parser() -> argparse.ArgumentParser:
    return core_parser(add_service_commands)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)
