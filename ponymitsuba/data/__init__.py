"""Procedural data for the animals: gaits and motion clips on the project's own skeleton."""
