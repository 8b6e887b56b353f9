"""Worker processes that import ReebRig under the name it was given.

Per-frame stages run in a process pool with the spawn start method (the one Blender supports).
A spawned worker re-imports every pickled function and object by its module's name, and inside
Blender that name is the extension's (``bl_ext.<repo>.reebrig.core...``), which a fresh
interpreter cannot import: Blender creates the ``bl_ext`` packages at start-up. Instead of
putting a top-level ``core`` on Blender's ``sys.path`` (where another add-on's ``core`` would
collide with ours), each worker first runs this file by path (``runpy.run_path``, a standard
library function, is the pool's initializer). Run that way, it registers the package under the
parent's name from the parent's folder, and only then unpickles and calls the real
initializer. The file imports nothing but the standard library, so it works both as a module of
the package (in the parent) and as a plain script (in the worker).

:class:`Executor` is the little the stages ask of a pool: ``submit``, ``slots``, ``cancel``,
``close``. :class:`LocalExecutor` is the spawn pool below; ``core.cluster.DaskExecutor`` puts
the same calls on a ``dask.distributed`` cluster (the batch command's ``--scheduler``).
"""

from __future__ import annotations

import contextlib
import glob
import importlib
import importlib.util
import multiprocessing
import os
import pickle
import runpy
import sys
import types
from concurrent.futures import ProcessPoolExecutor

#: Where ReebRig's package sits in the parent: its name (``core``, ``reebrig``,
#: ``bl_ext.user_default.reebrig``...) and folder. ``core`` itself is top-level in tests and
#: benchmarks, where ``sys.path`` (passed on to spawned children) already finds it.
_CORE = __name__.rpartition(".")[0] if __name__ not in ("__main__", "<run_path>") else ""


def _package() -> tuple[str, str] | None:
    """(name, folder) of the package that holds ``core``; None when ``core`` is top-level."""
    root, _, _ = _CORE.rpartition(".")
    if not root:
        return None
    module = sys.modules[root]
    return root, os.path.dirname(os.path.abspath(module.__file__))


def register_package(name: str, folder: str) -> None:
    """Import the package at ``folder`` as ``name``, creating empty parent packages
    (``bl_ext``, ``bl_ext.user_default``) that this interpreter does not have."""
    if name in sys.modules:
        return
    parts = name.split(".")
    for i in range(1, len(parts)):
        parent = ".".join(parts[:i])
        if parent in sys.modules:
            continue
        try:
            importlib.import_module(parent)
        except ImportError:
            module = types.ModuleType(parent)
            module.__path__ = []
            sys.modules[parent] = module
    spec = importlib.util.spec_from_file_location(
        name, os.path.join(folder, "__init__.py"), submodule_search_locations=[folder])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise


def _spawn_context():
    """The spawn context, pointed at a Python interpreter (inside Blender ``sys.executable`` may
    be the Blender binary on old builds; the bundled interpreter lives under ``sys.prefix``)."""
    ctx = multiprocessing.get_context("spawn")
    exe = sys.executable or ""
    if "blender" in os.path.basename(exe).lower():
        found = sorted(glob.glob(os.path.join(sys.prefix, "bin", "python3*")))
        found = [f for f in found if os.access(f, os.X_OK) and not f.endswith("-config")]
        if not found:
            raise OSError("no Python interpreter for worker processes")
        ctx.set_executable(found[0])
    return ctx


def bootstrap_args(initializer=None, initargs=()) -> tuple:
    """``runpy.run_path`` arguments that make a fresh interpreter import the package, then call
    ``initializer(*initargs)``: this file's path and its globals (plain strings and bytes, which
    unpickle before the package exists)."""
    package = _package()
    return (os.path.abspath(__file__),
            {"PACKAGE": package, "INIT": pickle.dumps((initializer, tuple(initargs)))})


def process_pool(jobs: int, initializer=None, initargs=()) -> ProcessPoolExecutor:
    """A spawn process pool of ``jobs`` workers that can unpickle ReebRig's objects.

    Raises OSError, ValueError, ImportError or NotImplementedError where no pool can be made
    (callers then run in this process).
    """
    return ProcessPoolExecutor(max_workers=jobs, mp_context=_spawn_context(),
                               initializer=runpy.run_path,
                               initargs=bootstrap_args(initializer, initargs))


#: Files being written whole in this process (:func:`whole_writes`), and whether a stop
#: request arrived meanwhile.
_WRITING = 0
_STOP_PENDING = False


def _stop_now() -> None:
    import signal
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)


def _on_stop(signum, frame) -> None:
    global _STOP_PENDING
    if _WRITING:
        _STOP_PENDING = True
    else:
        _stop_now()


