"""Pure algorithms: importable and testable without any service."""
