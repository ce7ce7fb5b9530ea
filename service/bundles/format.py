"""A results bundle as a file: a ZIP archive (deflate) of two members.

* ``manifest.json``: ``format`` ("condt-results-bundle"), ``version`` (`VERSION`), ``payload``
  (the member's name), ``bytes`` and ``sha256`` of the payload's (unpacked) bytes, and a summary for
  a reader with ``unzip -p FILE manifest.json`` (name, export time, sweeps, commits, machines,
  budgets). Only the format, version, size and checksum are read back: the payload is the record.
* ``payload.json``: the sweeps and their runs (`service.bundles.content`), UTF-8 JSON.

`read` checks, in this order, and stops at the first fault with a `BundleError` that names it: a
ZIP archive at all (a truncated copy has lost the table of contents at its end), both members
intact (ZIP's own CRC-32), the manifest, the format and its version, the payload's size and
sha256 against the manifest, and JSON. A changed byte in either member fails one of these (the
ZIP's own bookkeeping, e.g. a member's timestamp, is not part of the record).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
import zlib
from typing import Any

FORMAT = "condt-results-bundle"
VERSION = 1  # what this version writes
READABLE_VERSIONS = (1,)  # what it reads: a newer one needs a newer ConDT Lab
MANIFEST, PAYLOAD = "manifest.json", "payload.json"
MAX_FILE_BYTES = 256 * 2**20  # a bundle of a few hundred runs with their curves is a few MB
MAX_PAYLOAD_BYTES = 1024 * 2**20  # what the payload may unpack to (a ZIP bomb is refused)
SUFFIX = ".condt.zip"  # the name `condt results export` suggests; any name works


class BundleError(ValueError):
    """A bundle that cannot be imported, and why. `status` is the HTTP status the API answers:
    400 a damaged or foreign file, 413 too large, 422 content this version cannot read."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write(payload: dict[str, Any], summary: dict[str, Any]) -> bytes:
    """The bundle file of `payload`, its manifest carrying `summary` beside the format fields."""
    body = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    manifest = {**summary, "format": FORMAT, "version": VERSION, "payload": PAYLOAD,
                "bytes": len(body), "sha256": sha256(body)}
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as archive:
        archive.writestr(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        archive.writestr(PAYLOAD, body)
    return out.getvalue()


def _archive(data: bytes) -> zipfile.ZipFile:
    if len(data) > MAX_FILE_BYTES:
        raise BundleError(f"the file is {len(data):,} bytes, more than the {MAX_FILE_BYTES:,} a bundle "
                          "may have", 413)
    try:
        return zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        pass
    if data.startswith(b"PK\x03\x04"):
        raise BundleError(f"the bundle is truncated or damaged: its {len(data):,} bytes end before "
                          "the archive's table of contents; copy the whole file again")
    raise BundleError("not a results bundle: the file is not a ZIP archive (`condt results export` "
                      "writes one)")


def _member(archive: zipfile.ZipFile, name: str, limit: int) -> bytes:
    try:
        info = archive.getinfo(name)
    except KeyError:
        raise BundleError(f"not a results bundle: the archive has no {name}") from None
    if info.file_size > limit:
        raise BundleError(f"{name} unpacks to {info.file_size:,} bytes, more than the {limit:,} a "
                          "bundle may hold", 413)
    try:
        return archive.read(info)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError) as exc:
        raise BundleError(f"the bundle is damaged: {name} fails its checksum (CRC-32) or does not "
                          f"unpack ({exc}); the file changed after it was exported: copy it again") from None


def _json(raw: bytes, name: str) -> Any:
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"the bundle is damaged: {name} is not valid JSON ({exc})") from None


def read_manifest(archive: zipfile.ZipFile) -> dict[str, Any]:
    """The manifest, its format and version checked."""
    manifest = _json(_member(archive, MANIFEST, 2**20), MANIFEST)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise BundleError(f"not a results bundle: its manifest's format is {found!r}, not {FORMAT!r}")
    version = manifest.get("version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        readable = ", ".join(str(v) for v in READABLE_VERSIONS)
        newer = isinstance(version, int) and version > max(READABLE_VERSIONS)
        raise BundleError(f"unknown bundle format version {version!r}: this version of ConDT Lab reads "
                          f"version {readable}" + ("; upgrade ConDT Lab to import it" if newer else ""), 422)
    return manifest


def read(data: bytes) -> tuple[dict[str, Any], dict[str, Any]]:
    """(manifest, payload) of a bundle file, every check of the module docstring passed."""
    with _archive(data) as archive:
        manifest = read_manifest(archive)
        body = _member(archive, PAYLOAD, MAX_PAYLOAD_BYTES)
    if len(body) != manifest.get("bytes") or sha256(body) != manifest.get("sha256"):
        raise BundleError(f"checksum mismatch: {PAYLOAD} has {len(body):,} bytes with sha256 "
                          f"{sha256(body)[:16]}..., the manifest says {manifest.get('bytes')} bytes with "
                          f"sha256 {str(manifest.get('sha256'))[:16]}...: the payload was changed after "
                          "export")
    payload = _json(body, PAYLOAD)
    if not isinstance(payload, dict):
        raise BundleError(f"not a results bundle: {PAYLOAD} holds a {type(payload).__name__}, not an object")
    return manifest, payload
