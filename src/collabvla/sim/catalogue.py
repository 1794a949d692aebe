"""Collab-Sim's object catalogue: every object has a name, a colour and a category.

Objects are built from primitives (``collabvla.sim.primitives``) so that nothing needs a download: a
"spoon" is a thin long box, a "carrot" an orange capsule, an "eggplant" a purple capsule, a "cloth" a thin
flat box, a "plate" a disc, a "basket" a box with walls. A :class:`Category` fixes a shape and its size; a
:class:`SceneObject` is one instance in an episode (category + colour + pose), named e.g. ``"red spoon"``,
which is how instructions, hidden scripts and the simulated human speak of it.

Pure Python (no simulator import): hidden scripts are built from this module alone. Task families may add
categories with :func:`register_category`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

# RGBA in [0, 1]; saturated enough to tell apart at 64x64 under the simulator's default lighting.
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.10, 0.10, 1.0),
    "green": (0.10, 0.70, 0.15, 1.0),
    "blue": (0.10, 0.25, 0.90, 1.0),
    "yellow": (0.95, 0.85, 0.10, 1.0),
    "orange": (1.00, 0.50, 0.05, 1.0),
    "purple": (0.50, 0.15, 0.65, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
    "pink": (1.00, 0.45, 0.70, 1.0),
    "cyan": (0.10, 0.80, 0.85, 1.0),
    "brown": (0.50, 0.30, 0.12, 1.0),
    "grey": (0.50, 0.50, 0.50, 1.0),
}

SHAPES = ("box", "capsule", "sphere", "disc", "basket", "drawer")


@dataclass(frozen=True)
class Category:
    """A kind of object: its primitive shape and size (metres).

    ``dims`` by shape: box ``(hx, hy, hz)`` half sizes; capsule ``(radius, half_length)`` lying along x;
    sphere ``(radius,)``; disc ``(radius, half_height)`` standing on z; basket ``(hx, hy, hz, wall)`` outer half
    sizes and wall thickness; drawer ``(hx, hy, hz)`` cabinet half sizes (a prismatic articulation, see
    ``primitives.build_drawer``; its front faces +x at zero yaw). ``colours`` are the colours an instance may
    take (the first is the canonical one).
    ``graspable`` objects are picked; ``receptacle`` objects receive them (placed on, or in for a basket).
    """

    name: str
    shape: str
    dims: tuple[float, ...]
    colours: tuple[str, ...]
    graspable: bool = True
    receptacle: bool = False
    density: float = 500.0

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"Category {self.name!r}: shape must be one of {SHAPES}, got {self.shape!r}")
        unknown = [c for c in self.colours if c not in COLOURS]
        if unknown:
            raise ValueError(f"Category {self.name!r}: unknown colours {unknown}; known: {sorted(COLOURS)}")

    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Half sizes of the axis-aligned bounding box at zero yaw, (x, y, z)."""
        d = self.dims
        if self.shape in ("box", "basket", "drawer"):
            return (d[0], d[1], d[2])
        if self.shape == "capsule":
            return (d[1] + d[0], d[0], d[0])
        if self.shape == "sphere":
            return (d[0], d[0], d[0])
        return (d[0], d[0], d[1])  # disc

    def footprint(self, yaw: float = 0.0) -> tuple[float, float]:
        """Half sizes (x, y) of the footprint's axis-aligned box when turned by ``yaw`` about z."""
        hx, hy, _ = self.half_extents
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        return (c * hx + s * hy, s * hx + c * hy)

    @property
    def footprint_radius(self) -> float:
        """Radius of the circle that holds the object's footprint at any yaw (for non-overlapping layouts)."""
        hx, hy, _ = self.half_extents
        return math.hypot(hx, hy)


CATEGORIES: dict[str, Category] = {}


def register_category(category: Category) -> Category:
    """Add a category to the catalogue (task families call this for their own objects)."""
    existing = CATEGORIES.get(category.name)
    if existing is not None and existing != category:
        raise ValueError(f"category {category.name!r} is already registered with different settings")
    CATEGORIES[category.name] = category
    return category


for _c in (
    # graspable items
    Category("spoon", "box", (0.05, 0.011, 0.008), ("grey", "red", "blue", "green", "yellow")),
    Category("carrot", "capsule", (0.015, 0.03), ("orange", "red", "yellow", "purple")),
    Category("eggplant", "capsule", (0.018, 0.028), ("purple", "green", "white", "pink")),
    Category("block", "box", (0.02, 0.02, 0.02), ("red", "green", "blue", "yellow", "orange", "purple")),
    Category("ball", "sphere", (0.02,), ("red", "green", "blue", "yellow", "pink", "cyan")),
    # receptacles
    Category("cloth", "box", (0.06, 0.06, 0.003), ("blue", "yellow", "pink", "cyan", "white"),
             graspable=False, receptacle=True),
    Category("plate", "disc", (0.06, 0.006), ("white", "yellow", "cyan", "pink"), graspable=False,
             receptacle=True),
    Category("basket", "basket", (0.065, 0.065, 0.024, 0.006), ("brown", "grey", "blue", "white"),
             graspable=False, receptacle=True),
):
    register_category(_c)


@dataclass
class SceneObject:
    """One object instance of an episode: what it is, how it looks and where it starts.

    ``name`` is unique in the scene and is how everything refers to it ("red spoon"); ``xy`` and ``yaw`` are
    its start pose on the table (table top at z = 0). ``role``: "item" (to be moved), "receptacle" or
    "distractor".
    """

    name: str
    category: str
    colour: str
    xy: tuple[float, float]
    yaw: float = 0.0
    role: str = "item"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def spec(self) -> Category:
        if self.category not in CATEGORIES:
            raise ValueError(f"SceneObject {self.name!r}: unknown category {self.category!r}; "
                             f"known: {sorted(CATEGORIES)}")
        return CATEGORIES[self.category]

    @property
    def rgba(self) -> tuple[float, float, float, float]:
        return COLOURS[self.colour]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["xy"] = [float(v) for v in self.xy]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneObject:
        return cls(name=d["name"], category=d["category"], colour=d["colour"], xy=tuple(d["xy"]),
                   yaw=float(d.get("yaw", 0.0)), role=d.get("role", "item"), extra=dict(d.get("extra", {})))


def object_name(colour: str, category: str) -> str:
    """The scene name of an object: ``"<colour> <category>"``."""
    return f"{colour} {category}"
