"""Results bundles: two finished sweeps of one instance (rows in its real SQLite database, each run
a real MLflow run in its SQLite store with curves, tags and a dataset input) are exported with
`condt results export`, imported into a fresh instance through `POST /api/bundles`, and every
table, run page and figure there equals the source's, apart from what names the instance. A
damaged, truncated, newer or unreadable bundle is refused, naming the fault, with the database
and MLflow as they were; imported sweeps are read-only; a bundle is removed whole."""

from __future__ import annotations

import io
import json
import sqlite3
import zipfile
from contextlib import closing, contextmanager
from pathlib import Path

import pytest
from service_testing import TINY, live_client
from sqlalchemy import inspect, text

from condt import mlflow_names as names
from condt.config import RunConfig, flatten

TOKEN = "bundle-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ZIP = {"Content-Type": "application/zip"}
COMMIT = "0123456789abcdef0123456789abcdef01234567"
RUNTIME = {"device": "cpu", "cpu": "Test CPU 9000", "cpu_isa": "avx2", "cpu_kernels": True}
# sweep name -> (fidelity, main steps, variants, seeds, the seeds that failed)
SWEEPS = {"short": ("paper", 60, ("dt", "condt"), (0, 1, 2), ()),
          "longer": ("reference", 90, ("dt", "condt"), (0, 1), (1,))}
INSTANCE_KEYS = {"id", "sweep_id", "mlflow_run_id", "mlflow_url", "checkpoint_files", "imported"}


# -- instances ------------------------------------------------------------------------------------
@contextmanager
def instance(base: Path, token: str = TOKEN, home: Path | None = None, mlflow_store: Path | None = None):
    """An instance: its own SQLite database and real app, in a fresh $CONDT_HOME under `base` (or
    `home`), given a copy of the already migrated MLflow store `mlflow_store` if one is named
    (a new SQLite store runs MLflow's migrations: seconds)."""
    home = home or base / "home"
    home.mkdir(parents=True, exist_ok=True)
    if mlflow_store is not None:
        with closing(sqlite3.connect(mlflow_store)) as src, \
                closing(sqlite3.connect(home / "mlflow.db")) as dst:
            src.backup(dst)
    env = {"CONDT_HOME": str(home), "MINARI_DATASETS_PATH": str(home / "datasets"),
           "CONDT_API_TOKEN": token}
    with live_client(base / "service.db", scheduler=False, **env) as client:
        client.home = home
        yield client


def cli(*argv: str) -> int:
    from lab.cli import main

    return main(["results", *argv])


def _config(variant: str, seed: int, fidelity: str, steps: int) -> dict:
    from condt.data.registry import DatasetFacts
    from condt.presets import resolve_config

    cfg = RunConfig(dataset="hopper-medium", variant=variant, seed=seed, fidelity=fidelity)
    cfg = cfg.with_overrides(flatten({**TINY, "train": {**TINY["train"], "steps": steps}}))
    return resolve_config(cfg, DatasetFacts("hopper-medium", 4000, 200, "generated:test-rollouts")
                          ).model_dump(mode="json")


