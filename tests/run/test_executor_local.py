"""The local executor's handling of a pool that breaks between two submissions (no process needed)."""

from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool

from tokenbench.run import executor_local
from tokenbench.run.grid import Cell, RunConfig


class PoolBrokenAtFirstSubmit:
    """Stands in for ProcessPoolExecutor: the first submit finds the pool broken (a worker died since
    the last result came back); later pools run each cell at once."""

    submits = 0

    def __init__(self, **kwargs):
        pass

    def submit(self, fn, cell_data, attempt):
        type(self).submits += 1
        if type(self).submits == 1:
            raise BrokenProcessPool("a child process terminated abruptly")
        future: Future = Future()
        future.set_result({"cell_id": Cell.from_dict(cell_data).cell_id, "attempts": attempt, "status": "ok"})
        return future

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def test_a_pool_broken_at_submit_is_rebuilt_and_no_cell_is_lost(monkeypatch):
    monkeypatch.setattr(executor_local, "ProcessPoolExecutor", PoolBrokenAtFirstSubmit)
    config = RunConfig(reducers=("random",), budgets=(10,), tracks=("tiny",), runs=3, seed=0,
                       profile="smoke", protocol="finetune", device="cpu", routes_per_track=1, cost_threads=1,
                       evaluator="tokenbench", total_tokens=200)
    cells = config.cells()
    records = []
    executor_local.run_local(cells, config, {}, records.append, workers=2)
    assert sorted(r["cell_id"] for r in records) == sorted(c.cell_id for c in cells)
    assert all(r["attempts"] == 1 for r in records)  # the failed submit ran nothing: no attempt charged
