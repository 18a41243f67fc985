"""Imported by the forkserver that a study server's workers are forked from (the last of
:data:`collector.web.pool.WORKER_PRELOAD`), and nowhere else: it makes that process ignore
SIGTERM, as the workers themselves do.

A SIGTERM to the server's process group (``kill -- -PGID``, a service manager) would otherwise
end the forkserver, and multiprocessing learns a forked worker's exit from its forkserver: the
front would take every worker for dead while each was still saving its sessions, tell their
pages "not saved" and close the pipes the workers report through. The forkserver still ends
with the front (its pipe from the front closes), and it ignores SIGINT already.
"""

import signal
import sys

# Only in the forkserver itself (started as ``python -c 'from multiprocessing.forkserver ...'``).
if sys.argv[:1] == ["-c"] and "multiprocessing.forkserver" in sys.modules:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
