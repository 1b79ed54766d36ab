"""PX4-style flight controller of the SITL world: estimator, cascade controllers, mixer and commander
as pure step functions in the project frame (x forward, y left, z up). Its MAVLink side, the only place
where NED appears, is a separate layer."""
