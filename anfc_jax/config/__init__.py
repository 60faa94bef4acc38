"""Configuration: presets (built-in and TOML), the one schema that validates every field."""