def _mlflow_run(c, experiment: str, cfg: dict, value: float, failed: bool) -> str:
    """A trial's MLflow run as the trainer writes it: tags, curves at their steps, a dataset input."""
    from mlflow.entities import Dataset, DatasetInput, InputTag, Metric

    tags = {"variant": cfg["variant"], "dataset": cfg["dataset"], "seed": str(cfg["seed"]),
            "fidelity": cfg["fidelity"], "dataset_source": "generated:test-rollouts", "git_sha": COMMIT,
            **{f"runtime.{k}": str(v) for k, v in RUNTIME.items()}}
    run_id = c.create_run(experiment, tags=tags).info.run_id
    steps = RunConfig.model_validate(cfg).evaluation_steps()
    metrics = [Metric("eval/return_mean", value * (i + 1) / len(steps), 1000 + s, s)
               for i, s in enumerate(steps)]
    metrics += [Metric("loss/dt", 1.0 / (1 + s), 2000 + s, s) for s in range(0, 100, 10)]
    metrics += [Metric(names.PROBE_STATE_R2, 0.6 - s / 1000, 3000 + s, s) for s in (0, 20, 50, 80)]
    if cfg["variant"] == "condt":
        metrics += [Metric("similarity/positive", 0.5 + s / 200, 4000 + s, s) for s in range(0, 90, 30)]
        metrics += [Metric("similarity/negative", 0.1, 4000 + s, s) for s in range(0, 90, 30)]
        metrics.append(Metric("loss/contrastive", float("nan"), 5000, 10))  # not finite: None
    if not failed:
        metrics.append(Metric("time/total_seconds", 30.0 + value / 100, 6000, steps[-1]))
    c.log_batch(run_id, metrics=metrics)
    data = Dataset("hopper-medium", "a1b2c3d4e5", "local", json.dumps({"uri": "/data/hopper"}),
                   schema=json.dumps({"observations": [11]}), profile=json.dumps({"episodes": 20}))
    c.log_inputs(run_id, datasets=[DatasetInput(data, tags=[InputTag("mlflow.data.context", "training")])])
    c.set_terminated(run_id, "FAILED" if failed else "FINISHED")
    return run_id


def add_sweep(client, name: str, fidelity: str, steps: int, variants, seeds, failed=()) -> int:
    """A finished sweep of real rows, each run with its MLflow run."""
    from condt import tracking
    from service.models import Run, Sweep, utcnow

    mlflow = tracking.client()
    experiment = tracking.experiment_id(mlflow)
    with client.app.state.db.sessions() as session:
        sweep = Sweep(name=name, fidelity=fidelity, variants=list(variants), datasets=["hopper-medium"],
                      seeds=list(seeds), config={"train": {"steps": steps}})
        session.add(sweep)
        session.flush()
        for variant in variants:
            for seed in seeds:
                cfg = _config(variant, seed, fidelity, steps)
                value = 1000.0 + 300 * (variant == "condt") + 25 * seed + steps
                bad = seed in failed and variant == "condt"
                evals = len(RunConfig.model_validate(cfg).evaluation_steps())
                session.add(Run(
                    sweep_id=sweep.id, variant=variant, dataset="hopper-medium", seed=seed,
                    status="failed" if bad else "succeeded", config=cfg, resolved_config=cfg,
                    total_steps=steps + 20, step=40 if bad else steps + 20, attempts=1,
                    error="RuntimeError: loss is NaN" if bad else None,
                    checkpoint_dir=f"/nonexistent/{name}-{variant}-{seed}",
                    mlflow_run_id=_mlflow_run(mlflow, experiment, cfg, value, bad),
                    latest_metrics={"eval/return_mean": value, "loss/dt": 0.1},
                    eval_history=None if bad else [value * (i + 1) / evals for i in range(evals)],
                    dataset_source="generated:test-rollouts",
                    total_seconds=None if bad else 30.0 + value / 100,
                    embeddings={"x": [0.0, 1.0, 2.0], "y": [1.0, 0.0, 2.0], "buckets": [0, 1, 2],
                                "quality": 0.9} if variant == "condt" and not bad else None,
                    worker={"pid": 4242, "node": "labhost/0123456789ab", "runtime": RUNTIME},
                    started_at=utcnow(), finished_at=utcnow()))
        session.commit()
        return sweep.id


