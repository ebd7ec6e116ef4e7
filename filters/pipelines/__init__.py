"""Ready pipelines (JSON) for `meshparam run`."""
