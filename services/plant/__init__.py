"""A simulated plant publishing u/y samples on Zenoh (``online-wiener plant``); see :mod:`services.plant.publisher`."""

from .publisher import PlantPublisher, PlantStats

__all__ = ["PlantPublisher", "PlantStats"]