# -- what the pages read --------------------------------------------------------------------------
def views(client) -> dict:
    """Every results table view, figure and sweep / run payload, keyed by what shows it."""
    out: dict = {}
    first = client.get("/api/results/gym").json()
    budgets = ["auto"] + [b["key"] for b in first["budgets"]]
    assert len(budgets) == 3  # two main budgets among the runs
    for view in ("last", "best", "avg_last_3"):
        for score in ("return", "normalized"):
            for preset in ("auto", "paper", "reference"):
                for budget in budgets:
                    q = f"view={view}&score={score}&preset={preset}&budget={budget}"
                    out[f"gym?{q}"] = client.get(f"/api/results/gym?{q}").json()
    out["overhead"] = client.get("/api/results/overhead").json()
    out["csv"] = client.get("/api/results/gym?format=csv").text.split("# exported by")[0]
    for name in ("learning-curves", "probe-curves"):
        out[name] = client.get(f"/api/figures/{name}?table=gym").json()
    for name in ("similarity", "tsne"):
        out[name] = [{k: v for k, v in e.items() if k != "run_id"}
                     for e in client.get(f"/api/figures/{name}").json()]
    sweeps = client.get("/api/sweeps").json()
    for s in sweeps:
        detail = client.get(f"/api/sweeps/{s['id']}").json()
        out[f"sweep {s['name']}"] = _plain(detail) | {"runs": [_plain(r) for r in detail["runs"]]}
        for r in detail["runs"]:
            key = f"run {s['name']} {r['variant']} {r['seed']}"
            embeddings = client.get(f"/api/runs/{r['id']}/embeddings")
            out[key] = {"detail": _plain(client.get(f"/api/runs/{r['id']}").json()),
                        "metrics": client.get(f"/api/runs/{r['id']}/metrics").json(),
                        "embeddings": embeddings.json() if embeddings.status_code == 200 else None}
    return out


def _plain(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in INSTANCE_KEYS}


def _without_marker(value):
    """`value` without the cells' ``imported`` marker (and the CSV's column of it)."""
    if isinstance(value, dict):
        return {k: _without_marker(v) for k, v in value.items() if k != "imported"}
    if isinstance(value, list):
        return [_without_marker(v) for v in value]
    if isinstance(value, str) and value.startswith("dataset,"):
        return "\n".join(line.rsplit(",", 1)[0] for line in value.splitlines())
    return value


def snapshot(client) -> dict:
    """Every row of every table of the instance's database, and its MLflow store's runs."""
    with client.app.state.db.engine.connect() as conn:
        rows = {t: sorted((tuple(r) for r in conn.execute(text(f'SELECT * FROM "{t}"'))), key=repr)
                for t in inspect(conn).get_table_names()}
    store = client.home / "mlflow.db"
    if store.exists():
        with closing(sqlite3.connect(store)) as db:
            rows["mlflow"] = db.execute("SELECT run_uuid, status, lifecycle_stage FROM runs "
                                        "ORDER BY run_uuid").fetchall()
            rows["mlflow metrics"] = db.execute("SELECT COUNT(*) FROM metrics").fetchall()
    return rows


# -- fixtures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def source(tmp_path_factory, condt_home):
    """The exporting instance's bundle file, what its pages showed, and its instance id. Its
    $CONDT_HOME is the test run's shared one (whose MLflow store other modules may have made)."""
    from condt import tracking

    base = tmp_path_factory.mktemp("bundle-source")
    with instance(base, home=condt_home) as client:
        ids = [add_sweep(client, name, *spec) for name, spec in SWEEPS.items()]
        bundle = base / "out" / "two-sweeps.condt.zip"
        assert cli("export", "--sweep", str(ids[0]), "--sweep", str(ids[1]), "-o", str(bundle),
                   "--name", "two sweeps") == 0
        assert tracking.tracking_uri() == f"sqlite:///{condt_home / 'mlflow.db'}"
        yield {"file": bundle, "data": bundle.read_bytes(), "views": views(client),
               "instance": client.app.state.db.instance_id, "sweeps": ids,
               "mlflow_store": condt_home / "mlflow.db"}


@pytest.fixture(scope="module")
def target(source, tmp_path_factory):
    """An instance that only ever refuses bundles: one local finished sweep, nothing imported."""
    with instance(tmp_path_factory.mktemp("bundle-target"), mlflow_store=source["mlflow_store"]) as client:
        add_sweep(client, "local", "paper", 60, ("dt",), (5,))
        yield client


