"""Parallel experiment grids (``ltsgns experiment --workers N``, ltsgns_pyro.experiment.parallel): the same
results as one process, no lost rows under concurrent appends, stale claims, a failing cell named, resume with
another N. The fakes below are module-level so spawned workers can import them by name."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import pytest

from ltsgns_pyro.cli import main
from ltsgns_pyro.data.generate import generate_dataset
from ltsgns_pyro.experiment import grid, load_experiment, read_results, run_experiment
from ltsgns_pyro.experiment.methods import Cell
from ltsgns_pyro.experiment.parallel import claim_order, claim_path
from ltsgns_pyro.experiment.results import append_results, write_results
from ltsgns_pyro.experiment.runner import CellFailed

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "plate_tiny.toml"
FAILING = "mgn_none_s0"


def fake_cell(cfg, cell: Cell, data, run_dir: Path, progress: bool = False) -> list[dict]:
    """A cell's rows as a function of the cell only (one rollout_mse per C), and the pid that ran it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "pid").write_text(str(os.getpid()))
    base = 1.0 + 0.1 * cell.seed + 0.01 * len(cell.method) + (0.5 if cell.context_type == "pointcloud" else 0.0)
    return [{"run": cell.key, "method": cell.method, "seed": cell.seed, "context_type": cell.context_type, "C": c,
             "metric": "rollout_mse", "value": repr(base / c)} for c in cfg.contexts]


def meeting_cell(cfg, cell: Cell, data, run_dir: Path, progress: bool = False) -> list[dict]:
    """:func:`fake_cell` that first waits (up to 60 s) until two cells are claimed (claims stay until the call
    ends): the first cell returns only once a second worker took a cell while it ran."""
    claims = run_dir.parents[1] / "claims"
    t0 = time.monotonic()
    while len(list(claims.glob("*.claim"))) < 2:
        if time.monotonic() - t0 > 60:
            raise TimeoutError(f"{cell.key}: no second worker held a cell within 60 s")
        time.sleep(0.02)
    return fake_cell(cfg, cell, data, run_dir, progress)


def failing_cell(cfg, cell: Cell, data, run_dir: Path, progress: bool = False) -> list[dict]:
    """:func:`fake_cell`, except that cell ``mgn_none_s0`` raises."""
    if cell.key == FAILING:
        raise ValueError(f"boom in {cell.key}")
    return fake_cell(cfg, cell, data, run_dir, progress)


def dying_cell(cfg, cell: Cell, data, run_dir: Path, progress: bool = False) -> list[dict]:
    """:func:`fake_cell`, except that the worker running cell ``mgn_none_s0`` is killed (SIGKILL) in it, after
    it wrote into its run folder (as a checkpoint would)."""
    if cell.key == FAILING:
        run_dir.mkdir(parents=True, exist_ok=True)
        os.kill(os.getpid(), signal.SIGKILL)
    return fake_cell(cfg, cell, data, run_dir, progress)


def parked_cell(cfg, cell: Cell, data, run_dir: Path, progress: bool = False) -> list[dict]:
    """:func:`fake_cell`; while ``OUT/park`` exists, cell ``ltsgns_mesh_s0`` first waits (up to 60 s) for it to go."""
    park = run_dir.parents[1] / "park"
    if cell.key == "ltsgns_mesh_s0" and park.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "pid").write_text(str(os.getpid()))
        t0 = time.monotonic()
        while park.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.05)
    return fake_cell(cfg, cell, data, run_dir, progress)


def _append_many(path: str, rank: int, n: int, go) -> None:
    go.wait()
    for j in range(n):
        append_results(path, [{"run": f"p{rank}_{j}", "method": "mgn", "seed": rank, "context_type": "none",
                               "C": 0, "metric": "rollout_mse", "value": repr(float(j))}])


def _fake_cfg(tmp_path):
    """The tiny grid (10 cells) with an existing (empty) data folder: the fakes need no data."""
    cfg = load_experiment(TINY)
    (tmp_path / "nodata").mkdir(exist_ok=True)
    return replace(cfg, data=replace(cfg.data, dir=str(tmp_path / "nodata")))


def _expected(cfg) -> list[dict]:
    return [{k: str(v) for k, v in r.items()} for c in grid(cfg) for r in fake_cell(cfg, c, None, Path("/tmp/x"))]


