"""Sorting-cell layouts: where the arm, the pick point and the bins are.

Positions are 2-D (x, y) in the layout's own units; ``unit_m`` converts them to
metres. The arm base is always at (0, 0).

The seed paper's layout is kept in its own units: it names the plastic bin at
(10, 4) and the energy cost 0.8 x Euclidean distance from (0, 0). It gives no
other coordinates and no scale, so the other bins here are placed around the
arm at similar distances and the scale is 0.06 m per unit, which puts every
seed bin inside a Franka Panda's 0.855 m reach (plastic at 0.65 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from audit.core.errors import ConfigError

REVIEW = "review"


class LayoutClassesError(ConfigError):
    """The layout has no bin for some of the model's classes."""


#: The seed paper's energy cost per layout unit of Euclidean distance.
SEED_COST_PER_UNIT = 0.8
#: Default bin footprint, metres (square side).
BIN_SIDE_M = 0.14


@dataclass(frozen=True)
class Layout:
    """A cell: pick point, one bin per class and a manual-review bin.

    Attributes
    ----------
    name : str
    unit_m : float
        Metres per layout unit.
    pick : (x, y)
        Where items arrive (end of the conveyor), layout units.
    bins : dict of class -> (x, y)
        Bin centres, layout units. ``"review"`` is the manual-review bin.
    bin_side_m : float
        Square bin footprint, metres.
    """

    name: str
    unit_m: float
    pick: tuple[float, float]
    bins: dict[str, tuple[float, float]] = field(default_factory=dict)
    bin_side_m: float = BIN_SIDE_M

    def metres(self, xy) -> tuple[float, float]:
        return (xy[0] * self.unit_m, xy[1] * self.unit_m)

    def bins_m(self) -> dict[str, tuple[float, float]]:
        return {k: self.metres(v) for k, v in self.bins.items()}

    def with_assignment(self, assignment: dict[str, str], name: str) -> Layout:
        """A layout where class ``c`` uses the slot of ``assignment[c]`` in this one."""
        bins = {c: self.bins[slot] for c, slot in assignment.items()}
        bins[REVIEW] = self.bins[REVIEW]
        return Layout(name, self.unit_m, self.pick, bins, self.bin_side_m)

    def to_dict(self) -> dict:
        return {"name": self.name, "unit_m": self.unit_m, "pick": list(self.pick),
                "bins": {k: list(v) for k, v in self.bins.items()},
                "bins_m": {k: list(v) for k, v in self.bins_m().items()},
                "bin_side_m": self.bin_side_m}


SEED = Layout(
    name="seed",
    unit_m=0.06,
    pick=(9.0, -3.0),
    bins={
        "cardboard": (-3.0, 10.0),
        "glass": (3.0, 10.0),
        "metal": (8.0, 8.0),
        "paper": (-8.0, 7.0),
        "plastic": (10.0, 4.0),
        "trash": (6.0, -8.0),
        REVIEW: (-2.0, -10.0),
    },
)

LAYOUTS = {"seed": SEED}


def seed_proxy_energy(x: float, y: float) -> float:
    """The seed's energy proxy: 0.8 x Euclidean distance from (0, 0), in its units.

    >>> round(seed_proxy_energy(10, 4), 2)
    8.62
    """
    return SEED_COST_PER_UNIT * math.hypot(x, y)


def _number(value, positive: bool = False) -> float:
    import math

    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or (positive and value <= 0):
        raise ValueError(f"not a finite{' positive' if positive else ''} number: {value!r}")
    return float(value)


def _xy(value) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"not a pair [x, y]: {value!r}")
    return _number(value[0]), _number(value[1])


def layout_from_config(sim_cfg: dict, classes: list[str]) -> Layout:
    """The named layout, or ``[sim.custom]`` when ``layout = "custom"``; validated."""
    name = sim_cfg["layout"]
    if name == "custom":
        c = sim_cfg["custom"] or {}
        try:
            layout = Layout("custom", _number(c.get("unit_m", 1.0), True), _xy(c["pick"]),
                            {str(k): _xy(v) for k, v in c["bins"].items()},
                            _number(c.get("bin_side_m", BIN_SIDE_M), True))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"[sim.custom] needs pick = [x, y] and bins = {{class = [x, y], "
                              f"review = [x, y]}} ({exc})") from None
    elif name in LAYOUTS:
        layout = LAYOUTS[name]
    else:
        raise ConfigError(f"unknown layout; expected one of {sorted(LAYOUTS) + ['custom']}. "
                          f"Received `layout={name!r}`")
    return validate_layout(layout, classes)


def validate_layout(layout: Layout, classes: list[str]) -> Layout:
    """Every class and the review bin have a bin; no two bin footprints overlap."""
    missing = [c for c in [*classes, REVIEW] if c not in layout.bins]
    if missing:
        raise LayoutClassesError(f"layout {layout.name!r} has no bin for {missing}",
                                 "set [sim] layout = \"custom\" with bins for every class")
    names = list(layout.bins)
    pos = layout.bins_m()
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if (abs(pos[a][0] - pos[b][0]) < layout.bin_side_m
                    and abs(pos[a][1] - pos[b][1]) < layout.bin_side_m):
                raise ConfigError(f"layout {layout.name!r}: bins {a!r} and {b!r} overlap "
                                  f"(centres {pos[a]} and {pos[b]} m, side "
                                  f"{layout.bin_side_m} m)", "move one of them")
    return layout