def upload(client, data: bytes, headers=AUTH):
    return client.post("/api/bundles", content=data, headers=headers | ZIP)


# -- (a) the round trip -----------------------------------------------------------------------------
def test_a_runs_machine_names_its_cpu_generation_where_the_run_recorded_one():
    from service.bundles import export

    worker = {"node": "labhost/abc123", "runtime": {**RUNTIME, "cpu": "AMD EPYC"}}
    assert export.machine(worker, {})["cpu"] == "AMD EPYC"
    tags = {names.runtime_tag("cpu_generation"): "family 26 model 2"}
    m = export.machine(worker, tags)
    assert m == {"host": "labhost", "cpu": "AMD EPYC family 26 model 2", "cpu_isa": "avx2", "device": "cpu"}
    assert export.describe_machine(m) == "labhost: AMD EPYC family 26 model 2 (avx2), cpu"


def test_a_bundle_holds_the_runs_commits_machines_and_curves_but_no_checkpoints(source):
    with zipfile.ZipFile(io.BytesIO(source["data"])) as archive:
        assert sorted(archive.namelist()) == ["manifest.json", "payload.json"]
        manifest = json.loads(archive.read("manifest.json"))
        payload = json.loads(archive.read("payload.json"))
    assert manifest["format"] == "condt-results-bundle" and manifest["version"] == 1
    assert manifest["commits"] == [COMMIT]  # the runs' own git_sha tags, not the exporter's commit
    assert payload["source"]["exporter_commit"] != COMMIT
    assert manifest["machines"] == ["labhost: Test CPU 9000 (avx2), cpu"]
    assert manifest["budgets"] == ["paper/60/0/2", "paper/60/20/2", "reference/90/0/2", "reference/90/20/2"]
    assert manifest["runs"] == 10 and [s["name"] for s in manifest["sweeps"]] == ["short", "longer"]
    run = payload["sweeps"][0]["runs"][1]
    assert run["mlflow"]["datasets"][0]["digest"] == "a1b2c3d4e5"
    assert run["mlflow"]["metrics"][names.PROBE_STATE_R2][0][:2] == [0, 0.6]
    assert "checkpoint_dir" not in run and "checkpoint.pt" not in json.dumps(payload)


def test_a_round_trip_gives_the_same_tables_run_pages_and_figures(source, tmp_path):
    with instance(tmp_path) as dest:
        assert upload(dest, source["data"], headers={}).status_code == 401  # the write endpoints' token
        created = upload(dest, source["data"])
        assert created.status_code == 201, created.text
        bundle = created.json()
        assert bundle["name"] == "two sweeps" and bundle["runs"] == 10 and bundle["commits"] == [COMMIT]
        assert dest.get("/api/bundles").json() == [bundle]
        got = views(dest)
        want = source["views"]
        _check_substantial(want)
        assert got.keys() == want.keys()
        for key in want:
            assert _without_marker(got[key]) == _without_marker(want[key]), key
        cell = next(r for r in got["gym?view=last&score=return&preset=auto&budget=auto"]["rows"]
                    if r["variant"] == "dt" and r["n"])
        assert cell["imported"] == {"n": cell["n"], "of": cell["n"], "bundles": ["two sweeps"]}
        assert all(e["imported"]["bundle"] == "two sweeps" for name in ("similarity", "tsne")
                   for e in dest.get(f"/api/figures/{name}").json())
        _check_marked(dest, bundle, source["instance"])