def test_two_workers_give_the_rows_of_one(tmp_path):
    data = tmp_path / "data"
    generate_dataset("plate", data, sizes=(2, 1, 2), seed=3, workers=1, progress=False)
    cfg = load_experiment(TINY)
    cfg = replace(cfg, methods=("ltsgns", "mgn"), context_types=("mesh",), seeds=(0,),
                  data=replace(cfg.data, dir=str(data)))
    one = read_results(run_experiment(cfg, tmp_path / "one", log=lambda s: None, summarize=False))
    logs = []
    two = read_results(run_experiment(cfg, tmp_path / "two", log=logs.append, workers=2, threads=1))
    assert len(one) == (3 + 8 + 6) + 5  # see test_experiment.test_killed_grid_resumes_to_the_same_results
    assert [r["run"] for r in two] == ["ltsgns_mesh_s0"] * 17 + ["mgn_none_s0"] * 5
    timing = ("_s", "_s_per_task")
    det = [tuple(r.values()) for r in one if not r["metric"].endswith(timing)]
    # the parent sorts the rows into grid order: the same file as one process, timings aside
    assert [tuple(r.values()) for r in two if not r["metric"].endswith(timing)] == det
    assert [(r["run"], r["method"], r["C"], r["metric"]) for r in two] == [
        (r["run"], r["method"], r["C"], r["metric"]) for r in one]
    assert sum("2 cells in 2 worker processes, 1 torch threads each" in s for s in logs) == 1
    assert all(s.startswith(("[w0] [", "[w1] [")) for s in logs if ": starting" in s)
    assert sorted(s.split("] ", 1)[1].split(":")[0] for s in logs if ": starting" in s) == [
        "[1/2] ltsgns_mesh_s0", "[2/2] mgn_none_s0"]
    assert (tmp_path / "two" / "summary.md").exists() and not list((tmp_path / "two" / "claims").iterdir())
    assert all((tmp_path / "two" / "runs" / k / "done.json").exists() for k in {r["run"] for r in two})


def test_cells_run_concurrently_and_restart_skips_them(tmp_path):
    cfg = _fake_cfg(tmp_path)
    logs = []
    got = run_experiment(cfg, tmp_path / "out", log=logs.append, summarize=False, workers=2, threads=1,
                         run_cell=meeting_cell)
    assert read_results(got) == _expected(cfg)
    pids = {(tmp_path / "out" / "runs" / c.key / "pid").read_text() for c in grid(cfg)}
    assert len(pids) == 2 and str(os.getpid()) not in pids  # two worker processes, not this one
    assert sum(": starting" in s for s in logs) == 10
    # LTS-GNS cells (the long ones) are taken first, then the baselines, each in grid order
    assert [c.key for _, c in claim_order(list(enumerate(grid(cfg))))] == [
        "ltsgns_mesh_s0", "ltsgns_pointcloud_s0", "ltsgns_mesh_s1", "ltsgns_pointcloud_s1",
        "mgn_none_s0", "mgn-m_none_s0", "mgn-mp_none_s0", "mgn_none_s1", "mgn-m_none_s1", "mgn-mp_none_s1"]
    logs = []
    run_experiment(cfg, tmp_path / "out", log=logs.append, summarize=False, workers=2, run_cell=failing_cell)
    assert sum("done, skipped" in s for s in logs) == 10 and not any("starting" in s for s in logs)


def test_concurrent_appends_lose_no_rows(tmp_path):
    path = tmp_path / "results.csv"
    # a long file makes each read-modify-write take long enough for two processes to interleave without a lock
    write_results(path, [{"run": f"old{i}", "method": "mgn", "seed": 0, "context_type": "none", "C": 0,
                          "metric": "rollout_mse", "value": "1.0"} for i in range(3000)])
    ctx = mp.get_context("spawn")
    go = ctx.Event()
    procs = [ctx.Process(target=_append_many, args=(str(path), r, 20, go)) for r in range(2)]
    for p in procs:
        p.start()
    time.sleep(0.5)
    go.set()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    runs = [r["run"] for r in read_results(path)]
    assert len(runs) == 3000 + 40
    assert {f"p{r}_{j}" for r in range(2) for j in range(20)} <= set(runs)
    assert runs[:3000] == [f"old{i}" for i in range(3000)]
    assert not list(tmp_path.glob("*.tmp"))


def test_failing_cell_names_the_cell_and_resumes_with_another_n(tmp_path):
    cfg = _fake_cfg(tmp_path)
    out = tmp_path / "out"
    logs = []
    with pytest.raises(CellFailed, match=rf"cell {FAILING} failed in worker [01]: ValueError: boom in {FAILING}"):
        run_experiment(cfg, out, log=logs.append, summarize=False, workers=2, threads=1, run_cell=failing_cell)
    assert any("Traceback" in s and FAILING in s for s in logs)  # the worker's traceback reaches the log
    assert not (out / "runs" / FAILING / "done.json").exists() and not list((out / "claims").iterdir())
    rows = read_results(out / "results.csv")
    assert FAILING not in {r["run"] for r in rows}
    done_before = {c.key for c in grid(cfg) if (out / "runs" / c.key / "done.json").exists()}
    assert len({r["run"] for r in rows}) == len(done_before) >= 4  # the LTS-GNS cells were taken before it
    # restarted with another N: done cells are skipped, the rest (the failed cell included) run
    logs = []
    got = run_experiment(cfg, out, log=logs.append, summarize=False, workers=3, threads=1, run_cell=fake_cell)
    assert sum("done, skipped" in s for s in logs) == len(done_before)
    assert read_results(got) == _expected(cfg)


