# What a type checker sees of the package root (the package is typed: py.typed). At run time
# __init__.py serves these names lazily from chatterfree.api through __getattr__, which a type
# checker would read as Any; this stub gives their real types without a run-time (or layer
# contract) import of the API from the root. tests/unit/test_typed_root.py keeps it in step.
from chatterfree.api import (
    ENGINES,
    Result,
    RunTrace,
    Scenario,
    ScenarioError,
    UserLawError,
    UserLawProtocol,
    VectorizedUnsupported,
    implicit_feedback,
    load,
    open_log,
    run,
)

__version__: str
__all__ = ["__version__", "ENGINES", "load", "run", "open_log", "Result", "RunTrace", "Scenario", "ScenarioError", "UserLawError",
           "VectorizedUnsupported", "UserLawProtocol", "implicit_feedback"]
