"""``condt results export|import|list|remove`` (parsed in `lab.cli`): results bundles on this
machine's own database and MLflow store (CONDT_DATABASE_URL, MLFLOW_TRACKING_URI, both under
$CONDT_HOME by default), no server needed; a running `condt serve` on the same database shows the
change at its next read. Exit codes: 0 done, 2 refused (the message says why; nothing changed)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.bundles import format

if TYPE_CHECKING:
    from sqlalchemy.orm import Session


def _fail(command: str, message: str) -> int:
    print(f"condt results {command}: {message}", file=sys.stderr)
    return 2


@contextmanager
def _session() -> Iterator[Session]:
    """A session on the configured database, migrated to this version's tables first."""
    from service.core.config import get_settings
    from service.db import Database

    db = Database(get_settings().resolved_database_url())
    try:
        db.create_all()
        with db.session() as session:
            yield session
    finally:
        db.dispose()


def _refusals() -> tuple[type[Exception], ...]:
    from service.sweeps import Conflict, NotFound

    return format.BundleError, Conflict, NotFound, ValueError, RuntimeError


def _guarded(command: str, work: Callable[[Session], int]) -> int:
    try:
        with _session() as session:
            return work(session)
    except _refusals() as exc:
        return _fail(command, str(exc))


def _describe(bundle: dict[str, Any]) -> str:
    sweeps = ", ".join(f"sweep {s['id']} (was {s['source_id']}: {s['name']}, {s['runs']} runs)"
                       for s in bundle["sweeps"])
    return (f"bundle {bundle['id']} '{bundle['name']}' from instance {bundle['source_instance']}, exported "
            f"{bundle['exported_at'][:19].replace('T', ' ')} UTC: {sweeps}\n"
            f"  runs ran at commit {', '.join(bundle['commits']) or 'unknown'}"
            + (f" on {'; '.join(bundle['machines'])}" if bundle["machines"] else ""))


def cmd_export(args: argparse.Namespace) -> int:
    from service.bundles.export import export_bundle

    out = Path(args.output)

    def work(session: Session) -> int:
        data = export_bundle(session, args.sweep, args.name)
        manifest = format.read(data)[0]
        partial = out.with_name(out.name + ".partial")  # written whole, then renamed into place
        partial.write_bytes(data)
        partial.replace(out)
        print(f"wrote {out}: {len(manifest['sweeps'])} sweep(s), {manifest['runs']} runs, "
              f"{len(data):,} bytes, format version {manifest['version']}, sha256 {manifest['sha256']}\n"
              f"  runs ran at commit {', '.join(manifest['commits']) or 'unknown'}\n"
              f"  import it elsewhere with: condt results import {out}")
        return 0

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail("export", f"cannot write {out}: {exc}")
    return _guarded("export", work)


def cmd_import(args: argparse.Namespace) -> int:
    from service.bundles.store import import_bundle

    path = Path(args.file)
    if not path.is_file():
        return _fail("import", f"{path}: no such file")

    def work(session: Session) -> int:
        bundle = import_bundle(session, path.read_bytes())
        print(f"imported {_describe(bundle)}\n  read-only; the results pages show them, marked imported")
        return 0

    code = _guarded("import", work)
    if code:
        print(f"condt results import: {path} was not imported; nothing was changed", file=sys.stderr)
    return code


def import_published(folder: Path, say: Callable[[str], None] = print) -> list[str]:
    """Import every bundle file (``*.condt.zip``) in `folder` that this instance does not hold yet
    (the same file, by its checksum): what `make demo` does with the project's own reproductions
    in docs/reproduction/. A bundle that cannot be imported is reported and skipped; the others
    still go in. The names of the bundles imported now."""
    from sqlalchemy import select

    from service.bundles.store import import_bundle
    from service.models import Bundle

    done: list[str] = []
    files = sorted(folder.glob("*.condt.zip")) if folder.is_dir() else []
    if not files:
        return done
    with _session() as session:
        held = set(session.scalars(select(Bundle.sha256)))
        for path in files:
            data = path.read_bytes()
            try:
                checksum = format.read(data)[0]["sha256"]  # the payload's, as the database keeps it
                if checksum in held:
                    continue
                bundle = import_bundle(session, data)
            except _refusals() as exc:
                say(f"{path.name}: not imported: {exc}")
                continue
            held.add(checksum)
            done.append(bundle["name"])
            say(f"imported {path.name}: {len(bundle['sweeps'])} sweep(s), "
                f"{sum(s['runs'] for s in bundle['sweeps'])} runs (read-only, marked imported)")
    return done


def cmd_list(args: argparse.Namespace) -> int:
    from service.bundles.store import list_bundles

    def work(session: Session) -> int:
        bundles = list_bundles(session)
        if args.json:
            import json

            print(json.dumps(bundles, indent=2))
        for bundle in [] if args.json else bundles:
            print(_describe(bundle))
        if not bundles and not args.json:
            print("no bundles imported (condt results import FILE)")
        return 0

    return _guarded("list", work)


def cmd_remove(args: argparse.Namespace) -> int:
    from service.bundles.store import remove_bundle

    def work(session: Session) -> int:
        bundle = remove_bundle(session, args.id)
        print(f"removed {_describe(bundle)}")
        return 0

    return _guarded("remove", work)

