"""Missions: the YAML schema, the pre-flight check and the runner that executes them."""
