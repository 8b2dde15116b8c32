"""Egg mixtures: how each ingredient changes the look and feel of the egg (a config table).

Every entry is an :class:`Ingredient`; a Hydra run can override its fields through
``env.extra.ingredient_overrides`` (e.g. ``+env.extra.ingredient_overrides.bond_factor=3``).  Colours are RGB in [0, 1]; pieces are extra bodies (not egg: they never cook, burn or count as
raw) that move, bond into blocks and press on the turner like the egg does.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass(frozen=True)
class Ingredient:
    name: str
    raw_rgb: tuple = (0.98, 0.82, 0.25)
    """Colour of raw egg (translucent yellow)."""
    cooked_rgb: tuple = (1.0, 0.93, 0.60)
    """Colour of cooked egg (opaque pale yellow)."""
    tint_fraction: float = 0.0
    """Fraction of egg particles with the tint colour (seaweed flakes, soy, colouring)."""
    tint_rgb: tuple = (0.0, 0.0, 0.0)
    tint_strength: float = 0.0
    """How much the tint replaces the egg colour in tinted particles (0..1)."""
    n_pieces: int = 0
    piece_shape: str = "sphere"
    piece_size: tuple = (0.006,)
    """sphere: (radius,); box: half sizes (x, y, z)."""
    piece_mass: float = 0.002
    piece_rgb: tuple = (1.0, 0.9, 0.1)
    piece_solref: tuple = (0.02, 1.0)
    """Contact softness of pieces (smaller time constant = harder)."""
    piece_friction: float = 0.5
    bond_factor: float = 1.0
    """Multiplier of the bond breaking forces (cheese: stickier)."""
    cooked_bonds: bool = False
    """Cooked egg particles still form bonds with each other (an egg that never firms up)."""
    sticky_pieces: bool = False
    """The pieces stay sticky the whole cook (cheese melts): they bond to any set or cooked egg they touch,
    also right after a cut, so blocks holding cheese grow back unless kept apart."""
    bond_solref_scale: float = 1.0
    """Scale of the bond constraint time constant (stretchier > 1)."""
    sticky_shift: float = 0.0
    """Shift of the doneness at which the egg turns sticky (negative: sticky earlier)."""


INGREDIENTS: dict[str, Ingredient] = {
    "plain": Ingredient("plain"),
    "seaweed": Ingredient(
        "seaweed", tint_fraction=0.45, tint_rgb=(0.04, 0.08, 0.10), tint_strength=0.85,
    ),
    "corn": Ingredient(
        "corn", n_pieces=14, piece_shape="sphere", piece_size=(0.0065,), piece_mass=0.0012,
        piece_rgb=(1.0, 0.80, 0.05), piece_solref=(0.01, 1.0), piece_friction=0.3,
    ),
    "sausage": Ingredient(
        "sausage", n_pieces=8, piece_shape="box", piece_size=(0.014, 0.014, 0.007), piece_mass=0.008,
        piece_rgb=(0.72, 0.32, 0.25), piece_solref=(0.015, 1.0), piece_friction=0.6,
    ),
    "soy_sauce": Ingredient(
        "soy_sauce", tint_fraction=1.0, tint_rgb=(0.45, 0.25, 0.08), tint_strength=0.55,
    ),
    "red_food_colouring": Ingredient(
        "red_food_colouring", tint_fraction=1.0, tint_rgb=(0.90, 0.10, 0.12), tint_strength=0.6,
    ),
    "bamboo_shoots": Ingredient(
        "bamboo_shoots", n_pieces=10, piece_shape="box", piece_size=(0.012, 0.007, 0.006),
        piece_mass=0.003, piece_rgb=(0.93, 0.88, 0.65), piece_solref=(0.006, 1.0), piece_friction=0.5,
    ),
    "cheese": Ingredient(
        "cheese", n_pieces=10, piece_shape="box", piece_size=(0.009, 0.009, 0.005), piece_mass=0.002,
        piece_rgb=(1.0, 0.95, 0.55), piece_solref=(0.03, 1.0), piece_friction=0.8,
        bond_factor=2.0, sticky_pieces=True, bond_solref_scale=2.0, sticky_shift=-0.05,
    ),
    "minced_meat": Ingredient(
        "minced_meat", n_pieces=24, piece_shape="sphere", piece_size=(0.007,), piece_mass=0.002,
        piece_rgb=(0.58, 0.34, 0.24), piece_solref=(0.015, 1.0), piece_friction=0.7,
    ),
    "spinach": Ingredient(
        "spinach", n_pieces=12, piece_shape="box", piece_size=(0.013, 0.010, 0.002), piece_mass=0.0008,
        piece_rgb=(0.08, 0.30, 0.08), piece_solref=(0.02, 1.0), piece_friction=0.6,
    ),
}

INGREDIENTS_TRAIN = ["plain", "seaweed", "corn", "sausage"]
INGREDIENTS_UNTRAINED = ["soy_sauce", "red_food_colouring", "bamboo_shoots", "cheese", "minced_meat", "spinach"]


def get_ingredient(name: str, **overrides) -> Ingredient:
    """Look up an ingredient by name, optionally overriding fields (e.g. from a Hydra ``ingredient`` node)."""
    if name not in INGREDIENTS:
        raise KeyError(f"unknown ingredient {name!r}; expected one of {sorted(INGREDIENTS)}")
    base = INGREDIENTS[name]
    if not overrides:
        return base
    names = {f.name for f in fields(Ingredient)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise TypeError(f"unknown Ingredient field(s) {bad}")
    kw = {f.name: getattr(base, f.name) for f in fields(Ingredient)}
    kw.update({k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})
    return Ingredient(**kw)
