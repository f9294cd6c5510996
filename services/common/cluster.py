"""The cluster engine of the offline jobs' `--cluster`: Dask distributed, the optional extra `cluster` (docs/CLUSTER.md).

    dmpc reproduce table-h20 --scenarios 5 --cluster local:2        # a local cluster of 2 worker processes
    dmpc reproduce table-h20 --cluster tcp://scheduler:8786         # the scheduler of an existing cluster
    dmpc train build --quick --cluster local:2                      # each codec's training a task

Here, in services.common, because both tools/ (`dmpc reproduce`) and training/ (`dmpc train build`) use it and
training/ may not import tools/; no service imports it. Each batch of tools.reproduce.main.batches is one task,
and each codec's training of training.main.build. Results come back to the client as tasks finish
(`as_completed`) and the client writes them (tools.reproduce.main.run_jobs), so runs.jsonl and resuming are the same
as with --workers. When a worker is lost, the scheduler gives its tasks to other workers (a task that was on
`distributed.scheduler.allowed-failures` lost workers, default 3, is blamed and fails the sweep); a task that raises
is retried RETRIES times. dask is imported here only, and only once --cluster is given.
"""

from __future__ import annotations

import functools
import os
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

from services.common.environment import configure_core
from services.common.errors import UsageError

LOCAL = "local:"
RETRIES = 2  # an exception in a task (a full disk on one worker, say); lost workers are the scheduler's business
# Dask's defaults, changed for CPU-bound sweeps on machines whose cores the workers fill (docs/CLUSTER.md):
# - the nannies' MALLOC_TRIM_THRESHOLD_=65536 in every worker (memory back to the system early) cost a batch 12 % more
#   CPU here than in the pool, without it 1 % (None drops it: distributed.nanny reads the key so);
# - the event loop's 20 ms tick, the system monitor every 0.5 s and the profiler sampling every task's stack every
#   10 ms kept an idle LocalCluster of 2 workers at 14 % of one core, at 4 % with these.
QUIET = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
         "distributed.admin.tick.interval": "1s", "distributed.admin.system-monitor.interval": "5s",
         "distributed.worker.profile.enabled": False}
EXTRA = "--cluster needs the extra `cluster` (pip install -e '.[cluster]'; docs/CLUSTER.md)"


def parse(spec: str) -> int | str:
    """Returns N for `local:N` (a local cluster of N worker processes), else the scheduler's address as given."""
    if spec.startswith(LOCAL):
        count = spec[len(LOCAL):]
        if not count.isdigit() or int(count) < 1:
            raise UsageError(f"--cluster {spec!r}: local:N needs a whole number N >= 1")
        return int(count)
    if not spec or spec != spec.strip() or ":" not in spec:
        raise UsageError(f"--cluster {spec!r}: give local:N or a scheduler's address (tcp://HOST:PORT)")
    return spec


@contextmanager
def connect(spec: str) -> Iterator:
    """Yields a distributed.Client of the cluster `spec` names (parse); a local cluster lives as long as the block."""
    where = parse(spec)
    try:
        import distributed
    except ModuleNotFoundError as err:
        raise UsageError(EXTRA) from err
    with ExitStack() as stack:
        address = stack.enter_context(local_cluster(where)) if isinstance(where, int) else where
        yield stack.enter_context(distributed.Client(address, set_as_default=False))


@contextmanager
def local_cluster(workers: int) -> Iterator:
    """Yields a distributed.LocalCluster of `workers` processes of one thread each (the batched engine is
    single-threaded Python around native calls, as in the pool), with QUIET diagnostics. This process's environment
    is as it was afterwards: the nannies put OMP_NUM_THREADS and the like into it before they spawn a worker."""
    import dask
    import distributed

    saved = dict(os.environ)
    try:
        with dask.config.set(QUIET):  # the nannies hand this configuration to the workers they spawn
            cluster = distributed.LocalCluster(n_workers=workers, processes=True, threads_per_worker=1,
                                               dashboard_address=":0")
        with cluster:
            yield cluster
    finally:
        for name in set(os.environ) - set(saved):
            del os.environ[name]
        os.environ.update(saved)


def slots(client) -> int:
    """Returns the cluster's worker threads now (at least 1: tasks wait for workers that join later)."""
    return max(sum(client.nthreads().values()), 1)


def describe(spec: str, client) -> str:
    """Returns where the tasks run, for the first line: the cluster, its workers and its web pages (the scheduler's
    /status needs bokeh; /info/main/workers.html and Prometheus /metrics need nothing more)."""
    try:
        link = client.dashboard_link
    except KeyError:  # a scheduler started without its web server
        link = None
    return f"cluster {spec}: {slots(client)} workers" + (f", scheduler pages {link.rsplit('/', 1)[0]}" if link else "")


@functools.cache
def _configured() -> None:
    configure_core()  # the pool's initializer, once per worker process


def on_worker(fn: Callable, arg):
    """Returns fn(arg) after configuring the core of this worker process (its environment's kernel cache)."""
    _configured()
    return fn(arg)


def results(client, fn: Callable, parts: list, name: str = "batch") -> Iterator:
    """Yields fn(part) for every part as its task finishes, in the order they finish. Leaving early (an error, a
    Ctrl-C) cancels the tasks still on the cluster."""
    from distributed import as_completed

    session = uuid.uuid4().hex[:8]  # a fresh key per client session: a resumed sweep never picks up an old result
    # Submitted in order, so the scheduler starts the costliest batches first as the pool does.
    futures = [client.submit(on_worker, fn, part, key=f"{name}-{i}-{session}", retries=RETRIES)
               for i, part in enumerate(parts)]
    try:
        for future in as_completed(futures, loop=client.loop):
            records = future.result()
            future.release()  # the client has them now: a worker lost later must not make the cluster compute them again
            yield records
    finally:
        client.cancel([f for f in futures if not f.done()])
