"""Joint torque tau_j of the arm (N m), one channel per joint."""

from moss_core.specs import ModalitySpec

torque = ModalitySpec(
    name="torque",
    dim=7,
    units="N m",
    channel_names=tuple(f"joint_{i}" for i in range(1, 8)),
    sensors={"robosuite": "moss_plugins.sim.sensors.torque:TorqueSensor"},
    description="7 arm joint torques",
)
