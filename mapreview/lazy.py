"""Heavy third-party libraries loaded at first use, so that ``mapreview --help`` and ``mapreview
info`` start without them.

Every module imports the package's own modules at its top. The libraries that take tenths of
a second to load (gtsam, Open3D, numba, OpenCV, SciPy's spatial/optimize/stats, viser, tqdm…)
are bound at module level to a :class:`LazyModule`, which imports the real module when one of
its attributes is first read; type checkers see the real import::

    if TYPE_CHECKING:
        import gtsam
    else:
        gtsam = lazy_module("gtsam")

:func:`lazy_njit` does the same for numba's ``@njit``: numba is imported and the module's
kernels handed to it at the first call of one of them, not when the module is imported.

Why not :class:`importlib.util.LazyLoader` (or ``lazy_loader.load``, built on it): before
Python 3.12.3 a second thread reading an attribute while the module loads can find it empty
(CPython gh-114763), and the review app and Dask's workers use threads. A :class:`LazyModule`
never stands in ``sys.modules``; its first read runs a plain :func:`importlib.import_module`,
which the import system's per-module lock keeps safe across threads.

:func:`import_open3d` imports Open3D without its Plotly viewer (and Dash, Plotly and Werkzeug
with it) until that viewer is used.
"""

from __future__ import annotations

import functools
import importlib
import sys
import threading
import types
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])


class LazyModule(types.ModuleType):
    """Stands for the module ``name`` until an attribute is read: then the module is imported
    and the attribute read from it (and kept, so the next read is a plain lookup)."""

    def __getattr__(self, attr: str) -> Any:
        value = getattr(importlib.import_module(self.__name__), attr)
        self.__dict__[attr] = value
        return value

    def __repr__(self) -> str:
        return f"<lazy module {self.__name__!r}>"


def lazy_module(name: str) -> Any:
    """A :class:`LazyModule` for ``name`` (a dotted name imports that submodule)."""
    return LazyModule(name)


_COMPILE_LOCK = threading.Lock()


class LazyKernel:
    """A function that numba compiles (``numba.njit(**options)``) from its first call on.

    At the first call of any kernel of a module, numba is imported, every kernel of that module
    becomes a numba dispatcher and the module's names are bound to those dispatchers, so that
    kernels calling each other are compiled together, as ``@njit`` at import would have them.
    ``py_func`` is the Python function, as on a dispatcher."""

    def __init__(self, func: Callable[..., Any], options: dict[str, Any]) -> None:
        functools.update_wrapper(self, func)
        self.py_func = func
        self.options = options
        self.dispatcher: Callable[..., Any] | None = None

    def __call__(self, *args: Any) -> Any:
        dispatcher = self.dispatcher
        if dispatcher is None:
            dispatcher = self.compile()
        return dispatcher(*args)

    def compile(self) -> Callable[..., Any]:
        """The numba dispatcher of this kernel (made, with those of its module, on first use)."""
        with _COMPILE_LOCK:
            if self.dispatcher is None:
                numba = importlib.import_module("numba")
                names = self.py_func.__globals__
                for name, value in list(names.items()):
                    if isinstance(value, LazyKernel) and value.dispatcher is None:
                        value.dispatcher = numba.njit(**value.options)(value.py_func)
                        names[name] = value.dispatcher
            assert self.dispatcher is not None
            return self.dispatcher


def lazy_njit(**options: Any) -> Callable[[F], F]:
    """``@numba.njit(**options)``, applied at the function's first call (:class:`LazyKernel`)."""

    def wrap(func: F) -> F:
        return cast(F, LazyKernel(func, options))

    return wrap


# Open3D's package imports its Jupyter viewer (``open3d.visualization.draw_plotly``), which loads
# Plotly and Dash: about half of ``import open3d``'s CPU time, for a viewer this package never
# uses. :func:`import_open3d` puts a stand-in for that module in first; its three functions
# load the real module when one of them is called.
_O3D_PLOTLY = "open3d.visualization.draw_plotly"
_O3D_PLOTLY_NAMES = ("get_plotly_fig", "draw_plotly", "draw_plotly_server")
_O3D_LOCK = threading.Lock()


def _real_plotly_viewer() -> Any:
    """Open3D's own ``draw_plotly`` module, loaded in place of the stand-in."""
    with _O3D_LOCK:
        stub = sys.modules.get(_O3D_PLOTLY)
        if getattr(stub, "__mapreview_stub__", False):
            del sys.modules[_O3D_PLOTLY]
            try:
                real = importlib.import_module(_O3D_PLOTLY)
            except BaseException:
                sys.modules[_O3D_PLOTLY] = stub  # type: ignore[assignment]
                raise
            viz = importlib.import_module("open3d.visualization")
            for name in _O3D_PLOTLY_NAMES:  # the package's names, as its own import binds them
                setattr(viz, name, getattr(real, name))
        return sys.modules[_O3D_PLOTLY]


def _plotly_stand_in() -> types.ModuleType:
    stub = types.ModuleType(_O3D_PLOTLY, "stand-in for Open3D's Plotly viewer (mapreview.lazy.import_open3d)")
    stub.__dict__["__mapreview_stub__"] = True
    for name in _O3D_PLOTLY_NAMES:

        def forward(*args: Any, _name: str = name, **kwargs: Any) -> Any:
            return getattr(_real_plotly_viewer(), _name)(*args, **kwargs)

        forward.__name__ = name
        setattr(stub, name, forward)
    return stub


def import_open3d() -> Any:
    """``import open3d``, without its Plotly/Dash viewer loaded until one of its functions is
    called (the rest of Open3D as imported). An Open3D whose viewer module has other names is
    imported as it is."""
    module = sys.modules.get("open3d")
    if module is not None:
        return module
    with _O3D_LOCK:
        if "open3d" not in sys.modules and _O3D_PLOTLY not in sys.modules:
            sys.modules[_O3D_PLOTLY] = _plotly_stand_in()
    try:
        return importlib.import_module("open3d")
    except ImportError:
        with _O3D_LOCK:
            if getattr(sys.modules.get(_O3D_PLOTLY), "__mapreview_stub__", False):
                del sys.modules[_O3D_PLOTLY]
        return importlib.import_module("open3d")
