"""TOML presets shipped with mori."""
