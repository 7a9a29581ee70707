"""JSBSim quadrotor behind a PX4-like MAVLink autopilot emulation."""
