import torch as th

# Small networks on 2 cores: one torch thread per test process is fastest and keeps pytest-xdist workers apart.
th.set_num_threads(1)
