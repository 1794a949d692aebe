"""Scene layout helpers for hidden scripts: non-overlapping start positions and colour draws (pure Python)."""

from __future__ import annotations

import numpy as np

from collabvla.sim.catalogue import CATEGORIES

# The table area Panda-family objects start in, whole footprints inside (x0, x1, y0, y1; metres; the table top
# is z = 0, the robot base at x = -0.615). Small on purpose: the policy camera covers about 32 cm so that a 4 cm
# block spans ~8 px at 64x64, and all of this area is in view.
PANDA_REGION: tuple[float, float, float, float] = (-0.20, 0.10, -0.15, 0.15)
MAX_YAW_DEG = 12.0


class LayoutError(RuntimeError):
    """No non-overlapping layout found (too many or too large objects for the region)."""


def sample_poses(rng: np.random.Generator, categories: list[str], region=PANDA_REGION, gap: float = 0.02,
                 max_yaw_deg: float = MAX_YAW_DEG, attempts: int = 400) -> list[tuple[float, float, float]]:
    """Start poses (x, y, yaw) for objects of ``categories``, footprints inside ``region`` and not overlapping.

    Footprints are the axis-aligned boxes of the yawed objects (yaw drawn in +-``max_yaw_deg``), kept ``gap``
    apart; the largest objects are placed first, and the whole layout is redrawn if one finds no room.
    Deterministic given ``rng``'s state. Raises :class:`LayoutError` after ``attempts`` failed layouts.
    """
    for _ in range(attempts):
        poses = _try_layout(rng, categories, region, gap, max_yaw_deg, tries=100)
        if poses is not None:
            return poses
    raise LayoutError(f"no room for all of {categories} in region {region}")


def _try_layout(rng, categories, region, gap, max_yaw_deg, tries):
    x0, x1, y0, y1 = region
    order = sorted(range(len(categories)), key=lambda i: -CATEGORIES[categories[i]].footprint_radius)
    placed: dict[int, tuple[float, float, float, tuple[float, float]]] = {}
    for i in order:
        spec = CATEGORIES[categories[i]]
        for _ in range(tries):
            yaw = float(np.deg2rad(rng.uniform(-max_yaw_deg, max_yaw_deg)))
            fx, fy = spec.footprint(yaw)
            if x1 - x0 <= 2 * fx or y1 - y0 <= 2 * fy:
                continue
            x, y = float(rng.uniform(x0 + fx, x1 - fx)), float(rng.uniform(y0 + fy, y1 - fy))
            if all(abs(x - px) >= fx + f[0] + gap or abs(y - py) >= fy + f[1] + gap
                   for px, py, _, f in placed.values()):
                placed[i] = (x, y, yaw, (fx, fy))
                break
        else:
            return None
    return [placed[i][:3] for i in range(len(categories))]


def distinct_colours(rng: np.random.Generator, category: str, k: int, exclude: tuple[str, ...] = ()) -> list[str]:
    """``k`` different colours a ``category`` may take, none in ``exclude``."""
    options = [c for c in CATEGORIES[category].colours if c not in exclude]
    if k > len(options):
        raise ValueError(f"category {category!r} has only {len(options)} colours besides {exclude}, need {k}")
    return [options[i] for i in rng.choice(len(options), size=k, replace=False)]


def join_names(names: list[str], conj: str = "or") -> str:
    """'a', 'a or b', 'a, b or c' (for questions; ``conj="and"``: 'a, b and c')."""
    if len(names) <= 1:
        return "".join(names)
    return ", ".join(names[:-1]) + f" {conj} " + names[-1]
