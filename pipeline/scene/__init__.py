"""Rendered indoor scenes with exact ground truth (see docs/scene.md)."""
