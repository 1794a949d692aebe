"""Collab-Sim family ``put_eggplant_in_basket`` (Panda standing in for WidowX; paper Table 2).

Put the eggplant in the basket. Variants as in ``collabvla.sim.tasks._panda_place``; expert:
``collabvla.sim.experts_panda.PickPlaceExpert``.
"""

from __future__ import annotations

from collabvla.sim.experts_panda import PickPlaceExpert
from collabvla.sim.tasks._panda_place import PandaPlaceEnv, PlaceFamily


class PutEggplantInBasketEnv(PandaPlaceEnv):
    task_name = "put_eggplant_in_basket"
    family = PlaceFamily(task="put_eggplant_in_basket", item="eggplant", receptacle="basket", relation="in")


ENV = PutEggplantInBasketEnv
EXPERT = PickPlaceExpert
