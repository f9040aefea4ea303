"""HAntR simulation: the MuJoCo model generated from the robot spec, the servo model, tasks."""
