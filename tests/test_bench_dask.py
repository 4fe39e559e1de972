"""The bench's executor: a real Dask cluster (one ``dask scheduler`` and two ``dask worker``
processes on localhost) flies the same numbers as one process; the local cluster and the
process-pool stand-in keep the order of the jobs.

The jobs are the three-vehicle test mission with a tiny solver budget, so the cluster's
start-up (fresh processes importing numpy, numba and the commander) is most of the time.
"""

from __future__ import annotations

import json
import operator
import os
import subprocess
import sys
import time
from pathlib import Path

import distributed
import numba
import pytest

from commander import bench
from commander.bench import runner
from commander.cli import build_parser

QUICK = str(Path(__file__).parent / "missions" / "quick_3.yaml")
FAST = {"iterations": 3, "time_limit": 8.0}
TIMED = {"wall_s_mean", "solver_ms_p50"}
"""Per-method entries that are measured times, not results (they differ between any two
runs, wherever they fly)."""


def _results(path: Path) -> dict:
    """The scenarios of a table JSON without its measured times."""
    scen = json.loads(path.read_text())["scenarios"]
    for agg in scen.values():
        for table in agg["methods"].values():
            for key in TIMED:
                table.pop(key)
        for tests in agg["wilcoxon"].values():
            tests.pop("solver_ms_p50")
    return scen


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Address of a scheduler with two single-threaded workers, killed afterwards."""
    tmp = tmp_path_factory.mktemp("dask")
    scheduler_file = tmp / "scheduler.json"
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    dask = [sys.executable, "-m", "dask"]
    procs = [subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                               "--scheduler-file", str(scheduler_file)],
                              **quiet)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen(
                [*dask, "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
                 "--local-directory", str(tmp)], **quiet))
        deadline = time.monotonic() + 60.0
        while not scheduler_file.exists():
            assert time.monotonic() < deadline, "the scheduler did not start"
            assert procs[0].poll() is None, "the scheduler exited"
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        client = distributed.Client(address, timeout=30)
        client.wait_for_workers(2, timeout=60)
        yield address, client
        client.close()
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(timeout=30)


def _executed(client) -> dict[str, int]:
    """Tasks each worker of the cluster has run so far."""
    return client.run(lambda dask_worker: dask_worker.state.executed_count)


def test_table_through_a_dask_scheduler_equals_the_serial_table(cluster, tmp_path, capsys):
    address, client = cluster
    before = _executed(client)
    argv = ["bench", "table2", "--seeds", "2", "--mission", QUICK, "--methods", "ivya-nash",
            "apf", "--iterations", "3", "--time-limit", "8", "--out", str(tmp_path / "dask"),
            "--no-figures", "--quiet", "--scheduler", address]
    args = build_parser().parse_args(argv)
    assert args.scheduler == address
    assert args.func(args) == 0
    assert "#### Scenario `quick_3`" in capsys.readouterr().out
    ran = {w: n - before[w] for w, n in _executed(client).items()}
    assert sum(ran.values()) == 4  # 2 seeds x 2 methods, every one on the cluster
    serial = bench.BenchConfig(seeds=2, methods=("ivya-nash", "apf"), scenarios=(QUICK,),
                               out=None, json_path=tmp_path / "serial.json", workers=1,
                               quiet=True, figures=False, overrides=dict(FAST))
    bench.table2(serial)
    ours, theirs = _results(tmp_path / "dask" / "table2.json"), _results(tmp_path / "serial.json")
    assert ours == theirs
    values = ours["quick_3"]["methods"]["ivya-nash"]["avg_path_length_m"]["values"]
    assert len(values) == 2 and all(v > 0 for v in values)
    # Where the jobs flew leaves no trace in what reproduces them.
    assert "--scheduler" not in json.loads((tmp_path / "dask" / "table2.json").read_text())[
        "meta"]["command"]


def test_convergence_through_a_dask_scheduler_equals_the_serial_one(cluster, tmp_path):
    address, client = cluster
    before = sum(_executed(client).values())
    kw = {"seeds": 2, "problems": 2, "methods": ("ivya-nash", "ipso"), "iterations": 4,
          "quiet": True}
    ours = bench.convergence(QUICK, out=tmp_path / "dask", scheduler=address, **kw)
    assert sum(_executed(client).values()) - before == 4  # 2 modes x 2 methods
    theirs = bench.convergence(QUICK, out=tmp_path / "serial", workers=1, **kw)
    for data in (ours, theirs):
        data["meta"].pop("wall_time_s")
    assert ours == theirs
    assert (tmp_path / "dask" / "convergence.csv").read_bytes() == \
        (tmp_path / "serial" / "convergence.csv").read_bytes()


def test_local_cluster_keeps_the_order_of_the_items():
    items = list(range(7))
    before = dict(os.environ)
    got = runner.run_map(operator.neg, items, [str(i) for i in items], workers=2, quiet=True)
    assert got == [-i for i in items]
    # The workers' environment stays theirs: Dask's nanny sets it in this process before
    # spawning them, and NUMBA_NUM_THREADS=1 left here made every later compilation in
    # this process fail (this process's numba pool had started with one thread per core).
    assert dict(os.environ) == before


def test_this_process_compiles_after_a_local_cluster_ran():
    """A kernel compiled in this process after a local cluster ran (first use, empty
    cache): it failed with "Cannot set NUMBA_NUM_THREADS ..." while the cluster's worker
    environment was left in this process."""
    numba.set_num_threads(numba.get_num_threads())  # this process's pool is started
    runner.run_map(operator.neg, [1, 2], ["a", "b"], workers=2, quiet=True)
    fresh = numba.njit(cache=False)(lambda x: x * 2 + 1)
    assert fresh(20) == 41


def test_process_pool_stands_in_without_dask(monkeypatch):
    monkeypatch.setattr(runner, "_distributed", lambda: None)
    items = list(range(5))
    assert runner.run_map(operator.neg, items, ["x"] * 5, workers=2, quiet=True) == \
        [-i for i in items]
    with pytest.raises(RuntimeError, match=r"dask\.distributed is not installed"):
        runner.run_map(operator.neg, items, ["x"] * 5, scheduler="tcp://127.0.0.1:1",
                       quiet=True)


def test_worker_keeps_compiled_kernels_on_one_thread():
    before = numba.get_num_threads()
    try:
        assert runner._on_worker(operator.neg, 3) == -3
        assert numba.get_num_threads() == 1
    finally:
        numba.set_num_threads(before)


def test_local_cluster_compiles_kernels_on_a_fresh_install(tmp_path):
    """``swarm bench`` on a local cluster whose workers compile every kernel afresh, as on
    a fresh install or after a source file changed (numba's on-disk cache empty). The
    workers import numba as they start (the command's main module is imported again in
    each), so their thread count must be in the environment before they are spawned: set
    later, the first compilation after the worker had started its pool failed ("Cannot
    set NUMBA_NUM_THREADS ... once the threads have been launched"), and so did every run
    of the campaign."""
    cache = tmp_path / "numba-cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    env.pop("NUMBA_NUM_THREADS", None)
    out = subprocess.run(
        [sys.executable, "-m", "commander.cli", "bench", "faults", "--mission", QUICK,
         "--profiles", "defaults", "--seeds", "2", "--iterations", "3", "--time-limit", "1",
         "--workers", "2", "--quiet", "--no-figures", "--out", str(tmp_path / "out")],
        env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Cannot set NUMBA_NUM_THREADS" not in out.stderr
    rows = json.loads((tmp_path / "out" / "faults.json").read_text())["runs"]
    assert sorted(r["seed"] for r in rows) == [1000, 1001]
    assert all(r["mission_time_s"] > 0 for r in rows)
    assert any(cache.rglob("*.nbi"))  # the workers did compile afresh
