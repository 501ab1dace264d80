"""Cooperative LiDAR scene simulator: layouts, beam models, ray casting (see docs/simulator.md)."""