def test_killed_worker_is_named_and_stale_claims_do_not_block_a_restart(tmp_path):
    cfg = _fake_cfg(tmp_path)
    out = tmp_path / "out"
    died = rf"worker [01] \(pid \d+\) died with exit code -9 while running cell {FAILING}"
    with pytest.raises(CellFailed, match=died):
        run_experiment(cfg, out, log=lambda s: None, summarize=False, workers=2, threads=1, run_cell=dying_cell)
    runs = out / "runs"
    assert not (runs / FAILING / "done.json").exists() and (runs / "ltsgns_mesh_s0" / "done.json").exists()
    # claims a killed parent would leave behind (its own cleanup never ran)
    for key in (FAILING, "mgn_none_s1"):
        claim_path(out, key).write_text("999999\n")
    logs = []
    got = run_experiment(cfg, out, log=logs.append, summarize=False, workers=2, threads=1, run_cell=fake_cell)
    assert read_results(got) == _expected(cfg)
    assert any("cleared 2 stale claims" in s for s in logs) and not list((out / "claims").iterdir())
    assert any(f"{FAILING}: resuming" in s for s in logs)  # its run folder exists; it resumes


def test_cli_workers_flag_and_failed_cell_exit_code(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["experiment", str(TINY), "--out", str(tmp_path / "x"), "--workers", "0"])
    assert "--workers: must be >= 1" in capsys.readouterr().err
    # a grid whose data folder is empty: every cell fails in its worker, and the command says which
    f = tmp_path / "grid.toml"
    f.write_text(TINY.read_text().replace('[data]\nsizes', '[data]\ndir = "nodata"\nsizes')
                 .replace('context_types = ["mesh", "pointcloud"]', 'context_types = ["mesh"]'))
    (tmp_path / "nodata").mkdir()
    assert main(["experiment", str(f), "--out", str(tmp_path / "out"), "--workers", "2", "--threads", "1",
                 "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("ltsgns experiment: error: cell ltsgns_") and "cell ltsgns_mesh_s0 failed in worker" in err
    assert "plate_train.h5" in err


def test_second_grid_run_into_the_same_folder_is_refused(tmp_path):
    from ltsgns_pyro.experiment.runner import _exclusive

    cfg = _fake_cfg(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    with _exclusive(out), pytest.raises(ValueError, match="another `ltsgns experiment` is running into"):
        run_experiment(cfg, out, log=lambda s: None, summarize=False, run_cell=fake_cell)
    assert not (out / "results.csv").exists()
    got = run_experiment(cfg, out, log=lambda s: None, summarize=False, run_cell=fake_cell)  # lock released
    assert read_results(got) == _expected(cfg)


def _parent(out: str, data: str) -> None:
    """A parallel grid run (the parent SIGKILLed by the test below)."""
    cfg = load_experiment(TINY)
    cfg = replace(cfg, data=replace(cfg.data, dir=data))
    run_experiment(cfg, out, log=lambda s: None, summarize=False, workers=2, threads=1, run_cell=parked_cell)


def _alive(pid: int) -> bool:
    """``pid`` runs (a zombie not yet reaped by init counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def test_workers_of_a_killed_parent_exit_and_a_restart_runs_their_cell_once(tmp_path):
    """The parent SIGKILLed while a worker is in a cell frees OUT/experiment.lock, but not the worker: it used to
    finish its cell next to a restart's run of the same cell (two appends: duplicate rows). Now it exits within
    a second of the parent's death, and a restart waits for live workers (OUT/experiment.workers.lock)."""
    cfg = _fake_cfg(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "park").touch()
    proc = mp.get_context("spawn").Process(target=_parent, args=(str(out), cfg.data.dir))
    proc.start()
    pid_file = out / "runs" / "ltsgns_mesh_s0" / "pid"
    t0 = time.monotonic()
    while not pid_file.exists() and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    t0 = time.monotonic()
    while _alive(worker) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    assert not _alive(worker)
    (out / "park").unlink()
    got = run_experiment(cfg, out, log=lambda s: None, summarize=False, workers=2, threads=1, run_cell=fake_cell)
    assert read_results(got) == _expected(cfg)


def test_a_live_worker_of_an_earlier_run_refuses_a_restart(tmp_path, monkeypatch):
    import fcntl

    from ltsgns_pyro.experiment import runner

    cfg = _fake_cfg(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.setattr(runner, "ORPHAN_WAIT_S", 0.3)
    with open(out / runner.WORKERS_LOCK, "a") as held:  # what a still-running worker holds
        fcntl.flock(held, fcntl.LOCK_SH)
        with pytest.raises(ValueError, match="still running"):
            run_experiment(cfg, out, log=lambda s: None, summarize=False, workers=2, run_cell=fake_cell)
    assert not (out / "results.csv").exists()
    got = run_experiment(cfg, out, log=lambda s: None, summarize=False, workers=2, threads=1, run_cell=fake_cell)
    assert read_results(got) == _expected(cfg)
