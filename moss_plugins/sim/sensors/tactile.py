"""Tactile for robosuite's Panda: 2 finger pads x 5 units x 3-axis force (30-d), AnySkin-like.

Each MuJoCo contact on a pad geom (``gripper0_right_finger{1,2}_pad_collision``) gives a force
(``mujoco.mj_contactForce``, contact frame -> world) that is rotated into the pad's frame and
shared among the pad's units with Gaussian weights on the distance from the contact point to each
unit (sigma = SIGMA m, weights sum to 1, so a unit's reading is a force in N).  Unit positions are
laid out on the pad's contact face with trimesh (:func:`moss_plugins.sim.meshes.taxel_layout`).
Channel order: index = (pad * 5 + unit) * 3 + axis, as in ``moss_plugins.modalities.tactile``.

Readings are the mean over the control step's physics substeps (see SensorAdapter).
"""

from __future__ import annotations

import mujoco
import numpy as np

from moss_plugins.modalities.tactile import AXES, PADS, UNITS_PER_PAD
from moss_plugins.sim.meshes import taxel_layout
from moss_plugins.sim.sensors.adapter import SensorAdapter

PAD_GEOMS = ("gripper0_right_finger1_pad_collision", "gripper0_right_finger2_pad_collision")
SIGMA = 0.004


class TactileSensor(SensorAdapter):
    average_substeps = True
    dim = PADS * UNITS_PER_PAD * AXES

    def reset(self) -> None:
        super().reset()
        """Resolve pad geoms (ids change when robosuite rebuilds the model) and lay out the units."""
        sim = self.env.sim
        self.pads = [sim.model.geom_name2id(n) for n in PAD_GEOMS]
        mujoco.mj_forward(sim.model._model, sim.data._data)
        self.units = []  # per pad: [U, 3] unit positions in the pad frame
        for p, other in zip(self.pads, self.pads[::-1]):
            R = sim.data.geom_xmat[p].reshape(3, 3)
            toward = R.T @ (sim.data.geom_xpos[other] - sim.data.geom_xpos[p])  # pad frame
            axis = int(np.argmax(np.abs(toward)))
            self.units.append(taxel_layout(sim.model.geom_size[p], axis, float(np.sign(toward[axis])), UNITS_PER_PAD))

    def sample(self) -> np.ndarray:
        m, d = self.env.sim.model._model, self.env.sim.data._data
        out = np.zeros((PADS, UNITS_PER_PAD, AXES))
        buf = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            for k, p in enumerate(self.pads):
                if c.geom1 == p:
                    sign = -1.0  # the contact normal points from geom1 to geom2
                elif c.geom2 == p:
                    sign = 1.0
                else:
                    continue
                mujoco.mj_contactForce(m, d, i, buf)
                f_world = sign * (c.frame.reshape(3, 3).T @ buf[:3])
                R, x = d.geom_xmat[p].reshape(3, 3), d.geom_xpos[p]
                f_pad = R.T @ f_world
                r_pad = R.T @ (c.pos - x)
                dist2 = np.sum((self.units[k] - r_pad) ** 2, axis=1)
                w = np.exp(-dist2 / (2 * SIGMA**2))
                out[k] += (w / w.sum())[:, None] * f_pad
        return out.reshape(-1).astype(np.float32)
