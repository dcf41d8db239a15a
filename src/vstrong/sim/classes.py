"""The simulator's class ontology, shared by every biome.

One fixed ontology (stable ids) makes logs of different biomes comparable: a model trained
on ``forest-trail`` can be scored on ``desert`` with the same label ids (zero-shot tests).
Ground materials and object parts of a biome spec refer to these classes by name.
"""

from __future__ import annotations

from vstrong.logs import Ontology, OntologyClass

SKY = 0
EGO = 1

SIM_ONTOLOGY = Ontology(
    (
        OntologyClass(0, "sky", "ignored", color=(135, 180, 235)),
        OntologyClass(1, "ego_vehicle", "ignored", color=(60, 60, 60)),
        OntologyClass(2, "trail", "traversable", color=(170, 120, 70)),
        OntologyClass(3, "dirt", "traversable", color=(120, 85, 50)),
        OntologyClass(4, "grass", "traversable", color=(90, 170, 60)),
        OntologyClass(5, "sand", "traversable", color=(230, 205, 140)),
        OntologyClass(6, "low_vegetation", "traversable", color=(150, 190, 90)),
        OntologyClass(7, "gravel", "traversable", color=(160, 160, 150)),
        OntologyClass(10, "bush", "non_traversable", lethal=True, color=(30, 110, 40)),
        OntologyClass(11, "tree_trunk", "non_traversable", lethal=True, color=(100, 60, 30)),
        OntologyClass(12, "foliage", "non_traversable", lethal=True, color=(20, 80, 20)),
        OntologyClass(13, "rock", "non_traversable", lethal=True, color=(110, 110, 120)),
        OntologyClass(14, "log", "non_traversable", lethal=True, color=(140, 90, 60)),
        OntologyClass(15, "cactus", "non_traversable", lethal=True, color=(60, 140, 90)),
    )
)
"""sky and the ego hood are ignored; ground classes traversable; object parts lethal."""

CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in SIM_ONTOLOGY.classes)
GROUND_CLASSES: tuple[str, ...] = tuple(
    c.name for c in SIM_ONTOLOGY.classes if c.traversability == "traversable"
)
