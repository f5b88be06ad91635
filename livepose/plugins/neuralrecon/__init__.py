"""The `neuralrecon` method plugin (not implemented yet: registers nothing)."""

from livepose import hookimpl


@hookimpl
def register_methods():
    return []
