"""The Dask executor gives the local executor's table: the same outcomes in the same order, and
through the command line the same results.csv, byte for byte, on a LocalCluster (two worker
threads in this process, reached over TCP as a remote cluster is)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from procs import ROOT, env

pytest.importorskip("distributed", reason="dask.distributed is not installed: pip install -e '.[test]' "
                                          "(or '.[dask]') installs it, as CI does")

from pumhil.offline.campaign import executors  # noqa: E402
from pumhil.offline.campaign import table as tbl  # noqa: E402
from pumhil.offline.campaign.plan import plan  # noqa: E402
from pumhil.offline.campaign.spec import load_campaign  # noqa: E402

#: 2 controllers x 2 grid values = 4 runs of 2.1 s on compare's bus model
TINY = """\
experiments: [circle-10hz]
controllers: [smc_eso, asmc]
seeds: [3]
latency_us: [bus]
duration_s: 2.1
grid:
  controllers.feedback.bandwidth_hz.y: [60.0, 80.0]
"""


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1",
                      dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("dask") / "tiny.yaml"
    p.write_text(TINY)
    return p


@pytest.fixture(scope="module")
def local(spec_file):
    """The plan and its outcomes on the local executor, in this process."""
    pl = plan(load_campaign(spec_file))
    return pl, executors.execute(pl.tasks, "local", jobs=1)


def test_the_dask_executor_returns_the_local_outcomes_in_order(cluster, local):
    pl, outcomes = local
    seen = []
    on_dask = executors.execute(pl.tasks, "dask", scheduler=cluster.scheduler_address,
                                progress=lambda done, total, item: seen.append((done, total, item)))
    assert on_dask == outcomes
    assert seen[0] == (0, 4, "") and [s[0] for s in seen] == list(range(5))
    assert sorted(s[2] for s in seen[1:]) == sorted(t.label for t in pl.tasks)


def test_the_cli_on_a_dask_cluster_writes_the_local_table(cluster, spec_file, local, tmp_path):
    pl, outcomes = local
    want = tmp_path / "local.csv"
    tbl.write_csv(want, tbl.columns(pl), tbl.rows(pl, outcomes))  # what the local executor's CLI writes
    d = subprocess.run([sys.executable, "-m", "pumhil", "campaign", str(spec_file), "--no-plots", "--executor", "dask",
                        "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "dask")],
                       cwd=ROOT, env=env(), capture_output=True, text=True, timeout=120)
    assert d.returncode == 0, d.stderr
    assert (tmp_path / "dask/results.csv").read_bytes() == want.read_bytes()
    assert "4 runs in" in d.stdout and "(dask)" in d.stdout


def test_no_scheduler_there_is_exit_2_and_leaves_no_folder(tmp_path, spec_file, capsys, monkeypatch):
    import socket

    from pumhil.cli import main

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(executors, "DASK_CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "o"
    addr = f"tcp://127.0.0.1:{port}"
    assert main(["campaign", str(spec_file), "--executor", "dask", "--scheduler", addr, "--out", str(out)]) == 2
    assert f"--scheduler: {addr}: no Dask scheduler answers there" in capsys.readouterr().err
    assert not out.exists()
