"""End-effector wrench from the wrist F/T sensor: force (N) then torque (N m)."""

from moss_core.specs import ModalitySpec

wrench = ModalitySpec(
    name="wrench",
    dim=6,
    units="N | N m",
    channel_names=("fx", "fy", "fz", "tx", "ty", "tz"),
    sensors={"robosuite": "moss_plugins.sim.sensors.wrench:WrenchSensor"},
    description="6-d end-effector force/torque",
)
