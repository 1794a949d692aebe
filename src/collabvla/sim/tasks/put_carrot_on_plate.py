"""Collab-Sim family ``put_carrot_on_plate`` (Panda standing in for WidowX; paper Table 2).

Put the carrot on the plate. Variants as in ``collabvla.sim.tasks._panda_place``; expert:
``collabvla.sim.experts_panda.PickPlaceExpert``.
"""

from __future__ import annotations

from collabvla.sim.experts_panda import PickPlaceExpert
from collabvla.sim.tasks._panda_place import PandaPlaceEnv, PlaceFamily


class PutCarrotOnPlateEnv(PandaPlaceEnv):
    task_name = "put_carrot_on_plate"
    family = PlaceFamily(task="put_carrot_on_plate", item="carrot", receptacle="plate", relation="on")


ENV = PutCarrotOnPlateEnv
EXPERT = PickPlaceExpert
