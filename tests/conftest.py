"""Test-session settings.

CI runs the suite in two xdist workers on two cores, and torch would give each
worker a thread per core: oversubscribed, every parallel region waits on a
descheduled thread (measured here with other work on the machine: a small search
took 35 s with 2 threads and 1.1 s with 1). So each worker computes on one
thread; the tests that are about threads set their own counts and restore them.
Results never depend on the thread count (design §5.4), which tests check.
"""

import torch

torch.set_num_threads(1)
