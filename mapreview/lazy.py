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

:func:`defer_open3d_plotly` keeps ``import open3d`` from loading Open3D's Plotly viewer (and
Dash, Plotly and Werkzeug with it) until that viewer is used.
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


#: Open3D's Plotly viewer: ``open3d.visualization`` imports it at its own import for these three
#: functions, and with it Dash, Plotly and Werkzeug — about 0.2 s of CPU, 40 % of ``import
#: open3d``, for a viewer the package never opens.
_O3D_PLOTLY = "open3d.visualization.draw_plotly"
_O3D_PLOTLY_NAMES = ("get_plotly_fig", "draw_plotly", "draw_plotly_server")
_O3D_PLOTLY_LOCK = threading.Lock()


class _DeferredPlotlyViewer(types.ModuleType):
    """Stands in ``sys.modules`` for Open3D's Plotly viewer until it is used: its three functions
    load the real module and call it; any other public name read loads it too."""

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):  # the import system's probes (``__path__``…) load nothing
            raise AttributeError(attr)
        return getattr(_open3d_plotly(), attr)


def _open3d_plotly() -> types.ModuleType:
    """The real Open3D Plotly viewer, imported in place of the stand-in, its functions bound
    again on ``open3d.visualization`` (a submodule import binds the module over the function
    ``draw_plotly`` of the same name)."""
    with _O3D_PLOTLY_LOCK:
        if isinstance(sys.modules.get(_O3D_PLOTLY), _DeferredPlotlyViewer):
            del sys.modules[_O3D_PLOTLY]
        real = importlib.import_module(_O3D_PLOTLY)
        visualization = sys.modules.get("open3d.visualization")
        if visualization is not None:
            for name in _O3D_PLOTLY_NAMES:
                setattr(visualization, name, getattr(real, name))
        return real


def _plotly_function(name: str) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        return getattr(_open3d_plotly(), name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    return call


def defer_open3d_plotly() -> None:
    """Let a later ``import open3d`` skip its Plotly viewer: a stand-in for
    ``open3d.visualization.draw_plotly`` whose functions import the real one at their first
    call (nothing is done once Open3D or the viewer is imported)."""
    with _O3D_PLOTLY_LOCK:
        if "open3d" in sys.modules or _O3D_PLOTLY in sys.modules:
            return
        stand_in = _DeferredPlotlyViewer(_O3D_PLOTLY, "Open3D's Plotly viewer, imported at first use")
        for name in _O3D_PLOTLY_NAMES:
            setattr(stand_in, name, _plotly_function(name))
        sys.modules.setdefault(_O3D_PLOTLY, stand_in)  # a thread importing Open3D meanwhile keeps its own
