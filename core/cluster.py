"""ReebRig's per-frame and per-interval work on a ``dask.distributed`` cluster.

``connect("tcp://HOST:PORT")`` returns a :class:`DaskExecutor`, the cluster as a
:class:`core.workers.Executor`. Workers are started with the ordinary ``dask worker`` command
on machines that have ReebRig's requirements installed (``pip install -r requirements.txt``);
ReebRig's own code comes from the client: :class:`ShipPackage`, a worker plugin, carries the
package's source (a zip of ``__init__.py``, ``blender_manifest.toml`` and ``core/``), unpacks it
into each worker's local directory and registers it under the client's package name
(``reebrig``, or ``bl_ext.<repo>.reebrig`` inside Blender) by ``core/workers.py``'s own
bootstrap, the one the local spawn pool runs. So every worker runs exactly the client's code,
and ReebRig's exceptions (``InputError``...) travel back as themselves.

The plugin has to unpickle on a worker that does not have the package yet, so its class is sent
by value (``cloudpickle.register_pickle_by_value`` on this module only): nothing it does may
refer to the rest of the package. The scheduler unpickles the tasks it is given and has no
ReebRig either, so each call goes as bytes whose unpickling on a worker makes the call
(:class:`_Call`). One ReebRig version at a time per cluster: a client with other sources
replaces the workers' copy. A worker that dies has its tasks re-run on the others by the
scheduler (``distributed.scheduler.allowed-failures`` times, then ``KilledWorker``); tasks that
raise are not retried, since a bad frame stays bad.

This module imports ``distributed`` at its top: only the batch command's ``--scheduler`` path
imports it, so the extension runs without Dask.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import pickle
import sys
import time
import zipfile

import cloudpickle
from distributed import Client
from distributed.diagnostics.plugin import WorkerPlugin

from .workers import Executor

_log = logging.getLogger(__name__)

#: What a worker needs of the package: the package's ``__init__`` (which imports no bpy at its
#: top) and ``core``; ``operators`` and ``panels`` are Blender's side.
SHIPPED = ("__init__.py", "blender_manifest.toml", "core")

#: Seconds between two looks at the cluster's size (workers may join or leave during a run).
SLOTS_REFRESH_SECONDS = 5.0


def package_zip(folder: str) -> bytes:
    """The package's shipped files (:data:`SHIPPED`, Python sources and data, no caches) as a
    zip, in a fixed order so that one source tree always gives the same bytes."""
    buffer = io.BytesIO()
    entries = []
    for name in SHIPPED:
        path = os.path.join(folder, name)
        if os.path.isfile(path):
            entries.append(name)
        for root, dirs, files in os.walk(path):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            entries += [os.path.relpath(os.path.join(root, f), folder) for f in sorted(files)
                        if not f.endswith((".pyc", ".pyo"))]
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for entry in entries:
            info = zipfile.ZipInfo(entry.replace(os.sep, "/"), date_time=(1980, 1, 1, 0, 0, 0))
            with open(os.path.join(folder, entry), "rb") as fh:
                zf.writestr(info, fh.read(), zipfile.ZIP_DEFLATED)
    return buffer.getvalue()


class ShipPackage(WorkerPlugin):
    """Worker plugin: unpack the client's package and import it under the client's name.

    Parameters
    ----------
    package : str
        The package's name in the client (``reebrig``, ``bl_ext.user_default.reebrig``).
    payload : bytes
        :func:`package_zip` of its folder.
    """

    def __init__(self, package: str, payload: bytes):
        self.package = package
        self.payload = payload
        self.digest = hashlib.sha256(payload).hexdigest()[:16]
        self.name = f"reebrig-package-{self.digest}"

    def setup(self, worker):
        import pickle
        import runpy

        if self.package in sys.modules:
            if getattr(sys.modules[self.package], "__reebrig_digest__", None) == self.digest:
                return
            # Another client's sources (an older version): this client's replace them.
            logging.getLogger("distributed.worker").warning(
                "%s: replacing the sources of an earlier client with this one's", self.package)
            for name in [m for m in sys.modules
                         if m == self.package or m.startswith(self.package + ".")]:
                del sys.modules[name]
        folder = os.path.join(worker.local_directory, self.name, self.package.rpartition(".")[2])
        if not os.path.isfile(os.path.join(folder, "core", "workers.py")):
            tmp = f"{folder}.{os.getpid()}.tmp"
            with zipfile.ZipFile(io.BytesIO(self.payload)) as zf:
                zf.extractall(tmp)
            try:
                os.replace(tmp, folder)
            except OSError:  # another process of this worker unpacked it first
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
        # core/workers.py run by path registers the package (and imports nothing else).
        runpy.run_path(os.path.join(folder, "core", "workers.py"),
                       {"PACKAGE": (self.package, folder), "INIT": pickle.dumps((None, ()))},
                       run_name="<run_path>")
        sys.modules[self.package].__reebrig_digest__ = self.digest


class _Call:
    """``fn(*args)`` as a pickle whose unpickling makes the call (``__reduce__``), so a task
    is ``pickle.loads(bytes)``: the scheduler sees only the standard library."""

    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


class DaskExecutor(Executor):
    """A ``distributed.Client`` as a :class:`core.workers.Executor`.

    Closing it cancels nothing the caller did not cancel and leaves the client open: its owner
    (:func:`connect`'s caller) closes that.
    """

    lost = ()
    ships_state = True

    def __init__(self, client: Client):
        self.client = client
        self._slots = (0, -SLOTS_REFRESH_SECONDS)

    @property
    def slots(self) -> int:
        """Threads of the cluster's workers (looked up again every few seconds)."""
        count, when = self._slots
        now = time.monotonic()
        if now - when >= SLOTS_REFRESH_SECONDS:
            count = sum(self.client.nthreads().values())
            self._slots = (count, now)
        return max(1, count)

    def submit(self, fn, *args, key=None):
        # The scheduler unpickles every task it is given, and it has no ReebRig: the call
        # travels as bytes that only a worker (with the package registered) unpickles.
        call = pickle.dumps(_Call(fn, args), protocol=pickle.HIGHEST_PROTOCOL)
        if key is None:
            return self.client.submit(pickle.loads, call, pure=False)
        return self.client.submit(pickle.loads, call, key=key)

    def cancel(self, futures) -> None:
        if futures:
            self.client.cancel(list(futures))


def package_of(module_name: str) -> tuple[str, str] | None:
    """(name, folder) of the package that holds ``core`` for a module of it; None when ``core``
    is top-level (tests, benchmarks: the workers' ``sys.path`` must then find it)."""
    root = module_name.rpartition(".core.")[0]
    if not root:
        return None
    return root, os.path.dirname(os.path.abspath(sys.modules[root].__file__))


def attach(client: Client) -> DaskExecutor:
    """Make the client's workers (present and future) import ReebRig, as an executor."""
    package = package_of(__name__)
    if package is not None:
        cloudpickle.register_pickle_by_value(sys.modules[__name__])
        client.register_plugin(ShipPackage(package[0], package_zip(package[1])))
    return DaskExecutor(client)


def connect(address: str, timeout: float = 20.0) -> DaskExecutor:
    """A client of the scheduler at ``address`` with ReebRig shipped to its workers.

    Raises OSError (including TimeoutError) when the scheduler cannot be reached.
    """
    client = Client(address, timeout=timeout, set_as_default=False)
    try:
        return attach(client)
    except BaseException:
        client.close()
        raise
