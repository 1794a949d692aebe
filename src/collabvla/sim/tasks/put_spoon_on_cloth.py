"""Collab-Sim family ``put_spoon_on_cloth`` (Panda standing in for WidowX; paper Table 2).

Put the spoon on the cloth. Variants as in ``collabvla.sim.tasks._panda_place``; expert:
``collabvla.sim.experts_panda.PickPlaceExpert``.
"""

from __future__ import annotations

from collabvla.sim.experts_panda import PickPlaceExpert
from collabvla.sim.tasks._panda_place import PandaPlaceEnv, PlaceFamily


class PutSpoonOnClothEnv(PandaPlaceEnv):
    task_name = "put_spoon_on_cloth"
    family = PlaceFamily(task="put_spoon_on_cloth", item="spoon", receptacle="cloth", relation="on")


ENV = PutSpoonOnClothEnv
EXPERT = PickPlaceExpert
