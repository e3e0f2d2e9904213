"""Skeleton heuristic, Euler rotations, skinning weights, LBS posing, rig refinement.

Pure torch / numpy; knows nothing of Mitsuba.
"""