def _check_substantial(views: dict) -> None:
    """What the round trip compares has the things a bundle must carry."""
    rows = views["gym?view=last&score=return&preset=paper&budget=paper/60/2"]["rows"]
    assert {r["variant"]: r["n"] for r in rows if r["dataset"] == "hopper-medium" and r["n"]} == {
        "dt": 3, "condt": 3}
    assert all(r["state_information"] for r in rows if r["n"])  # probe/state_r2 histories
    assert views["overhead"]["rows"] and any(r["n"] for r in views["overhead"]["rows"])
    assert len(views["similarity"]) == 4 and len(views["tsne"]) == 4  # the succeeded ConDT runs
    assert views["probe-curves"] and views["learning-curves"]
    failed = views["run longer condt 1"]
    assert failed["detail"]["status"] == "failed" and failed["embeddings"] is None
    metrics = views["run short condt 0"]["metrics"]
    assert metrics["loss/contrastive"] == [{"step": 10, "value": None}]  # NaN, as MLflow gave it
    assert len(metrics["loss/dt"]) == 10 and views["run short condt 0"]["embeddings"]["x"]
    assert views["run short dt 0"]["detail"]["worker"]["runtime"] == RUNTIME


def _check_marked(dest, bundle: dict, source_instance: str) -> None:
    """Every payload and page that shows an imported sweep or run says so, and from where."""
    for sweep in dest.get("/api/sweeps").json():
        assert sweep["imported"]["bundle"] == "two sweeps" and sweep["imported"]["commits"] == [COMMIT]
        detail = dest.get(f"/api/sweeps/{sweep['id']}").json()
        for run in detail["runs"]:
            origin = dest.get(f"/api/runs/{run['id']}").json()["imported"]
            assert origin == run["imported"]
            assert (origin["bundle_id"], origin["commit"], origin["source_instance"]) == (
                bundle["id"], COMMIT, source_instance)
            assert origin["machine_text"] == "labhost: Test CPU 9000 (avx2), cpu"
            assert origin["exported_at"] == bundle["exported_at"] and origin["dataset_digest"] == "a1b2c3d4e5"
        page = dest.get(f"/sweeps/{sweep['id']}").text
        assert 'id="imported-from"' in page and "two sweeps" in page and COMMIT[:10] in page
    run_page = dest.get(f"/runs/{detail['runs'][0]['id']}").text
    assert 'id="run-imported"' in run_page and "labhost: Test CPU 9000" in run_page
    assert 'class="imported-tag"' in dest.get("/results/gym").text
    assert "imported" in dest.get("/").text and "two sweeps" in dest.get("/").text


# -- (b) bad bundles ------------------------------------------------------------------------------
def _rezip(data: bytes, manifest=None, payload=None) -> bytes:
    """The bundle with its manifest and/or payload replaced (a consistent ZIP of them)."""
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        members = {n: archive.read(n) for n in archive.namelist()}
    if manifest is not None:
        members["manifest.json"] = json.dumps(manifest(json.loads(members["manifest.json"]))).encode()
    if payload is not None:
        members["payload.json"] = payload(members["payload.json"])
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, body in members.items():
            archive.writestr(name, body)
    return out.getvalue()


def _one_byte_changed(data: bytes) -> bytes:
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        info = archive.getinfo("payload.json")
    at = info.header_offset + 30 + len(info.filename) + info.compress_size // 2  # inside its data
    return data[:at] + bytes([data[at] ^ 0x01]) + data[at + 1:]


def _unreadable_config(body: bytes) -> bytes:
    payload = json.loads(body)
    payload["sweeps"][1]["runs"][0]["resolved_config"]["train"]["warp_drive"] = True
    return json.dumps(payload).encode()


def _with_checksum(payload_change):
    """A payload change with the manifest's checksum made to fit: only the content is at fault."""
    def build(data: bytes) -> bytes:
        import hashlib

        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            body = payload_change(archive.read("payload.json"))
        fit = {"bytes": len(body), "sha256": hashlib.sha256(body).hexdigest()}
        return _rezip(data, manifest=lambda m: {**m, **fit}, payload=lambda _: body)
    return build


