"""How real items vary: mass per class as a distribution, the pick point within a zone.

Every plastic bottle weighing exactly 30 g and lying on exactly one point gives
energy and cycle-time figures without spread. Here each item gets a mass and a
pick offset drawn from the audit's seed and the item's id (the same item gets
the same draws in any order or part of the stream).

Masses are log-normal per class (median, geometric spread), clipped to
[MIN_MASS, MAX_MASS]. The medians are the replay's earlier constants; the
spreads come from typical packaging weights:

- cardboard 0.15 kg, sigma 0.6: a flattened cereal box ~50 g to a shipping box
  ~0.5 kg;
- glass 0.35 kg, sigma 0.35: a 250 ml jar ~0.2 kg to a 750 ml wine bottle ~0.5 kg;
- metal 0.05 kg, sigma 0.5: an aluminium can ~14 g to a steel food tin ~0.1 kg;
- paper 0.04 kg, sigma 0.6: a sheet bundle ~10 g to a newspaper ~0.2 kg;
- plastic 0.03 kg, sigma 0.6: a 500 ml PET bottle ~10-25 g to a detergent
  bottle ~0.1 kg;
- trash 0.10 kg, sigma 0.8: anything.

The pick zone is the stretch of conveyor the arm picks from: PICK_ZONE_M
(along x, across y) centred on the layout's pick point, offsets uniform in it.

For the distinct-cycle replay masses are put in log-spaced buckets
(MASS_BUCKETS); a bucket's cycle is measured at its geometric centre.
"""

from __future__ import annotations

import numpy as np

MASS_MEDIAN_KG = {"cardboard": 0.15, "glass": 0.35, "metal": 0.05, "paper": 0.04,
                  "plastic": 0.03, "trash": 0.10}
MASS_LOG_SD = {"cardboard": 0.6, "glass": 0.35, "metal": 0.5, "paper": 0.6, "plastic": 0.6,
               "trash": 0.8}
DEFAULT_MEDIAN, DEFAULT_LOG_SD = 0.10, 0.8
MIN_MASS, MAX_MASS = 0.005, 2.0
#: Conveyor pick zone, metres: (along x, across y).
PICK_ZONE_M = (0.12, 0.08)
#: Edges of the mass buckets, kg (4 per decade).
MASS_BUCKETS = np.geomspace(MIN_MASS, MAX_MASS, 12)
#: Quantile of a class's mass distribution the safety check replays as "the heaviest item".
EXTREME_QUANTILE = 0.999


def _uniforms(keys: np.ndarray, seed: int, stream: int) -> np.ndarray:
    from audit.core.accumulators import mix

    h = mix(np.asarray(keys, np.uint64), seed, stream)
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53


def class_mass(cls: str, u: np.ndarray) -> np.ndarray:
    """Masses (kg) of items of class ``cls`` at uniform quantiles ``u``."""
    from scipy.special import ndtri

    median = MASS_MEDIAN_KG.get(cls, DEFAULT_MEDIAN)
    sd = MASS_LOG_SD.get(cls, DEFAULT_LOG_SD)
    return np.clip(median * np.exp(sd * ndtri(u)), MIN_MASS, MAX_MASS)


def extreme_mass(cls: str) -> float:
    """The heaviest item of a class the safety check covers (its 99.9th percentile)."""
    return float(class_mass(cls, np.array([EXTREME_QUANTILE]))[0])


def draws(keys: np.ndarray, classes: list[str], seed: int, vary: bool
          ) -> tuple[np.ndarray, np.ndarray]:
    """Each item's mass (kg, shape (n,)) and pick offset (m, shape (n, 2)).

    ``classes`` is each item's true class. Without ``vary`` every item has its
    class's median mass and no offset (the replay before item variation).
    """
    n = len(keys)
    if not vary:
        return (np.array([MASS_MEDIAN_KG.get(c, DEFAULT_MEDIAN) for c in classes]),
                np.zeros((n, 2)))
    u = _uniforms(keys, seed, 1)
    mass = np.empty(n)
    for cls in set(classes):
        m = np.array([c == cls for c in classes])
        mass[m] = class_mass(cls, u[m])
    offsets = np.stack([(_uniforms(keys, seed, 2) - 0.5) * PICK_ZONE_M[0],
                        (_uniforms(keys, seed, 3) - 0.5) * PICK_ZONE_M[1]], axis=1)
    return mass, offsets


def bucket_of(mass: np.ndarray) -> np.ndarray:
    """The mass bucket of each mass, shape (n,)."""
    return np.clip(np.searchsorted(MASS_BUCKETS, mass, side="right") - 1, 0,
                   len(MASS_BUCKETS) - 2)


def bucket_mass(bucket: int) -> float:
    """The mass a bucket's cycle is measured at: its geometric centre, kg."""
    return float(np.sqrt(MASS_BUCKETS[bucket] * MASS_BUCKETS[bucket + 1]))


def farthest_corner(pick_m: tuple[float, float], target_m: tuple[float, float]
                    ) -> tuple[float, float]:
    """The pick-zone corner offset farthest from ``target_m``."""
    corners = [(sx * PICK_ZONE_M[0] / 2, sy * PICK_ZONE_M[1] / 2)
               for sx in (-1, 1) for sy in (-1, 1)]
    return max(corners, key=lambda c: (pick_m[0] + c[0] - target_m[0]) ** 2
               + (pick_m[1] + c[1] - target_m[1]) ** 2)
