"""One BLAS thread in the control path's processes (controller/blas_threads.py)."""

import os
import subprocess
import sys

from controller.blas_threads import blas_threads, single_threaded_blas


def _in_fresh_process(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    return out.stdout.strip()


def test_a_fresh_process_is_limited_to_one_thread_per_pool():
    got = _in_fresh_process(
        "import os; os.environ.pop('OPENBLAS_NUM_THREADS', None)\n"
        "import numpy\n"
        "from controller.blas_threads import blas_threads, single_threaded_blas\n"
        "before = blas_threads()\n"
        "n = single_threaded_blas()\n"
        "print(before, n, blas_threads())")
    before, pools, threads = map(int, got.split())
    assert pools >= 1 and threads == 1  # numpy's OpenBLAS is loaded and limited
    if len(os.sched_getaffinity(0)) > 1:  # OpenBLAS starts with a thread per core
        assert before > 1


def test_the_loop_setup_limits_it():
    """setup_realtime (the daemon loop's process; the solver process calls the same function
    once its controller is built, worker._worker_main) leaves one BLAS thread."""
    got = _in_fresh_process(
        "import numpy\n"
        "from controller.blas_threads import blas_threads\n"
        "from controller.daemon.config import config_from_dict\n"
        "from controller.daemon.loop import setup_realtime\n"
        "setup_realtime(config_from_dict({}, 'cfg.yaml'))\n"
        "print(blas_threads())")
    assert got == "1"
    single_threaded_blas()
    assert blas_threads() == 1
