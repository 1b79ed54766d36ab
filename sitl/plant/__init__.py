"""The plant: MuJoCo rigid bodies plus ducted-fan aerodynamics, wall effect, wall contact, wind, servos
and sensors, all built from the one robot description."""
