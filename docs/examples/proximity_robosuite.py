"""The proximity modality's robosuite adapter: 4 time-of-flight beams cast straight down from
around the gripper's centre, each reading the distance (m) to the first surface it hits.

Kept apart from ``proximity_plugin.py`` so the modality (spec, encoder, head) imports without
robosuite: the spec names this adapter as ``"proximity_robosuite:ProximitySensor"``, and moss
imports it only when a simulator asks for it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from moss_plugins.sim.sensors.adapter import SensorAdapter

MAX_RANGE = 0.3  # m: a beam that hits nothing nearer reads this (the device's saturation)
BEAM_OFFSETS = np.array([[0.012, 0, 0], [-0.012, 0, 0], [0, 0.012, 0], [0, -0.012, 0]])  # m, eef frame


class ProximitySensor(SensorAdapter):
    dim = 4

    def reset(self) -> None:
        """After every episode reset: look the ids up again (they belong to the compiled model)."""
        super().reset()
        self.site = self.env.robots[0].eef_site_id["right"]
        self.hit = np.zeros(1, dtype=np.int32)  # mj_ray writes the id of the geom it hit here

    def read(self) -> np.ndarray:
        """After every control step: [4] float32 distances, m."""
        model, data = self.env.sim.model._model, self.env.sim.data._data
        origin, frame = data.site_xpos[self.site], data.site_xmat[self.site].reshape(3, 3)
        down = np.array([0.0, 0.0, -1.0])
        out = np.full(self.dim, MAX_RANGE, dtype=np.float32)
        for i, offset in enumerate(BEAM_OFFSETS):
            distance = mujoco.mj_ray(model, data, origin + frame @ offset, down, None, 1, -1, self.hit)
            if 0 <= distance < MAX_RANGE:  # -1: nothing hit
                out[i] = distance
        return out
