"""Networks, datasets from recordings, and the training algorithms (thesis chapters 2, 3, 5).

OpenMP threads that spin while waiting collapse throughput 5-16x when another process shares
this 2-core class of machine; passive waiting costs 2-7% when idle. It must be set before torch
is imported, hence here.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
