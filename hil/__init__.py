"""The virtual car: tracks, vehicle dynamics, sensors, race control and the HIL simulator."""
