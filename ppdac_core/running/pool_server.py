"""What multiprocessing's fork server imports before it serves a sweep's pool: the trainer, and deafness to
the stop signals.

Workers fork from this server with the trainer (and torch) already imported,
so each starts in milliseconds. A stop signal sent to the whole process group
(a closed terminal, `kill -- -PGID`, the end of a session) reaches the server
too; had it died, the pool would take its workers for dead and the command
would return while they were still closing their runs. The server ignores
SIGTERM and SIGHUP and leaves when the command does (multiprocessing closes it
then); each worker sets its own handlers (`ppdac_core.running.sweep.init_worker`).
"""

import signal

import ppdac_core.running.group  # noqa: F401  (imported for the workers that fork from here)

for stop_signal in (signal.SIGTERM, signal.SIGHUP):
    signal.signal(stop_signal, signal.SIG_IGN)
