"""Where work units run (mmn.pools): this process, local processes, or a Dask cluster, with the
same files and records either way (a local Dask cluster stands in for a real one)."""

from __future__ import annotations

import sys

import pytest
import torch

from mmn import evaluation as E, localize as L, pools
from mmn.dataset import build_dataset, DatasetInfo
from mmn.errors import ConfigError, DependencyError
from mmn.network import build_model
from mmn.utils import SINGLE_THREAD_ENV, temporary_environ


def _square(x):
    return x * x


def test_local_pools_and_the_scheduler_setting(monkeypatch):
    monkeypatch.delenv(pools.SCHEDULER_ENV, raising=False)
    assert pools.scheduler_address() is None and pools.scheduler_address("local") is None
    monkeypatch.setenv(pools.SCHEDULER_ENV, "tcp://10.0.0.1:8786")
    assert pools.scheduler_address() == "tcp://10.0.0.1:8786"
    assert pools.scheduler_address("tcp://other:1") == "tcp://other:1"
    monkeypatch.delenv(pools.SCHEDULER_ENV)
    assert pools.local_workers(None, 10) == min(2, pools.os.cpu_count())
    assert pools.local_workers(64, 3) == min(3, pools.os.cpu_count())      # never more than the units
    with pytest.raises(ConfigError):
        pools.local_workers(0, 3)
    with pools.process_pool(1) as pool:
        assert pool is None                                  # one worker: run in this process
    with pools.process_pool(2) as pool:
        assert [f.result() for f in [pool.submit(_square, k) for k in range(5)]] == [0, 1, 4, 9, 16]
    monkeypatch.setitem(sys.modules, "distributed", None)    # Dask not installed: say what to install
    with pytest.raises(DependencyError, match="pip install distributed"):
        with pools.process_pool(2, scheduler="tcp://127.0.0.1:1"):
            pass


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    with temporary_environ(SINGLE_THREAD_ENV):
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           dashboard_address=None)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_mining_on_a_dask_cluster_writes_the_local_files(tiny_world, tiny_world_dataset, dask_cluster, tmp_path):
    # the held-out traversal's submaps (the test data, the heaviest units) suffice to compare
    report = build_dataset(tiny_world.path, tmp_path / "dataset", show_progress=False, scheduler=dask_cluster,
                           held_out_only=True)
    assert report.report["timing"]["scheduler"] == dask_cluster
    local = DatasetInfo(tiny_world_dataset)
    held_out = local.root / "submaps" / tiny_world.test_run
    files = sorted(p.relative_to(local.root) for p in held_out.rglob("*") if p.is_file())
    assert files and files == sorted(p.relative_to(report.path) for p in (report.path / "submaps").rglob("*")
                                     if p.is_file())
    for rel in files:
        assert (report.path / rel).read_bytes() == (local.root / rel).read_bytes(), rel


def test_evaluation_on_a_dask_cluster_gives_the_inline_records(tiny_world_dataset, dask_cluster):
    torch.manual_seed(0)
    model = build_model("tiny").eval()

    def run(**where):
        ev = E.evaluate(tiny_world_dataset, model, protocols=("honest", "prior"),
                        estimators=("vote", "magsac"), settings=L.get_settings(iterations=2000),
                        frame_stride=32, show_progress=False, sift_likelihood=None, **where)
        return ev, [{k: v for k, v in r.to_dict().items() if k != "time_s"} for r in ev.records]

    (_, inline), (ev, on_cluster) = run(workers=1), run(scheduler=dask_cluster)
    assert ev.info["scheduler"] == dask_cluster
    assert len(inline) == len(on_cluster) > 0 and inline == on_cluster
