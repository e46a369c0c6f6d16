"""Surface materials of the simulated scenes and their LiDAR reflectivity."""

from __future__ import annotations

import numpy as np

#: Material name -> LiDAR reflectivity (intensity of a return hitting the surface head-on). Lane
#: markings are retro-reflective, glass and tyres return little.
_REFLECTIVITY: dict[str, float] = {
    "asphalt": 0.22, "marking": 0.85, "sidewalk": 0.30, "kerb": 0.35, "facade": 0.30, "glass": 0.06,
    "paint": 0.45, "tyre": 0.04, "skin": 0.30, "cloth": 0.22, "metal": 0.60, "bark": 0.20,
    "foliage": 0.15, "plastic": 0.35,
}
#: Surface materials; the index is the value in ``Hits.material`` / ``SimFrame.point_material``.
MATERIALS: tuple[str, ...] = tuple(_REFLECTIVITY)
#: Index of each material.
M: dict[str, int] = {name: i for i, name in enumerate(MATERIALS)}
#: Reflectivity by material index, ndarray[len(MATERIALS)].
REFLECTIVITY = np.array(list(_REFLECTIVITY.values()), dtype=np.float64)
