"""What the scene model's ``friction`` means, and the values a physics engine is given for it.

``friction`` is a property of a body's material, as tables of friction coefficients list them
(wood, laminate, steel: about 0.3-0.6).  The Coulomb coefficient of a contact between two bodies
of materials a and b is their geometric mean, :func:`pair_friction`:

    mu_ab = sqrt(mu_a * mu_b)

so a body on a floor of its own material keeps that value, and furniture of 0.45 on a floor of 0.5
slides at mu = 0.47.  Bullet (Blender's rigid-body engine) combines two bodies' values as their
product (``btManifoldResult::calculateCombinedFriction``): a body is therefore given
:func:`engine_friction` = sqrt(mu), and sqrt(mu_a) * sqrt(mu_b) is exactly the pair value above.
Blender's rigid-body ``friction`` field shows that engine value; the material value is its square
(:func:`material_friction`), and it is what goes back into the scene model and into glTF.

``restitution`` is given to Bullet as it is: Bullet combines it as the product too, and the
runtime's impacts are nearly inelastic either way (room 0.1 x objects 0.0-0.3).
"""
from __future__ import annotations

import math

__all__ = ["pair_friction", "engine_friction", "material_friction"]


def pair_friction(mu_a: float, mu_b: float) -> float:
    """The Coulomb coefficient of a contact between materials of friction ``mu_a`` and ``mu_b``."""
    return math.sqrt(float(mu_a) * float(mu_b))


def engine_friction(mu: float) -> float:
    """The per-body value for an engine that multiplies two bodies' values (Bullet)."""
    return math.sqrt(float(mu))


def material_friction(engine_value: float) -> float:
    """The material value of a body whose engine value is ``engine_value`` (inverse of :func:`engine_friction`)."""
    return float(engine_value) ** 2
