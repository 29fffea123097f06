"""One look for every figure: the Okabe-Ito palette, a style per method, legends off the data.

It sits in the lowest layers (it imports nothing of ualpr, and matplotlib only through the axes
and figures it is handed) so the report's and the route's figures (`ualpr.report`,
`ualpr.localize`) and the world previews (`ualpr.data.synthetic`) share it.

A method keeps its colour and marker in every figure a process draws: the first name seen takes
slot 0, the next slot 1, and so on (the report draws its methods in the config's order, so the
baseline is black and solid). Colour is `slot % 16` (Okabe-Ito's seven, then nine of Paul
Tol's that differ from them), so the first 16 names never share a colour, in a panel or
anywhere; marker is `slot % 9`, so (colour, marker) differs for the first 144; the line style
is solid for slot 0 and one of five dash patterns after it. Text is at least `MIN_TEXT_PT` and
a figure at most `MAX_WIDTH_IN` wide, so on a page 800 px wide no text is under 8 pt.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

# Okabe & Ito (2008), "Color Universal Design": distinguishable with every common form of
# colour blindness and in greyscale print.
OKABE_ITO = {
    "black": "#000000", "orange": "#E69F00", "sky blue": "#56B4E9", "bluish green": "#009E73",
    "yellow": "#F0E442", "blue": "#0072B2", "vermillion": "#D55E00", "reddish purple": "#CC79A7",
}
# Paul Tol's muted and bright schemes, less those too close to an Okabe-Ito colour.
TOL = ("#882255", "#999933", "#332288", "#CC6677", "#44AA99", "#AA3377", "#117733", "#66CCEE",
       "#BBBBBB")
# The cycle leaves yellow out: a thin yellow line on white is hard to see.
CYCLE = tuple(OKABE_ITO[c] for c in ("black", "orange", "sky blue", "bluish green", "blue",
                                     "vermillion", "reddish purple")) + TOL
MAX_CURVES = 6  # curves in one panel: the paper's five methods and the best one beyond them
# Shown at 800 CSS px (96 per inch), a figure W inches wide scales its text by 800 / (96 W):
# 9-pt text in a figure at most 9 inches wide is never under 8 pt.
MIN_TEXT_PT = 9.0
MAX_WIDTH_IN = 9.0
TEXT = {"font.size": MIN_TEXT_PT, "axes.titlesize": MIN_TEXT_PT + 1, "axes.labelsize": MIN_TEXT_PT,
        "xtick.labelsize": MIN_TEXT_PT, "ytick.labelsize": MIN_TEXT_PT,
        "legend.fontsize": MIN_TEXT_PT, "figure.titlesize": MIN_TEXT_PT + 2}
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h")
DASHES: tuple[Any, ...] = ((0, (6, 2)), (0, (1, 1.5)), (0, (6, 2, 1, 2)), (0, (3, 1.5)),
                           (0, (8, 2, 1, 2, 1, 2)))
REFERENCE = "0.55"  # reference curves (oracle, random) and context (the route, the map): grey
# Outcomes of a decision, the same in the report's route map and the deployment route figure.
OUTCOME = {"right": OKABE_ITO["bluish green"], "wrong": OKABE_ITO["vermillion"],
           "missed": OKABE_ITO["orange"], "rejected": OKABE_ITO["blue"], "none": "0.75"}

_SLOTS: dict[str, int] = {}


@dataclass(frozen=True)
class Style:
    """How one method (or one category) is drawn."""

    color: str
    marker: str
    linestyle: Any

    def curve(self) -> dict[str, Any]:
        """`Axes.plot` keywords for a method's curve where coinciding curves are merged."""
        return {"color": self.color, "marker": self.marker, "linestyle": self.linestyle,
                "linewidth": 1.8, "markersize": 5.5, "markerfacecolor": self.color,
                "zorder": 2}

    def line(self, rank: int = 0) -> dict[str, Any]:
        """`Axes.plot` keywords for the `rank`-th curve drawn in an axes: the first thick with
        filled markers, later ones thinner with hollow markers (identical curves stay visible)."""
        return {"color": self.color, "marker": self.marker, "linestyle": self.linestyle,
                "linewidth": max(2.8 - 0.35 * rank, 1.0),
                "markersize": max(7.0 - 0.5 * rank, 3.5),
                "markerfacecolor": self.color if rank == 0 else "none",
                "markeredgewidth": 1.0, "zorder": 2 + 0.01 * rank}


def style_of_slot(slot: int) -> Style:
    """The style of a slot; a distinct colour for slots 0..15, (colour, marker) for 0..143."""
    return Style(CYCLE[slot % len(CYCLE)], MARKERS[slot % len(MARKERS)],
                 "-" if slot == 0 else DASHES[(slot - 1) % len(DASHES)])


def method_style(name: str) -> Style:
    """The style of a method, the same in every figure of this process (first seen, slot 0)."""
    if name not in _SLOTS:
        _SLOTS[name] = len(_SLOTS)
    return style_of_slot(_SLOTS[name])


def category_styles(names: Iterable[str]) -> dict[str, Style]:
    """Styles for things that are not methods (test sets, networks, runs): by position."""
    return {name: style_of_slot(i) for i, name in enumerate(dict.fromkeys(names))}


def plain_axes(ax: Any) -> None:
    """No '1e6' / '+5.735e6' offsets or scientific notation on the tick labels."""
    ax.ticklabel_format(axis="both", style="plain", useOffset=False)


def legend_right(ax: Any, **kwargs: Any) -> Any:
    """The axes' legend outside it, to the right, so it never covers data."""
    opts = {"loc": "upper left", "bbox_to_anchor": (1.02, 1.0), "borderaxespad": 0.0,
            "frameon": False}
    return ax.legend(**{**opts, **kwargs})


def figure_legend(fig: Any, axes: Sequence[Any], **kwargs: Any) -> Any:
    """One legend for all panels, under the whole figure (a legend beside it would widen it);
    labels shared by several panels appear once. None when nothing is labelled."""
    handles: dict[str, Any] = {}
    for ax in axes:
        if not ax.get_visible():
            continue
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    if not handles:
        return None
    opts = {"loc": "upper center", "bbox_to_anchor": (0.5, 0.0), "frameon": False,
            "ncol": min(3, len(handles))}
    return fig.legend(list(handles.values()), list(handles), **{**opts, **kwargs})
