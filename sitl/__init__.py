"""The SITL world: everything that stands in for the physical robot, its surroundings and the other
computers (plant, PX4-style flight controller, device emulators). The companion never imports it."""
