"""Vehicle populations: Table 5 (carriage, truncated normals) and §4.1 (quarter car, normals).

Every draw takes a seeded ``numpy.random.Generator``; the same generator state gives the same
vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator.errors import ScenarioError

KMH_TO_M_S = 1.0 / 3.6


@dataclass(frozen=True)
class TruncatedNormal:
    """A normal distribution truncated to ``[minimum, maximum]`` (same unit as ``mean``)."""

    mean: float
    std: float
    minimum: float
    maximum: float

    def __post_init__(self) -> None:
        if not self.std >= 0:
            raise ScenarioError("std", "must be >= 0")
        if not self.minimum <= self.mean <= self.maximum:
            raise ScenarioError("mean", "must lie within [minimum, maximum]")

    def draw(self, rng: np.random.Generator) -> float:
        """One value by rejection sampling (deterministic for a given generator state)."""
        if self.std == 0:
            return float(self.mean)
        for _ in range(10_000):
            x = float(rng.normal(self.mean, self.std))
            if self.minimum <= x <= self.maximum:
                return x
        raise ScenarioError("std", "truncation interval has negligible probability")


@dataclass(frozen=True)
class CarriagePopulation:
    """Table 5: body mass [kg], body pitch inertia [kg m^2] and speed [km/h]."""

    body_mass_kg: TruncatedNormal = TruncatedNormal(32e3, 3.2e3, 16e3, 48e3)
    body_inertia_kg_m2: TruncatedNormal = TruncatedNormal(1.970e6, 0.591e6, 0.985e6, 2.955e6)
    speed_kmh: TruncatedNormal = TruncatedNormal(105.0, 3.9, 50.0, 120.0)


@dataclass(frozen=True)
class QuarterCarPopulation:
    """§4.1: carriage (half-body) mass and speed, normal with 10 % standard deviation.

    The normals are cut at 4 standard deviations only to keep every draw physical.
    """

    body_mass_kg: TruncatedNormal = TruncatedNormal(18.4e3, 1.84e3, 18.4e3 * 0.6, 18.4e3 * 1.4)
    speed_kmh: TruncatedNormal = TruncatedNormal(80.0, 8.0, 80.0 * 0.6, 80.0 * 1.4)


@dataclass(frozen=True)
class VehicleDraw:
    """The random properties of one event's vehicle.

    Attributes
    ----------
    speed_m_s : [m/s]
    body_mass_kg : [kg]
    body_inertia_kg_m2 : [kg m^2], None for the quarter car
    """

    speed_m_s: float
    body_mass_kg: float
    body_inertia_kg_m2: float | None


def draw_carriage(rng: np.random.Generator, population: CarriagePopulation) -> VehicleDraw:
    """Draw body mass, body inertia and speed (in this order) from Table 5."""
    m = population.body_mass_kg.draw(rng)
    j = population.body_inertia_kg_m2.draw(rng)
    v = population.speed_kmh.draw(rng) * KMH_TO_M_S
    return VehicleDraw(speed_m_s=v, body_mass_kg=m, body_inertia_kg_m2=j)


def draw_quarter_car(rng: np.random.Generator, population: QuarterCarPopulation) -> VehicleDraw:
    """Draw carriage mass and speed (in this order) from the §4.1 fleet."""
    m = population.body_mass_kg.draw(rng)
    v = population.speed_kmh.draw(rng) * KMH_TO_M_S
    return VehicleDraw(speed_m_s=v, body_mass_kg=m, body_inertia_kg_m2=None)
