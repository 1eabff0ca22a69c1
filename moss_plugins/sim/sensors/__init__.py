"""robosuite sensor adapters for the built-in modalities (tactile, torque, wrench) and their base.

``adapter`` holds :class:`~moss_plugins.sim.sensors.adapter.SensorAdapter`, the base a
third-party adapter may subclass; ``tactile``, ``torque`` and ``wrench`` are the built-ins the
modality specs name (``sensors={"robosuite": "moss_plugins.sim.sensors.tactile:TactileSensor"}``).
"""
