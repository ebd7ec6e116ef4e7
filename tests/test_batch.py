"""``meshparam batch`` (meshparam.batch): inputs, job options, the summary, and the Dask engine.

One LocalCluster of 2 worker processes serves the module (started once); the ``--scheduler`` test
starts a scheduler and workers as separate ``dask`` processes.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path, PurePosixPath

import numpy as np
import pytest

pytest.importorskip("distributed")
pd = pytest.importorskip("pandas")

from conftest import MESHES, icosphere, needs_meshes  # noqa: E402

from meshparam import batch  # noqa: E402
from meshparam.batch import child  # noqa: E402
from meshparam.cli import main  # noqa: E402
from meshparam.surface.io import read_surface, write_surface  # noqa: E402

SMALL = ["knight_1k.off", "bumpy_sphere_2k.off"]


@pytest.fixture(scope="module")
def client():
    with batch._client(None, None, 2) as (c, _):
        yield c


@pytest.fixture()
def tree(tmp_path):
    """IN/ with two dev surfaces (one in a subfolder), an icosphere and a bad mesh (two components)."""
    root = tmp_path / "IN"
    (root / "sub").mkdir(parents=True)
    for name, where in zip(SMALL, (root, root / "sub")):
        src = MESHES / name
        if not src.is_file():
            pytest.skip(f"shared mesh {name} not available")
        (where / name).write_bytes(src.read_bytes())
    V, F = icosphere(2)
    write_surface(root / "ico.obj", V, F)
    write_surface(root / "sub" / "two.off", np.vstack([V, V + 3.0]), np.vstack([F, F + len(V)]))
    return root


def _sphere_ok(path: Path) -> bool:
    U, _ = read_surface(path)
    return bool(np.abs(np.linalg.norm(U, axis=1) - 1.0).max() < 1e-9)


# --------------------------------------------------------------------------------------------------
# inputs and options (no cluster)
# --------------------------------------------------------------------------------------------------
def test_collect_inputs_folders_globs_manifests(tree, tmp_path):
    exts = batch.JOBS["sphere"]
    found = batch.collect_inputs([tree], exts)
    assert [str(r) for _, r in found] == ["ico.obj", "knight_1k.off", "sub/bumpy_sphere_2k.off", "sub/two.off"]
    # a glob keeps the path below its fixed part; a file already named is not taken twice
    found = batch.collect_inputs([tree / "ico.obj", str(tree / "**" / "*.off")], exts)
    assert [str(r) for _, r in found] == ["ico.obj", "knight_1k.off", "sub/bumpy_sphere_2k.off", "sub/two.off"]
    # manifests: paths relative to the manifest; a CSV's path column; '..' entries keep only their name
    (tmp_path / "list.txt").write_text("# meshes\nIN/sub/two.off\n\nIN/ico.obj\n")
    assert [str(r) for _, r in batch.collect_inputs([tmp_path / "list.txt"], exts)] == ["IN/sub/two.off", "IN/ico.obj"]
    (tree / "sub" / "m.csv").write_text("id,path\n1,../knight_1k.off\n")
    found = batch.collect_inputs([tree / "sub" / "m.csv"], exts)
    assert found[0][1] == PurePosixPath("knight_1k.off") and found[0][0].resolve() == (tree / "knight_1k.off")
    # OUTDIR inside an input folder is not searched
    (tree / "out").mkdir()
    write_surface(tree / "out" / "old.obj", *icosphere(1))
    assert "out/old.obj" not in [str(r) for _, r in batch.collect_inputs([tree], exts, skip=tree / "out")]


@pytest.mark.parametrize("inputs, message", [
    (["missing.obj"], "no such file"),
    (["*.nothing"], "the pattern matches no"),
    (["empty"], "a folder with no"),
    (["bad.csv"], "no 'path' column"),
    (["list.txt"], "line 1"),
    (["x.png"], "extension '.png'"),
])
def test_collect_inputs_errors(tmp_path, monkeypatch, inputs, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad.csv").write_text("file\na.obj\n")
    (tmp_path / "list.txt").write_text("gone.obj\n")
    (tmp_path / "x.png").write_bytes(b"\x89PNG")
    with pytest.raises(batch.BatchUsageError, match=message):
        batch.collect_inputs(inputs, batch.JOBS["sphere"])


def test_outputs_that_collide_are_refused(tmp_path):
    write_surface(tmp_path / "a.obj", *icosphere(1))
    write_surface(tmp_path / "a.off", *icosphere(1))
    with pytest.raises(batch.BatchUsageError, match="would both write"):
        batch._plan(batch.make_job("ball"), [tmp_path], tmp_path / "out", timeout=None, memory_limit=None)


def test_jobs_and_options():
    assert batch.make_job("sphere", ["--method", "equiareal"]).signature() == "sphere --method equiareal"
    assert batch.make_job("repair_then_sphere_map").name == "run"
    with pytest.raises(batch.BatchUsageError, match="not one of"):
        batch.make_job("spherify")
    with pytest.raises(batch.BatchUsageError, match="invalid choice"):
        batch.make_job("sphere", ["--method", "wrong"])
    for flag in (["--report", "r.json"], ["--histogram", "h.png"]):
        job = "sphere" if flag[0] == "--report" else "ball"
        with pytest.raises(batch.BatchUsageError, match="names a file"):
            batch.make_job(job, flag)
    assert batch.option_flags({"method": "equiareal", "best_angles": True, "balance": False}) == [
        "--method", "equiareal", "--best-angles", "--no-balance"]
    assert batch.parse_size("2GB") == 2 * 10**9 and batch.parse_size("1.5GiB") == 3 * 2**29
    assert batch.parse_size(1000) == 1000
    with pytest.raises(batch.BatchUsageError, match="not a size"):
        batch.parse_size("lots")


def test_targets_mirror_the_tree_and_stay_inside():
    rel = PurePosixPath("sub/a.stl")
    assert batch.make_job("sphere").targets(rel) == (PurePosixPath("sub/a.ply"), PurePosixPath("sub/a.json"))
    assert batch.make_job("ball").targets(rel) == (PurePosixPath("sub/a.vtu"), PurePosixPath("sub/a.json"))
    assert batch.make_job("partition").targets(rel) == (PurePosixPath("sub/a"), PurePosixPath("sub/a/report.json"))
    assert batch.make_job("repair_then_sphere_map").targets(rel)[1] == PurePosixPath("sub/a/pipeline_report.json")
    assert batch.inputs._safe_relative("../x.obj") is None and batch.inputs._safe_relative("/etc/x.obj") is None


def test_cleanup_removes_only_its_own_temporary_files(tmp_path):
    mine = tmp_path / ".a.0123456789ab.tmp.obj"
    other = tmp_path / ".a.b.0123456789ab.tmp.obj"  # the mesh a.b.obj's, still being written
    for p in (mine, other, tmp_path / "a.obj.keep"):
        p.write_text("x")
    batch.child._clean_partial([(tmp_path / "a.obj", False)])
    assert not mine.exists() and other.exists() and (tmp_path / "a.obj.keep").exists()


def test_ball_solid_beside_the_map_counts_as_an_output(tmp_path):
    write_surface(tmp_path / "a.obj", *icosphere(1))
    write_surface(tmp_path / "a_solid.obj", *icosphere(1))
    with pytest.raises(batch.BatchUsageError, match="would both write"):
        batch._plan(batch.make_job("ball"), [tmp_path], tmp_path / "out", timeout=None, memory_limit=None)


def test_manifest_with_bom_and_empty_rows(tmp_path):
    write_surface(tmp_path / "a.obj", *icosphere(1))
    (tmp_path / "m.csv").write_bytes("\ufeffpath,note\na.obj,x\n,empty\n".encode("utf-8"))
    found = batch.collect_inputs([tmp_path / "m.csv"], batch.JOBS["sphere"])
    assert [str(r) for _, r in found] == ["a.obj"]


def test_pipeline_signature_follows_its_content(tmp_path):
    from meshparam.filters.pipeline import shipped_pipelines

    p = tmp_path / "p.json"
    p.write_bytes(shipped_pipelines()["repair_then_sphere_map"].read_bytes())
    first = batch.make_job(str(p)).signature()
    p.write_text(p.read_text().replace('"max_iterations": 5', '"max_iterations": 6'))
    assert batch.make_job(str(p)).signature() != first


def test_cancel_file_stops_a_running_mesh(tmp_path):
    cancel = tmp_path / "cancel"
    code = [None]

    def later():
        time.sleep(0.5)
        cancel.touch()

    import threading

    threading.Thread(target=later).start()
    t = time.perf_counter()
    code, status, _, wall, _ = batch.child._launch(["demo", "--out", str(tmp_path / "demo")], timeout=60,
                                             memory_limit=None, running=None, cancel=cancel)
    assert status == "interrupted" and code is None and wall < 5 and time.perf_counter() - t < 5


def test_exit_code_of_statuses():
    df = lambda *s: pd.DataFrame({"status": list(s)})  # noqa: E731
    assert batch.exit_code(df("ok", "ok")) == 0
    assert batch.exit_code(df("ok", "rejected")) == 3
    assert batch.exit_code(df("ok", "timeout", "worker_died")) == 3
    assert batch.exit_code(df("rejected", "bug")) == 1
    assert batch.exit_code(df("ok", "backend_unavailable")) == 4


def test_cli_usage_errors(tree, tmp_path, capsys):
    assert main(["batch", "sphere", str(tree), "--out", str(tmp_path / "o"), "--method", "wrong"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert main(["batch", "sphere", str(tree), "--out", str(tmp_path / "o"), "--report", "x.json"]) == 2
    assert "names a file" in capsys.readouterr().err
    o = str(tmp_path / "o")
    for bad, why in ((["--workers", "0"], "at least 1"), (["--timeout", "-1"], "must be positive"),
                     (["--memory-limit", "lots"], "not a size"), (["--scheduler"], "expected one argument")):
        assert main(["batch", "sphere", str(tree), "--out", o, *bad]) == 2
        assert why in capsys.readouterr().err
    for bad in (["--memory-limit", "inf"], ["--memory-limit", "1e400"], ["--scheduler", "foo://x"]):
        assert main(["batch", "sphere", str(tree), "--out", o, *bad]) == 2, bad
        assert "error:" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["batch", "sphere", str(tree), "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["batch", "sphere", str(tree), "--out", str(tmp_path / "file" / "sub")]) == 2
    assert "cannot be" in capsys.readouterr().err
    assert main(["batch", "sphere", "--out", o]) == 2
    assert main(["sphere", "a.obj", "b.obj", "--out", "x"]) == 2  # unknown options stay errors elsewhere
    assert "unrecognized arguments" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_handshake_assertion_of_distributed_is_an_unreachable_scheduler(tree, tmp_path, monkeypatch, capsys):
    """The CI run of 44b1964 met this once: Client() against a closed port raised a bare AssertionError (exit 1)."""
    import distributed

    def broken(*args, **kwargs):
        raise AssertionError()

    monkeypatch.setattr(distributed, "Client", broken)
    code = main(["batch", "sphere", str(tree / "ico.obj"), "--out", str(tmp_path / "o"),
                 "--scheduler", "tcp://127.0.0.1:9"])
    assert code == 4 and "cannot reach" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_unreachable_scheduler_exit_4(tree, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(batch, "SCHEDULER_TIMEOUT", "1s")
    code = main(["batch", "sphere", str(tree / "ico.obj"), "--out", str(tmp_path / "o"),
                 "--scheduler", "tcp://127.0.0.1:9"])
    assert code == 4 and "cannot reach" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing ran: no empty OUTDIR left


# --------------------------------------------------------------------------------------------------
# on the cluster
# --------------------------------------------------------------------------------------------------
@needs_meshes
def test_batch_maps_records_and_resumes(tree, tmp_path, client):
    out = tmp_path / "OUT"
    df = batch.run("sphere", [tree], out, client=client)
    rows = df.set_index("relative")
    assert list(df["relative"]) == ["ico.obj", "knight_1k.off", "sub/bumpy_sphere_2k.off", "sub/two.off"]
    assert (rows.loc[["ico.obj", "knight_1k.off", "sub/bumpy_sphere_2k.off"], "status"] == "ok").all()
    bad = rows.loc["sub/two.off"]
    assert bad["status"] == "rejected" and bad["exit_code"] == 3 and "component" in bad["error"]
    assert batch.exit_code(df) == 3
    for rel in ("ico.obj", "knight_1k.off", "sub/bumpy_sphere_2k.off"):
        assert _sphere_ok(out / rel)
        report = json.loads((out / rel).with_suffix(".json").read_text())
        assert rows.loc[rel, "n_faces"] == report["n_faces"]
        assert rows.loc[rel, "angle_distortion_mean_deg"] == pytest.approx(report["metrics"]["angle_distortion_mean_deg"])
        assert rows.loc[rel, "peak_mb"] > 10 and rows.loc[rel, "seconds"] > 0
    assert not (out / "sub" / "two.off").exists() and not list(out.rglob(".*.tmp*"))
    assert rows.loc["ico.obj", "sha256"] == batch.file_sha256(tree / "ico.obj")
    # the summary on disk: the same rows in both files
    csv = pd.read_csv(out / "summary.csv")
    pq = pd.read_parquet(out / "summary.parquet")
    assert list(csv["relative"]) == list(pq["relative"]) == list(df["relative"])
    assert list(pq["status"]) == list(df["status"])

    # --resume: nothing finished runs again; the rejected mesh is tried again
    mtime = (out / "ico.obj").stat().st_mtime_ns
    again = batch.run("sphere", [tree], out, client=client, resume=True)
    assert list(again["resumed"]) == [True, True, True, False]
    assert (out / "ico.obj").stat().st_mtime_ns == mtime
    assert list(again["status"]) == list(df["status"])
    # a changed input is run again, the others not; other options run everything
    write_surface(tree / "ico.obj", *icosphere(1))
    third = batch.run("sphere", [tree], out, client=client, resume=True)
    assert list(third["resumed"]) == [False, True, True, False]
    assert third.set_index("relative").loc["ico.obj", "n_faces"] == len(icosphere(1)[1])
    fourth = batch.run("sphere", [tree], out, client=client, resume=True, method="equiareal")
    assert not fourth["resumed"].any()


def test_summary_schema(tree, tmp_path, client):
    out = tmp_path / "OUT"
    df = batch.run("sphere", [tree / "ico.obj", tree / "sub" / "two.off"], out, client=client)
    assert list(df.columns[: len(batch.CORE_COLUMNS)]) == list(batch.CORE_COLUMNS)
    for col, dtype in batch.CORE_COLUMNS.items():
        assert str(df[col].dtype) == dtype, col
    pq = pd.read_parquet(out / "summary.parquet")
    assert list(pq.columns) == list(df.columns)
    for col, dtype in batch.CORE_COLUMNS.items():
        assert str(pq[col].dtype) == dtype, col
    assert pq["area_ratio_sd"].dtype == np.float64 and np.isnan(pq.loc[1, "area_ratio_sd"])


def test_pipeline_job(tree, tmp_path, client):
    out = tmp_path / "OUT"
    df = batch.run("repair_then_sphere_map", [tree / "ico.obj"], out, client=client)
    row = df.iloc[0]
    assert row["status"] == "ok" and row["output"] == str(out / "ico")
    report = json.loads((out / "ico" / "pipeline_report.json").read_text())
    assert row["n_faces"] == report["steps"][0]["mesh"]["faces"] == len(icosphere(2)[1])
    metrics = [s["outputs"]["metrics"] for s in report["steps"] if "metrics" in (s.get("outputs") or {})][-1]
    assert row["angle_distortion_mean_deg"] == pytest.approx(metrics["angle_distortion_mean_deg"])


def test_timeout_is_retried_once_and_leaves_nothing(tree, tmp_path, client):
    out = tmp_path / "OUT"
    df = batch.run("sphere", [tree / "sub"], out, client=client, timeout=0.3)
    assert (df["status"] == "timeout").all() and (df["attempts"] == 2).all()
    assert df["error"].str.contains("--timeout 0.3").all()
    assert sorted(p.name for p in out.iterdir()) == ["summary.csv", "summary.parquet"]
    assert batch.exit_code(df) == 3


def test_memory_limit_kills_the_mesh(tree, tmp_path, client):
    df = batch.run("sphere", [tree / "ico.obj"], tmp_path / "OUT", client=client, memory_limit="40MB")
    row = df.iloc[0]
    assert row["status"] == "memory_limit" and row["attempts"] == 1 and row["peak_mb"] > 40
    assert not (tmp_path / "OUT" / "ico.obj").exists()


@needs_meshes
def test_killed_worker_is_retried(tmp_path, client):
    src = MESHES / "spot.obj"
    out = tmp_path / "OUT"
    killed = {}

    def kill_when_running():
        running = out / batch.RUNNING_DIR
        deadline = time.time() + 60
        while time.time() < deadline:
            for f in running.glob("*.json") if running.is_dir() else []:
                try:
                    pids = json.loads(f.read_text())
                except ValueError:
                    continue
                killed.update(pids)
                # the mesh's TMPDIR, which the killed worker cannot remove
                prefix = f"{child.TMP_PREFIX}{pids['worker_pid']}-"
                killed["tmpdirs"] = [p for p in os.listdir(tempfile.gettempdir()) if p.startswith(prefix)]
                os.kill(pids["worker_pid"], signal.SIGKILL)
                return
            time.sleep(0.02)

    import threading

    killer = threading.Thread(target=kill_when_running)
    killer.start()
    df = batch.run("sphere", [src], out, client=client, method="equiareal")
    killer.join()
    assert killed, "the mesh never started"
    row = df.iloc[0]
    assert row["status"] == "ok" and _sphere_ok(out / "spot.obj")
    assert row["worker"] != f"{os.uname().nodename}:{killed['worker_pid']}"
    # the killed worker's child died with it (a zombie where nothing reaps it counts as dead)
    psutil = pytest.importorskip("psutil")

    def alive(pid):
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline = time.time() + 5
    while alive(killed["child_pid"]) and time.time() < deadline:
        time.sleep(0.05)
    assert not alive(killed["child_pid"])
    # the killed worker could not remove its mesh's TMPDIR; the retry on this machine did
    assert len(killed["tmpdirs"]) == 1
    assert not (Path(tempfile.gettempdir()) / killed["tmpdirs"][0]).exists()


def test_orphaned_tmpdirs_of_dead_workers_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    names = {"dead": f"{child.TMP_PREFIX}{dead.pid}-3-abc", "alive": f"{child.TMP_PREFIX}{os.getppid()}-0-abc",
             "own": f"{child.TMP_PREFIX}{os.getpid()}-1-abc", "old_format": f"{child.TMP_PREFIX}0-03msd89r",
             "other": "meshparam-other-12-3-x"}
    for name in names.values():
        (tmp_path / name).mkdir()
        (tmp_path / name / "left.txt").write_text("x")
    (tmp_path / f"{child.TMP_PREFIX}{dead.pid}-4-file").write_text("not a folder")
    removed = child.remove_orphaned_tmpdirs(str(tmp_path))
    assert removed == [names["dead"]]
    assert sorted(os.listdir(tmp_path)) == sorted([*(v for k, v in names.items() if k != "dead"),
                                                   f"{child.TMP_PREFIX}{dead.pid}-4-file"])


def _dask_cli(what: str) -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe), what] if exe.exists() else [sys.executable, "-m", f"distributed.cli.dask_{what}"]


def test_scheduler_and_workers_as_processes(tree, tmp_path, monkeypatch):
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ)
    procs = [subprocess.Popen(_dask_cli("scheduler") + ["--scheduler-file", str(sched_file), "--port", "0",
                                                       "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        wcwd = tmp_path / "worker_cwd"  # the workers start elsewhere than the client
        wcwd.mkdir()
        procs.append(subprocess.Popen(_dask_cli("worker") + ["--scheduler-file", str(sched_file), "--nworkers", "2",
                                                             "--nthreads", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=wcwd))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
            workers = set(c.run(os.getpid).values())
        out = tmp_path / "OUT"
        monkeypatch.chdir(tmp_path)  # a relative --out and relative inputs: what the workers get is absolute
        code = main(["batch", "sphere", "IN/ico.obj", "IN/sub/two.off", "--out", "OUT", "--scheduler", address, "-q"])
        assert code == 3
        assert not any(wcwd.iterdir())
        df = pd.read_parquet(out / "summary.parquet")
        assert list(df["status"]) == ["ok", "rejected"]
        assert {int(w.split(":")[1]) for w in df["worker"]} <= workers
        assert _sphere_ok(out / "ico.obj")
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
