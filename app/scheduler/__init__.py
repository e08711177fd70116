"""The scheduler: one queue per bench, one run at a time, executed by the bench's worker.

Its parts, all in the server process:

- scheduler.py, ``Scheduler``: what the API calls (queue, start_run, abort, estop, reset,
  bench_status) and the policy: queue order, held runs, the e-stop latch. One *bench* thread
  per bench owns its storage and starts its next queued run;
- link.py, the worker link: an *accept* thread takes worker connections
  (``multiprocessing.connection``, authenticated with a shared key); each worker says
  ``Hello`` with its bench name; one *reader* thread per worker publishes frames and events to
  the live hub at once and hands them to the bench's thread (so a slow database never delays
  live streaming, and nothing the worker sends waits on storage);
- supervisor.py: a *monitor* thread spawns a local worker for each enabled emulated bench
  (respawned with a backoff when it dies), drops a worker that went silent, and picks up
  benches added to the database; it watches every e-stop and abort, and stops a bench whose
  worker does not confirm in time by its own path (kill, then the bench's safe state);
- recorder.py: frames into the run's ``TraceWriter`` (flushed every second, also when frames
  stall), events, metrics and the run's end into storage;
- slot.py: a bench's state as these share it (``BenchSlot``) and its inbox's items.

The messages between the scheduler and a worker are app/protocol.py's.
"""

from app.scheduler.recorder import TRACE_CHANNELS
from app.scheduler.scheduler import DEFAULT_BENCH, BenchBusy, Scheduler, just_completed

__all__ = ["DEFAULT_BENCH", "TRACE_CHANNELS", "BenchBusy", "Scheduler", "just_completed"]
