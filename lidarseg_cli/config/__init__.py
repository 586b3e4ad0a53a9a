"""Run configuration: the pydantic schema of presets and the preset loader."""
