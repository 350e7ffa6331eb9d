"""Charts a check asks for, by name: a check's report context says which chart and from
which numbers, and ``reports`` draws it (``reports.charts``). So no check imports
presentation code, and the numbers a chart shows are the ones the context carries.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class ChartRequest:
    """``reports.charts.<name>(*args, **kwargs)``, drawn when the report is built."""

    name: str
    args: tuple = ()
    kwargs: dict[str, Any] = field(default_factory=dict)


def chart(name: str, *args, **kwargs) -> ChartRequest:
    """A request for the chart ``name`` of :mod:`reports.charts` with these arguments."""
    return ChartRequest(name, args, kwargs)
