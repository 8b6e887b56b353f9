"""An executor whose workers are gone, for the tests of work that falls back to the main process."""

from types import SimpleNamespace


class LostExecutor:
    """An executor whose workers are gone: every result raises its ``lost`` error."""
    lost = (RuntimeError,)
    slots = 1

    def __init__(self):
        self.submitted = 0

    def submit(self, fn, *args, key=None):
        self.submitted += 1
        return SimpleNamespace(result=lambda: (_ for _ in ()).throw(RuntimeError("gone")),
                               cancel=lambda: None)

    def cancel(self, futures):
        pass
