"""chatterfree: distributed, chatter-free formation control of unicycle robots, co-simulated over Zenoh.

The distribution is split over one source folder per layer (``consensus/``, ``transport/``,
``runtime/``, ``world/``, ``agents/``, ``recorder/``, ``drawing/``, ``orchestrator/`` and
``api/``, which holds this package root), each holding one part of the ``chatterfree``
package. In a wheel they are one directory; in a source checkout ``extend_path`` joins them,
in place, so that import machinery and tools that read ``__spec__`` see every part.
"""

import pkgutil as _pkgutil
from typing import Any as _Any

__path__[:] = _pkgutil.extend_path(__path__, __name__)

# The Python API (chatterfree/api.py), imported on first use so that ``import chatterfree``
# (and every role process) stays free of it: chatterfree.load, chatterfree.run, ...
__all__ = ["__version__", "ENGINES", "load", "run", "open_log", "Result", "RunTrace", "Scenario", "ScenarioError", "UserLawError",
           "VectorizedUnsupported", "UserLawProtocol", "implicit_feedback"]
_API = frozenset(__all__[1:])


def __getattr__(name: str) -> _Any:
    # importlib.metadata costs tens of milliseconds: every role process would pay them at start-up
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("chatterfree")
        except PackageNotFoundError:  # a source tree that was never installed
            return "0.0.0+unknown"
    if name in _API:
        # by name, not `from . import api`: the root package (which every role imports for
        # __version__) must not depend on the API's modules, in the layer contract either
        from importlib import import_module

        return getattr(import_module("chatterfree.api"), name)
    raise AttributeError(f"module 'chatterfree' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
