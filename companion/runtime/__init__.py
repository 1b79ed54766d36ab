"""The asyncio runtime of the companion: tasks around the control core, supervision and service integration."""
