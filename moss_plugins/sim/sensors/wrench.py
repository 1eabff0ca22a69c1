"""End-effector wrench from robosuite's wrist F/T site sensors: (fx, fy, fz) N then (tx, ty, tz) N m.

Sensors ``gripper0_right_force_ee`` / ``gripper0_right_torque_ee``, expressed in the sensor site
frame.  The gripper's own weight shows as a bias (about -5 N in z with the gripper level); it is
kept (a real wrist F/T reads it too) and the normaliser removes the mean.

Readings are the mean over the control step's physics substeps (see SensorAdapter).
"""

from __future__ import annotations

import numpy as np

from moss_plugins.sim.sensors.adapter import SensorAdapter

FORCE, TORQUE = "gripper0_right_force_ee", "gripper0_right_torque_ee"


class WrenchSensor(SensorAdapter):
    average_substeps = True
    dim = 6

    def reset(self) -> None:
        super().reset()
        m = self.env.sim.model
        self.slices = []
        for name in (FORCE, TORQUE):
            i = m.sensor_name2id(name)
            adr = int(m.sensor_adr[i])
            self.slices.append(slice(adr, adr + int(m.sensor_dim[i])))

    def sample(self) -> np.ndarray:
        data = self.env.sim.data.sensordata
        return np.concatenate([data[s] for s in self.slices]).astype(np.float32)