@contextlib.contextmanager
def whole_writes():
    """Hold a stop request (SIGTERM) until the block ends: a worker that :func:`stop_pool`
    terminates while it writes a cache entry would leave its temporary file behind. Only where
    SIGTERM still has its default action (a pool's worker; the batch command and Blender
    handle it themselves) and only in the main thread, which runs Python's signal handlers."""
    import signal
    import threading
    global _WRITING
    if threading.current_thread() is threading.main_thread() \
            and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _on_stop)
    _WRITING += 1
    try:
        yield
    finally:
        _WRITING -= 1
        if not _WRITING and _STOP_PENDING:
            _stop_now()


def stop_pool(executor) -> None:
    """Shut a pool down now: running workers terminated, queued work cancelled (an interrupted
    or cancelled run must not leave processes busy with frames nobody will read). Python 3.11's
    executor has no public way to stop running workers; ``_processes`` is its table of them."""
    if executor is None:
        return
    processes = list((getattr(executor, "_processes", None) or {}).values())
    # Workers first: the executor then takes the path it has for workers that died (it
    # closes its queue's reader, so its feeder thread cannot block on a pipe nobody reads).
    for process in processes:
        if process.is_alive():
            process.terminate()
    executor.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.join(timeout=5)


def share_out(executor, fn, count: int, args_of, here=None):
    """``fn(*args_of(c))`` for ``c`` in ``range(count)``, yielded in order, shared between this
    process and an executor's workers.

    With an executor of ``slots`` workers, ``w = max(1, slots - 1)`` of every ``w + 1`` calls
    run in the workers (at most ``w`` at a time, each submitted before this process takes the
    call before it) and the others here: with one worker per spare core every core has one
    process, and a worker holds one call's data at a time. A call whose worker fails (the
    executor's ``lost`` errors) runs here too, as every call does without an executor.
    ``here(c)`` (default ``fn(*args_of(c))``) is how a call runs in this process.
    """
    run_here = here or (lambda c: fn(*args_of(c)))
    spare = max(1, int(executor.slots) - 1) if executor is not None else 0
    pending = [c for c in range(count) if spare and c % (spare + 1)]
    futures = {}

    def top_up():
        while pending and len(futures) < spare:
            c = pending.pop(0)
            try:
                futures[c] = executor.submit(fn, *args_of(c))
            except executor.lost:
                pending.clear()

    try:
        for c in range(count):
            top_up()
            out, done = None, False
            if c in futures:
                try:
                    out, done = futures.pop(c).result(), True
                except executor.lost:
                    pending.clear()
            if not done:
                if c in pending:
                    pending.remove(c)
                out = run_here(c)
            yield out
    finally:
        if futures:
            executor.cancel(list(futures.values()))


class Executor:
    """What the per-frame and per-interval stages need of a pool of workers.

    ``submit(fn, *args, key=None)`` returns a future (``result()``, ``cancel()``); ``key``
    names the work by its content where that is known (the cache key), so a cluster runs work
    of one key once even when it is asked twice. ``slots`` is how many calls run at once (the
    stages keep about twice that many in flight). ``lost`` are the exceptions of ``result()``
    that mean the pool itself failed, after which the caller finishes in its own process.
    ``ships_state`` is False when ``submit`` may leave out what the pool's initializer gave
    every worker (:func:`process_pool`), True when every call must carry it.
    """

    lost: tuple = ()
    ships_state: bool = True

    @property
    def slots(self) -> int:
        raise NotImplementedError

    def submit(self, fn, *args, key=None):
        raise NotImplementedError

    def cancel(self, futures) -> None:
        for future in futures:
            future.cancel()

    def close(self) -> None:
        """Cancel what is still queued; the pool's owner decides whether it stops."""


class LocalExecutor(Executor):
    """A :func:`process_pool` as an :class:`Executor`; closing it shuts the pool down."""

    ships_state = False

    def __init__(self, pool: ProcessPoolExecutor):
        from concurrent.futures.process import BrokenProcessPool

        self._pool = pool
        self.lost = (BrokenProcessPool, pickle.PicklingError, EOFError, OSError, RuntimeError)

    @property
    def slots(self) -> int:
        return self._pool._max_workers

    def submit(self, fn, *args, key=None):
        return self._pool.submit(fn, *args)

    def close(self) -> None:
        stop_pool(self._pool)


def local_executor(jobs: int):
    """A :class:`LocalExecutor` over a spawn pool of ``jobs`` workers, or None where this
    platform cannot make one (the caller then runs its work in this process). The workers
    start on the first task, so a run that gives them none pays nothing."""
    try:
        return LocalExecutor(process_pool(jobs))
    except (OSError, ValueError, ImportError, NotImplementedError):
        return None


def _boot(globals_: dict) -> None:
    """In a worker: register the package, then run the pickled initializer."""
    import signal
    # Ctrl-C reaches the whole process group: the parent handles it (and stops the workers),
    # a worker must not print a KeyboardInterrupt traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if globals_.get("PACKAGE"):
        register_package(*globals_["PACKAGE"])
    initializer, initargs = pickle.loads(globals_["INIT"])
    if initializer is not None:
        initializer(*initargs)


if __name__ == "<run_path>":
    _boot(globals())
