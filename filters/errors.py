"""Errors of the filter layer, all in the :class:`~meshparam.errors.MeshParamError` family.

Each carries the exit code of the command-line contract (DESIGN.md section 1): a filter or a
parameter that does not exist, or a value of the wrong type or out of range, is a usage error (2); a
mesh that does not meet a filter's preconditions, or that repair cannot make valid, is an input
rejected (3).
"""
from __future__ import annotations

from meshparam.errors import MeshParamError, MeshValidationError, ParameterError

__all__ = ["FilterError", "FilterNameConflictError", "FilterParameterError", "FilterPreconditionError", "NativeFilterError",
           "PipelineError", "UnknownFilterError", "UnrepairableMeshError"]


class FilterError(MeshParamError):
    """Base class of the usage errors of the filter layer (exit code 2)."""

    exit_code = 2


class UnknownFilterError(FilterError):
    """No filter of that name. ``valid`` lists every name, the closest matches first.

    Attributes
    ----------
    name : str
        The name asked for.
    valid : list of str
        Registered names, most similar first.
    """

    def __init__(self, name: str, valid: list[str], *, hint: str = ""):
        self.name = name
        self.valid = list(valid)
        message = f"unknown filter {name!r}{hint}; valid filters (closest first): {', '.join(self.valid)}"
        super().__init__(message)


class FilterParameterError(FilterError, ParameterError):
    """A parameter that the filter does not have, or a value of the wrong type or out of range.

    Also a :class:`meshparam.errors.ParameterError`, as the API's and the command line's violations are
    (``option`` is the parameter, ``expected`` the detail).

    Attributes
    ----------
    filter : str
        Name of the filter.
    parameter : str
        Name of the parameter (as given).
    """

    def __init__(self, filter: str, parameter: str, detail: str):  # noqa: A002 - the filter's name
        self.filter = filter
        self.parameter = parameter
        self.detail = detail
        self.option, self.value, self.expected = parameter, None, detail
        MeshParamError.__init__(self, f"{filter}: parameter {parameter!r}: {detail}")


class FilterNameConflictError(FilterError):
    """A filter name that pymeshlab (or the target class) already has: registering or installing it
    would shadow a native filter."""


class PipelineError(FilterError):
    """A pipeline file that cannot run: unreadable, malformed, or naming an unknown filter or parameter
    (the message names the file, the step and what is wrong)."""


class FilterPreconditionError(MeshValidationError):
    """The current mesh does not meet a filter's declared precondition (exit code 3).

    Attributes
    ----------
    filter : str
        Name of the filter.
    precondition : str
        The precondition, in words (e.g. ``"current mesh is a closed genus-0 surface"``).
    mesh, defect, detail, defects
        As in :class:`~meshparam.errors.MeshValidationError`: the mesh's label and what is wrong with it.
    """

    def __init__(self, filter: str, precondition: str, mesh: str, defect: str, detail: str, *,  # noqa: A002
                 defects=None, reason: str | None = None):
        self.filter = filter
        self.precondition = precondition
        self.mesh = mesh
        self.defect = defect
        self.detail = detail
        self.defects = list(defects) if defects else [(defect, detail)]
        text = reason if reason is not None else MeshValidationError(mesh, defect, detail, defects=defects).args[0]
        MeshParamError.__init__(self, f"{filter}: precondition not met ({precondition}): {text}")


class UnrepairableMeshError(MeshValidationError):
    """Repair ran but the mesh is still not a valid input, and the message says why repair cannot fix
    it (e.g. ``"genus 4 is topology, not a defect: cannot become genus 0 by repair"``); exit code 3."""

    def __init__(self, mesh: str, defect: str, detail: str, *, defects=None, why: str):
        self.why = why
        MeshValidationError.__init__(self, mesh, defect, detail, defects=defects)
        self.args = (f"{self.args[0]} -- {why}",)


class NativeFilterError(MeshParamError):
    """A native pymeshlab filter failed on the mesh during a pipeline (exit code 3: pymeshlab refuses
    the input, e.g. a filter that needs a manifold mesh); the message names the step and pymeshlab's reason."""

    exit_code = 3
