"""Shipped assets: object meshes and feature files."""
