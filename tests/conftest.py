import os

import torch as th

# Small networks on 2 cores: one torch thread per test process is fastest and keeps pytest-xdist workers apart.
th.set_num_threads(1)

# Each test's MeSO would otherwise compile its update (10-20 s on 2 cores): tests run the eager step unless they
# ask for the compiled one with compile_update=True. Set before any worker process starts, so the compare and
# zoo tests' subprocesses inherit it.
os.environ.setdefault("SB3_MESO_COMPILE_UPDATE", "0")
