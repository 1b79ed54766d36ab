"""Companion-computer flight stack of the ducted-fan flying robot with a 4-joint arm."""

__version__ = "0.1.0"
