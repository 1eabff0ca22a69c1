"""Built-in moss plugins: modalities (tactile, torque, force, wrench), their sensor
adapters, and the robosuite simulation suite.  Registered through entry points only."""
