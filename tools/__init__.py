"""The mori command line."""
