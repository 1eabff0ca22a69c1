"""Joint torque for robosuite's Panda: the 7 arm actuator forces (N m).

robosuite 1.5 leaves ``robot.torques`` None; the torque the arm's motors apply is the
actuator force of the arm's actuators (``sim.data.actuator_force``), i.e. the OSC command
(including its gravity compensation) after clipping to the actuator limits.

Readings are the mean over the control step's physics substeps (see SensorAdapter).
"""

from __future__ import annotations

import numpy as np

from moss_plugins.sim.sensors.adapter import SensorAdapter


class TorqueSensor(SensorAdapter):
    average_substeps = True
    dim = 7

    def reset(self) -> None:
        super().reset()
        m = self.env.sim.model
        self.ids = [m.actuator_name2id(f"robot0_torq_j{j}") for j in range(1, self.dim + 1)]

    def sample(self) -> np.ndarray:
        return np.asarray(self.env.sim.data.actuator_force[self.ids], dtype=np.float32)
