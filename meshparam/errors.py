"""Exception family of meshparam.

Every error raised on purpose by the library derives from :class:`MeshParamError`
(a :class:`ValueError`), and carries the exit code the command line maps it to.
"""
from __future__ import annotations


class MeshParamError(ValueError):
    """Base class of all meshparam errors. ``exit_code`` is what the CLI returns."""

    exit_code = 1


class MeshValidationError(MeshParamError):
    """The input mesh is rejected: the message names the mesh, the defect and the measured value.

    Attributes
    ----------
    mesh : str
        Name of the mesh (file name or ``"mesh"`` for arrays).
    defect : str
        Short machine-readable name of the defect (e.g. ``"genus"``, ``"open_boundary"``).
    detail : str
        Human-readable description of the primary defect, with the measured value.
    defects : list of (str, str)
        Every defect found, as ``(defect, detail)`` pairs, the primary one first. Defaults to
        ``[(defect, detail)]``; the message lists the others after ``"; also: "``.
    """

    exit_code = 3

    def __init__(self, mesh: str, defect: str, detail: str, *, defects=None):
        self.mesh = mesh
        self.defect = defect
        self.detail = detail
        self.defects = list(defects) if defects else [(defect, detail)]
        message = f"{mesh}: {defect}: {detail}"
        others = [f"{d}: {t}" for d, t in self.defects if (d, t) != (defect, detail)]
        if others:
            message += "; also: " + "; ".join(others)
        super().__init__(message)

    def __reduce__(self):
        # the constructor's arguments are not ``self.args``: rebuild from the attributes (pickling,
        # multiprocessing)
        return _restore_error, (type(self), self.args, self.__dict__)


def _restore_error(cls, args, state):
    err = Exception.__new__(cls)
    err.args = args
    err.__dict__.update(state)
    return err


class MeshReadError(MeshValidationError):
    """The file could not be read as a mesh (missing, unreadable, unknown format)."""

    def __init__(self, mesh: str, detail: str):
        super().__init__(mesh, "unreadable", detail)


class NumericalError(MeshParamError):
    """A solve became singular or produced non-finite values."""

    exit_code = 1


class NotRepresentableError(NumericalError):
    """The map the input asks for cannot be stored in double precision (exit code 3).

    A conformal map of a long tube (a small intestine, an octopus's tentacles) shrinks its far end by
    a factor below what a float64 coordinate on the unit sphere resolves, so no fold-free conformal
    map exists in floating point; the message gives the measured extent.
    """

    exit_code = 3


class BackendUnavailableError(MeshParamError):
    """A requested backend (e.g. OpenCL, CHOLMOD) is not installed or has no usable device."""

    exit_code = 4


class ParameterError(MeshParamError):
    """An option's value is outside its valid range: the message names the option, the value and the range."""

    exit_code = 2

    def __init__(self, option: str, value, expected: str):
        self.option = option
        self.value = value
        self.expected = expected
        super().__init__(f"{option}={value!r}: expected {expected}")

    def __reduce__(self):
        return _restore_error, (type(self), self.args, self.__dict__)
