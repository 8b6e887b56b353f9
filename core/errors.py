"""Errors that ReebRig reports to users, each with the exit status of the batch contract.

Every message is one line that names the file or option and the problem
(DESIGN.md, "Batch command"): 2 for bad input or usage, 3 when the data cannot
give a structure, 1 for an internal error.
"""


class ReebRigError(Exception):
    """Base of the errors shown to users as one line; exit status 1."""

    exit_status = 1


class InputError(ReebRigError):
    """Bad input or usage: a missing file, a corrupt mesh, an empty silhouette; exit status 2."""

    exit_status = 2


class StructureError(ReebRigError):
    """The data cannot give a kinematic structure (e.g. no coherent interval); exit status 3."""

    exit_status = 3


class Cancelled(ReebRigError):
    """The user cancelled a running job; nothing was written."""

    exit_status = 1
