"""The errors of a batch that cannot start, with their exit codes."""


class BatchUsageError(ValueError):
    """A batch that cannot start: no inputs, an unknown job, a bad option, colliding outputs (exit 2)."""

    exit_code = 2


class BatchEngineError(RuntimeError):
    """The Dask engine is missing or its scheduler cannot be reached (exit 4)."""

    exit_code = 4
