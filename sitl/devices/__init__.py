"""Device emulators: SITL stand-ins that speak the same bytes as the real devices (NatNet server,
Dynamixel servo bus on a pseudo-terminal, ATI Net CANOEM board on CAN), fed by the plant."""
