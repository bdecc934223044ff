"""The selection's CPU figure counts the candidates' worker processes."""

import multiprocessing as mp
import time

from allsource.selection.parallel import cpu_seconds


def _burn(seconds: float) -> None:
    t = time.process_time()
    while time.process_time() - t < seconds:
        pass


def test_cpu_seconds_counts_a_finished_child():
    ctx = mp.get_context("fork")
    before = cpu_seconds()
    p = ctx.Process(target=_burn, args=(0.3,))
    p.start()
    p.join()
    assert p.exitcode == 0
    # the parent only waited: the 0.3 s of CPU are the child's (ended and reaped)
    assert cpu_seconds() - before >= 0.29
