"""Small helpers between the review app and viser's widgets (typed, so the app is checked
strictly)."""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

import plotly.graph_objects as go

if TYPE_CHECKING:
    import viser

    # the base of every input (buttons and progress bars too); viser exports no name for it
    from viser._gui_handles import _GuiInputHandle

T = TypeVar("T")


def set_value(handle: _GuiInputHandle[T], value: T) -> None:
    """Set an input's value (sent to every browser that shows it).

    viser 1.1.1 defines the ``value`` setter apart from its getter, which mypy reads as a
    read-only property; this is the one place that says so."""
    handle.value = value  # type: ignore[misc]


def set_figure(handle: viser.GuiPlotlyHandle, fig: go.Figure, *, show: bool = True) -> None:
    """Give a plot its figure (and show it), with the panel's aspect in the figure's
    ``layout.meta``: the page script (mapreview.web.page) re-lays out a plot whose height does
    not match it — viser drew a figure that arrived while its tab was hidden at Plotly's
    default 450 px height until the tab was opened again."""
    meta = fig.layout.meta if isinstance(fig.layout.meta, dict) else {}
    fig.update_layout(meta={**meta, "aspect": float(handle.aspect)})
    handle.figure = fig
    if show:
        handle.visible = True


def client_name(client: viser.ClientHandle | None) -> str:
    """Who made a decision, as the history records it (the browser's viser client id)."""
    return str(client.client_id) if client is not None else ""