BAD = {
    "one byte changed": (_one_byte_changed, 400, "damaged: payload.json fails its checksum"),
    "payload edited": (lambda d: _rezip(d, payload=lambda b: b.replace(b'"seed":0', b'"seed":7', 1)),
                       400, "checksum mismatch"),
    "unknown version": (lambda d: _rezip(d, manifest=lambda m: {**m, "version": 99}), 422,
                        "unknown bundle format version 99"),
    "truncated": (lambda d: d[: len(d) // 2], 400, "truncated"),
    "config it cannot read": (_with_checksum(_unreadable_config), 422,
                              "run 7 of sweep 2 has a config this version cannot read: train.warp_drive"),
    "not a bundle": (lambda d: b"hello, world\n", 400, "not a ZIP archive"),
}


@pytest.mark.parametrize("fault", list(BAD))
def test_a_bad_bundle_is_refused_naming_the_fault_and_changes_nothing(source, target, fault, tmp_path,
                                                                      capsys):
    make, status, message = BAD[fault]
    data = make(source["data"])
    before = snapshot(target)
    answer = upload(target, data)
    assert answer.status_code == status, answer.text
    assert message in answer.json()["detail"] and "nothing was imported" in answer.json()["detail"]
    path = tmp_path / "bad.condt.zip"
    path.write_bytes(data)
    capsys.readouterr()
    assert cli("import", str(path)) == 2
    err = capsys.readouterr().err
    assert message in err and "nothing was changed" in err
    assert snapshot(target) == before


def test_exporting_a_sweep_that_is_missing_or_not_finished_is_refused(target, tmp_path, capsys):
    from service.models import Run

    out = tmp_path / "x.condt.zip"
    assert cli("export", "--sweep", "999", "-o", str(out)) == 2
    assert "sweep 999 does not exist" in capsys.readouterr().err
    with target.app.state.db.sessions() as session:
        run = session.query(Run).first()
        run.status = "running"
        session.commit()
        try:
            assert cli("export", "--sweep", str(run.sweep_id), "-o", str(out)) == 2
            assert "only a finished sweep can be exported" in capsys.readouterr().err
        finally:
            run.status = "succeeded"
            session.commit()
    assert not out.exists()


# -- (c) read-only ----------------------------------------------------------------------------------
def test_imported_sweeps_are_read_only_and_the_scheduler_leaves_them_alone(source, tmp_path, capsys):
    import threading

    from service.mlflow_parent import SweepParents
    from service.scheduler.searches import SearchDriver

    with instance(tmp_path, mlflow_store=source["mlflow_store"]) as dest:
        bundle = upload(dest, source["data"]).json()
        failed = next(r for s in bundle["sweeps"] for r in dest.get(f"/api/sweeps/{s['id']}").json()["runs"]
                      if r["status"] == "failed")
        before = snapshot(dest)
        for sweep in bundle["sweeps"]:
            answer = dest.post(f"/api/sweeps/{sweep['id']}/cancel", headers=AUTH)
            assert answer.status_code == 409 and "read-only" in answer.json()["detail"]
        answer = dest.post(f"/api/runs/{failed['id']}/retry", headers=AUTH)
        assert answer.status_code == 409 and "imported from bundle 'two sweeps'" in answer.json()["detail"]
        assert dest.get(f"/api/runs/{failed['id']}/files/checkpoint.pt").status_code == 404
        again = upload(dest, source["data"])
        assert again.status_code == 409 and "remove that bundle first" in again.json()["detail"]
        assert cli("import", str(source["file"])) == 2 and "here already" in capsys.readouterr().err
        page = dest.get(f"/sweeps/{failed['sweep_id']}").text
        assert 'id="cancel-sweep"' not in page and f'id="retry-{failed["id"]}"' not in page
        assert f'id="retry-{failed["id"]}"' not in dest.get(f"/runs/{failed['id']}").text
        db = dest.app.state.db  # the scheduler's per-tick work: no parent run, no search step
        parents = SweepParents(db)
        parents.tick()
        driver = SearchDriver(db, lambda _: None, threading.Event())
        driver.advance_all()
        assert not {s["id"] for s in bundle["sweeps"]} & (parents.done | set(parents.parents)
                                                           | driver._searches_done)
        assert snapshot(dest) == before


# -- (d) remove -------------------------------------------------------------------------------------
def test_removing_a_bundle_deletes_its_sweeps_runs_and_histories(source, tmp_path, capsys):
    with instance(tmp_path) as dest:
        empty = snapshot(dest)
        bundle = upload(dest, source["data"]).json()
        assert dest.delete(f"/api/bundles/{bundle['id']}").status_code == 401
        removed = dest.delete(f"/api/bundles/{bundle['id']}", headers=AUTH)
        assert removed.status_code == 200 and removed.json()["id"] == bundle["id"]
        assert dest.get("/api/bundles").json() == [] and dest.get("/api/sweeps").json() == []
        assert dest.delete(f"/api/bundles/{bundle['id']}", headers=AUTH).status_code == 404
        after = snapshot(dest)
        assert {t: v for t, v in after.items() if t != "meta"} == {
            t: v for t, v in empty.items() if t != "meta"}
        assert cli("import", str(source["file"])) == 0  # the same bundle again, from the command line
        (again,) = dest.get("/api/bundles").json()
        assert all(r["n"] == 0 or r["imported"] for r in dest.get("/api/results/gym").json()["rows"])
        capsys.readouterr()
        assert cli("remove", str(again["id"])) == 0 and "removed bundle" in capsys.readouterr().out
        assert cli("remove", str(again["id"])) == 2 and "does not exist" in capsys.readouterr().err
        assert dest.get("/api/sweeps").json() == []


def test_a_cell_that_averages_local_and_imported_runs_says_so(source, tmp_path):
    with instance(tmp_path, mlflow_store=source["mlflow_store"]) as dest:
        add_sweep(dest, "local", "paper", 60, ("dt",), (5,))  # the short sweep's budget
        upload(dest, source["data"])
        rows = dest.get("/api/results/gym?budget=paper/60/2").json()["rows"]
        dt = next(r for r in rows if r["variant"] == "dt" and r["dataset"] == "hopper-medium")
        assert dt["n"] == 4 and dt["imported"] == {"n": 3, "of": 4, "bundles": ["two sweeps"]}
        longer = dest.get("/api/results/gym?budget=reference/90/2").json()["rows"]
        assert next(r for r in longer if r["variant"] == "dt" and r["n"])["imported"]["of"] == 2
        csv_text = dest.get("/api/results/gym?format=csv&budget=paper/60/2").text
        assert "3 of 4 from two sweeps" in csv_text
        assert "3 of 4 imported" in dest.get("/results/gym?budget=paper/60/2").text


# -- (e) the project's published bundles ------------------------------------------------------------
def test_the_demo_imports_each_published_bundle_once_and_reports_one_it_cannot(source, tmp_path):
    from service.bundles.commands import import_published

    folder = tmp_path / "published"
    folder.mkdir()
    (folder / "a-good.condt.zip").write_bytes(source["data"])
    (folder / "b-truncated.condt.zip").write_bytes(source["data"][: len(source["data"]) // 2])
    said: list[str] = []
    with instance(tmp_path, mlflow_store=source["mlflow_store"]) as dest:
        assert import_published(folder, say=said.append) == ["two sweeps"]
        assert said[0].startswith("imported a-good.condt.zip: 2 sweep(s)")
        assert said[1].startswith("b-truncated.condt.zip: not imported:") and len(said) == 2
        assert len(dest.get("/api/bundles").json()) == 1
        said.clear()
        assert import_published(folder, say=said.append) == []  # a second demo: nothing twice
        assert said == [said[0]] and "not imported" in said[0]
        assert len(dest.get("/api/bundles").json()) == 1


def test_every_bundle_the_project_publishes_is_readable_by_this_version():
    from lab.demo import PUBLISHED
    from service.bundles import format
    from service.bundles.content import Payload

    files = sorted(PUBLISHED.glob("*.condt.zip"))
    assert files, f"{PUBLISHED} holds no bundle: `make demo` would open on empty tables"
    for path in files:
        manifest, raw = format.read(path.read_bytes())
        payload = Payload.read(raw)
        assert payload.sweeps and all(s.runs for s in payload.sweeps), path.name
