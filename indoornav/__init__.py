"""The `indoornav` command line: thin wrappers over `pipeline/` and `services/`."""
