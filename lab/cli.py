"""The `condt` command: the core's commands (`condt.cli`: train, presets, data, sweep) plus the
two that start the service, `serve` and `demo`. The service is imported only when one of them
runs, so `condt --help` stays instant."""

from __future__ import annotations

import argparse

from condt.cli import build_parser as core_parser
from condt.cli import lazy_command


def cmd_serve(args: argparse.Namespace) -> int:
    from lab.server import serve

    return serve(args.host, args.port, insecure=args.insecure)


def add_service_commands(sub) -> None:
    """`condt serve`, `condt db upgrade` and `condt demo` on the `condt` command's subparsers."""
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
