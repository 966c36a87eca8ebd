"""The graph of tasks of stages 1 and 2 (``batch._Graph``): a node runs when what it
waits for is done, and the run's failures and warnings come out in the nodes' order
however the executor finishes the units (here: in reverse order of submission)."""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from pipeline import batch
from pipeline.project import Cache


def _square(x):
    if x in (0, 3, 6):
        raise ValueError(f"no square of {x}")
    return {"y": x * x}


class _LastFirst(ThreadPoolExecutor):
    """Every unit finishes after the units submitted after it (a later one first)."""

    def __init__(self):
        super().__init__(max_workers=16)
        self.n = 0
        self.lock = threading.Lock()

    def submit(self, fn, /, *args):
        with self.lock:
            self.n += 1
            delay = max(0.0, 0.4 - 0.02 * self.n)
        return super().submit(lambda: (time.sleep(delay), fn(*args))[1])


def _run(tmp_path, executor) -> tuple[list, list, dict, list]:
    state = batch.RunState(tmp_path, tmp_path, batch.RunOptions(out_dir=tmp_path, use_cache=False,
                                                                progress="none"))
    g = batch._Graph(state, Cache(tmp_path / "cache", enabled=False))
    got: dict = {}
    ran: list = []
    spec = batch.UnitStage("square", key=lambda x: {"x": x}, unit=lambda x: (_square, (x,)),
                           store=lambda v: v["y"], load=got.__setitem__)

    def first(x):
        value = yield batch._Run(spec, x, f"x{x}", False)
        ran.append(("first", x))
        state.warnings.append(f"first {x}: {value}")
        return value

    def second(x):
        values = yield batch._Wait((("first", x), ("first", x + 1)))
        ran.append(("second", x))
        state.warnings.append(f"second {x} after {values}")
        if None not in values:
            yield batch._Run(spec, 100 + sum(values), f"sum{x}", False)

    for x in range(8):
        g.spawn(("first", x), first(x), rank=(0, x))
    for x in range(7):
        g.spawn(("second", x), second(x), rank=(1, x))
    g.run()
    g.finish()
    return [str(p) for p in state.failures], state.warnings, got, ran


@pytest.mark.parametrize("later_first", [False, True])
def test_graph_results_and_report_order_do_not_depend_on_the_executor(tmp_path, monkeypatch, later_first):
    serial = _run(tmp_path, None)
    if later_first:
        @contextlib.contextmanager
        def executor(options, n_units):
            with _LastFirst() as pool:
                yield pool
        monkeypatch.setattr(batch, "_executor", executor)
        other = _run(tmp_path, executor)
        assert other[:3] == serial[:3]
        # every node ran after the nodes it waits for
        ran = other[3]
        for x in range(7):
            assert ran.index(("second", x)) > max(ran.index(("first", x)), ran.index(("first", x + 1)))
    failures, warnings, got, _ = serial
    assert failures == [str(batch.Problem("square", f"x{x}", f"ValueError: no square of {x}")) for x in (0, 3, 6)]
    assert [w for w in warnings if w.startswith("first")] == [f"first {x}: {None if x % 3 == 0 else x * x}"
                                                             for x in range(8)]
    assert got[1] == 1 and got[100 + 1 + 4] == 105 ** 2 and 0 not in got
